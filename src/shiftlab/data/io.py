"""Canonical shift files: one shift per CSV or Parquet file plus a JSON sidecar.

The table has the canonical columns of :mod:`shiftlab.data.experiment` (``time_s``,
``engine_speed_rpm``, ...); extra columns are kept.  The sidecar ``<file>.json`` (e.g.
``shift_001.csv.json``) holds ``name``, ``units`` and ``metadata``.  CSV floats are written
with 17 significant digits and parsed with a round-trip parser, so float64 values come
back bit for bit; Parquet stores float64 natively.

Writes are atomic (temporary file in the same folder, then ``os.replace``) and refuse to
overwrite unless ``overwrite=True``.  Reads never modify the input and validate it: every
error is a :class:`~shiftlab.errors.DataError` naming the file, channel and row.
"""

from __future__ import annotations

import glob as _glob
import json
import os
import re
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd

from shiftlab.atomic import replace_atomic
from shiftlab.data import units as _units
from shiftlab.data import validate as _validate
from shiftlab.data.experiment import CANONICAL_COLUMNS, REQUIRED_COLUMNS, Experiment
from shiftlab.errors import DataError

FORMATS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}
SIDECAR_FORMAT = "shiftlab-experiment"
SIDECAR_VERSION = 1
# pandas >= 3.1 always parses floats exactly and deprecates the option
_ROUND_TRIP = ({} if tuple(int(v) for v in pd.__version__.split(".")[:2]) >= (3, 1)
               else {"float_precision": "round_trip"})


def sidecar_path(path) -> Path:
    """The JSON sidecar of a data file: ``<file>.json``."""
    p = Path(path)
    return p.with_name(p.name + ".json")


def csv_header(path) -> tuple[dict, list[str]]:
    """(``sep``/``decimal`` for pandas, the column names) of a CSV file from its first
    lines: comma-separated with decimal points, or - as a spreadsheet set to a
    decimal-comma locale writes it - semicolon-separated (tab-separated likewise) with
    decimal commas where the numbers of its first data lines have them (the second line,
    or the third under a units row)."""
    import csv
    import re

    with open(path, newline="", encoding="utf-8", errors="replace") as f:
        header, first, second = f.readline(), f.readline(), f.readline()
    dialect = {"sep": ",", "decimal": "."}
    for sep in (";", "\t"):
        if sep in header and "," not in header:
            comma = re.search(r"\d,\d", first + second) is not None
            dialect = {"sep": sep, "decimal": "," if comma else "."}
            break
    names = next(csv.reader([header], delimiter=dialect["sep"]), [])
    return dialect, [c.strip() for c in names]


#: a units-row cell that declares no unit (a gear, a flag, a counter)
NO_UNIT = ("", "-", "--", "\u2013", "\u2014", "[]", "[-]", "()")


def csv_units_row(path, dialect: dict, names) -> dict[str, str] | None:
    """A units row under the header (what INCA, CANape and many loggers export: ``rpm;
    Nm; bar; ...``) as {column: unit}, or None.  It is one when at least one of its cells
    is a unit shiftlab knows other than ``1`` (bare or in brackets, ``[rpm]``) and none is
    a number but ``1`` (dimensionless); cells such as ``-`` declare none
    (:data:`NO_UNIT`).  Unknown units are kept: the channel map refuses one on a channel
    it maps, by name, and ignores one on a channel it does not."""
    import csv

    with open(path, newline="", encoding="utf-8", errors="replace") as f:
        f.readline()
        line = f.readline()
    if not line.strip():
        return None
    cells = [c.strip() for c in next(csv.reader([line], delimiter=dialect["sep"]), [])]
    units, known = {}, False
    for name, cell in zip(names, cells, strict=False):
        unit = cell[1:-1].strip() if cell[:1] + cell[-1:] in ("[]", "()") else cell
        if unit != "1":
            try:
                float(cell.replace(",", ".") if dialect["decimal"] == "," else cell)
                return None  # a number: a data row
            except ValueError:
                pass
        if cell in NO_UNIT or unit in NO_UNIT:
            continue
        units[name] = unit
        known = known or (unit != "1" and _units.is_known(unit))
    return units if known else None


def _refuse_duplicate_columns(path: Path, names) -> None:
    """A CSV header naming one column twice (pandas would rename the second ``name.1``
    and the first would be used silently)."""
    seen = set()
    for k, name in enumerate(names):
        if name in seen:
            raise DataError(f"{path}: the header names column `{name}` twice (column "
                            f"{k + 1}); rename or drop one of them")
        seen.add(name)


def _format_of(path: Path, format: str | None) -> str:
    if format is not None:
        f = str(format).lower().lstrip(".")
        if f not in ("csv", "parquet"):
            raise DataError(f"unknown format `{format}`; use `csv` or `parquet`")
        return f
    f = FORMATS.get(path.suffix.lower())
    if f is None:
        raise DataError(
            f"{path}: cannot tell the format from the suffix `{path.suffix}`; use .csv or "
            ".parquet, or pass format='csv' / 'parquet'"
        )
    return f


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    return x


def write_experiment(exp: Experiment, path, format: str | None = None,
                     overwrite: bool = False) -> Path:
    """Write ``exp`` to ``path`` (CSV or Parquet, from the suffix) and its JSON sidecar.

    Refuses to replace an existing file unless ``overwrite=True``.  All channels must be
    finite and the required canonical channels present, so the file reads back.
    """
    path = Path(path)
    fmt = _format_of(path, format)
    side = sidecar_path(path)
    if not overwrite:
        for p in (path, side):
            if p.exists():
                raise DataError(
                    f"{p} already exists; pass overwrite=True to replace it, or choose "
                    "another path"
                )
    if not path.parent.is_dir():
        raise DataError(f"{path}: folder {path.parent} does not exist; create it first")
    exp.require()
    for k, v in exp.channels.items():
        if not np.all(np.isfinite(v)):
            r = int(np.argmax(~np.isfinite(v)))
            raise DataError(
                f"{exp.name}: channel `{k}` is not finite at row {r}; a file with NaN/inf "
                "would not read back: fix or drop those samples before writing"
            )
    df = exp.to_frame()
    units = {c: CANONICAL_COLUMNS.get(c, "") for c in df.columns}
    units.update({k: v for k, v in exp.metadata.get("units", {}).items() if k in units})
    meta = {k: v for k, v in exp.metadata.items() if k != "units"}
    sidecar = {
        "format": SIDECAR_FORMAT,
        "version": SIDECAR_VERSION,
        "name": exp.name,
        "units": units,
        "metadata": _jsonable(meta),
    }
    text = json.dumps(sidecar, indent=2, allow_nan=True)

    if fmt == "csv":
        replace_atomic(path, lambda f: df.to_csv(f, index=False, float_format="%.17g",
                                                 lineterminator="\n"), "w")
    else:
        replace_atomic(path, lambda f: df.to_parquet(f, engine="pyarrow", index=False))
    replace_atomic(side, lambda f: f.write(text), "w")
    return path


def read_sidecar(path) -> dict:
    """The sidecar dict of a data file (empty if there is none)."""
    side = sidecar_path(path)
    if not side.exists():
        return {}
    try:
        d = json.loads(side.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{side}: not valid JSON ({e}); fix or delete the sidecar") from None
    if not isinstance(d, dict):
        raise DataError(f"{side}: must hold a JSON object with `name`, `units`, `metadata`")
    d = {k: v for k, v in d.items() if v is not None}  # a null field: as if absent
    for key, tp, what in (("units", dict, "an object (column -> unit)"),
                          ("metadata", dict, "an object"), ("name", str, "a string")):
        if key in d and not isinstance(d[key], tp):
            raise DataError(f"{side}: `{key}` must be {what}, got {type(d[key]).__name__}; "
                            "fix or delete the sidecar")
    bad = [k for k, v in (d.get("units") or {}).items() if not isinstance(v, str)]
    if bad:
        raise DataError(f"{side}: the unit of `{bad[0]}` must be a string such as \"rpm\", "
                        f"got {d['units'][bad[0]]!r}")
    return d


def _check_command_in_file(exp: Experiment, path) -> None:
    """A sidecar's ``command_time_s`` (an imported segment's, on its log's clock) or the
    plant's ``shift_command_time_s`` must lie within the file's time (to a sample): else
    the sidecar belongs to another segment (or the file was cut before its shift), and the
    shift would be fitted on a wrong time axis."""
    key = next((k for k in ("command_time_s", "shift_command_time_s") if k in exp.metadata),
               None)
    if key is None or exp.time.size == 0:
        return
    tc, t = exp.command_time, exp.time
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0  # a window cut at the command
    if not t[0] - dt <= tc <= t[-1] + dt:
        raise DataError(
            f"{sidecar_path(path)}: its {key} {tc:.6g} s lies outside {Path(path).name}"
            f"'s time {t[0]:.6g}..{t[-1]:.6g} s, so it is another file's sidecar (or the "
            "table's clock was changed): put back the right sidecar, fix command_time_s, "
            "or import the log again")
    if t[-1] <= tc:
        raise DataError(
            f"{path}: the record ends at t = {t[-1]:.6g} s, at or before its shift command "
            f"({key} {tc:.6g} s): it holds no shift; export the log through the shift "
            "(or import the whole log with `shiftlab import --segment`)")


def read_table(path) -> tuple[pd.DataFrame, bool]:
    """Read a CSV or Parquet file as a DataFrame (no checks); (frame, is_csv).  A CSV's
    units row is left out (:func:`read_table_units` returns it, and the header lines)."""
    df, lines, _ = read_table_units(path)
    return df, bool(lines)


def read_table_units(path) -> tuple[pd.DataFrame, int, dict[str, str]]:
    """(frame, header lines: the CSV's lines before its data - 1, or 2 with a units row;
    0 for Parquet -, {column: unit} of a CSV's units row, else {}); no checks."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file")
    fmt = _format_of(path, None)
    if fmt == "csv":
        dialect, names = csv_header(path)
        _refuse_duplicate_columns(path, names)  # the header alone, before the parse
        units = csv_units_row(path, dialect, names)
        skip = {"skiprows": [1]} if units is not None else {}
        try:
            df = pd.read_csv(path, skipinitialspace=True, **dialect, **skip, **_ROUND_TRIP)
        except pd.errors.EmptyDataError:
            raise DataError(
                f"{path}: the file is empty; expected a header line with the column names "
                "(time_s, engine_speed_rpm, ...) and one line per sample"
            ) from None
        except (pd.errors.ParserError, UnicodeDecodeError) as e:
            why = " ".join(str(e).split())  # pandas' message spans lines
            raise DataError(f"{path}: not a readable CSV file ({why}); expected comma-"
                            "separated columns with one header line") from None
        return df, 1 + bool(skip), units or {}
    import pyarrow as pa

    if path.stat().st_size == 0:
        raise DataError(f"{path}: the file is empty; expected a Parquet table")
    try:
        df = pd.read_parquet(path, engine="pyarrow")
    except (pa.ArrowException, OSError, ValueError) as e:
        raise DataError(
            f"{path}: not a readable Parquet file ({type(e).__name__}: {e}); it may be "
            "truncated or corrupt: write it again"
        ) from None
    return df, 0, {}


def row_units(path, side: dict, row: dict) -> dict[str, str]:
    """The sidecar's units with a CSV units row's: a column that the two, or the row and
    its header (``EngSpeed [rpm]``), declare in different units is a DataError naming
    both."""
    from shiftlab.data.channel_map import split_header_unit

    units = dict(side.get("units", {}))
    for c, u in row.items():
        v, head = units.get(c), split_header_unit(c)[1]
        if v is not None and not _units.same_unit(u, str(v)):
            raise DataError(f"{path}: column `{c}` is in `{u}` by the file's units row and in "
                            f"`{v}` by its sidecar ({sidecar_path(path).name}); correct one")
        if head is not None and not _units.same_unit(u, head):
            raise DataError(f"{path}: column `{c}` is in `{head}` by its header and in `{u}` "
                            "by the file's units row; correct one")
        units.setdefault(c, u)
    return units


def read_experiment(path, check_plausibility: bool = True,
                    resampled: bool = False) -> Experiment:
    """Read one canonical shift file (CSV or Parquet, with its optional sidecar), as it is.

    The low-level reader: no channel map, no resampling, and a file without
    ``command_time_s`` keeps its clock (:func:`shiftlab.data.load_shift_file` places the
    command at the fill start then, with a warning).  Validates the table (see module
    docstring) and, unless ``check_plausibility=False``, the physical plausibility of the
    channels (:func:`shiftlab.data.validate.plausibility`; ``resampled``: the caller
    resamples it next, so jittered or mixed time steps pass).
    """
    path = Path(path)
    df, csv, row = read_table_units(path)
    side = read_sidecar(path)
    src = str(path)
    df.columns = [str(c).strip() for c in df.columns]
    df = _validate.check_table(df, src, csv)
    units = row_units(path, side, row)
    for c in df.columns:
        u = units.get(c)
        cu = CANONICAL_COLUMNS.get(c)
        if u is None or cu is None or _units.normalize_unit(u) == _units.normalize_unit(cu):
            continue
        try:
            df[c] = _units.convert(df[c].to_numpy(), u, cu)
        except DataError as e:
            said = sidecar_path(path) if c in side.get("units", {}) else f"{path} (units row)"
            raise DataError(f"{said}: column `{c}`: {e}") from None
        units[c] = cu
    meta = dict(side.get("metadata", {}))
    meta["source"] = src
    name = str(side.get("name", path.stem))
    exp = Experiment.from_frame(df, metadata=meta, name=name)
    _check_command_in_file(exp, path)
    if check_plausibility:
        try:
            _validate.check_plausibility(exp, src, csv, resampled)
        except DataError as e:  # a canonical file's units live in its sidecar, not [data]
            raise DataError(str(e).replace(_validate.UNIT_HINT, (
                f"this file is in shiftlab's canonical format, so `[data]` units do not "
                f"apply to it: set the column's unit in its sidecar ({sidecar_path(path).name}"
                ", `\"units\": {\"<column>\": \"rad/s\"}`) or convert the column"))) from None
    return exp


def expand_paths(paths, suffixes: Iterable[str] = (".csv", ".parquet", ".pq")) -> list[Path]:
    """Files named by a path, folder, glob pattern or a list of them (sorted, no sidecars)."""
    if isinstance(paths, str | os.PathLike):
        paths = [paths]
    sfx = tuple(s.lower() for s in suffixes)
    out: list[Path] = []
    for p in paths:
        s = str(p)
        if Path(s).is_dir():
            found = sorted(q for q in Path(s).iterdir() if q.suffix.lower() in sfx)
            if not found:
                raise DataError(f"{s}: folder has no {'/'.join(sfx)} files")
            out.extend(found)
        elif re.search(r"[*?\[]", s) and not Path(s).exists():
            found = sorted(Path(q) for q in _glob.glob(s, recursive=True)
                           if not q.endswith(".json"))
            if not found:
                raise DataError(f"{s}: pattern matches no files")
            out.extend(found)
        else:
            out.append(Path(s))
    if not out:
        raise DataError("no files given")
    return out


def read_experiments(paths, check_plausibility: bool = True) -> list[Experiment]:
    """Read several canonical shift files: a list, a folder, or a glob pattern."""
    return [read_experiment(p, check_plausibility) for p in expand_paths(paths)]


def _safe_name(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", str(name)).strip("._")
    return s or "shift"


def write_ensemble(exps, out_dir, format: str = "csv", overwrite: bool = False) -> list[Path]:
    """Write each experiment to ``out_dir/<name>.<format>`` (names made unique)."""
    fmt = _format_of(Path("x"), format)
    exps = list(exps)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seen: dict[str, int] = {}
    paths = []
    for e in exps:
        base = _safe_name(e.name)
        k = seen.get(base, 0)
        seen[base] = k + 1
        stem = base if k == 0 else f"{base}_{k}"
        paths.append(out / f"{stem}.{fmt}")
    if not overwrite:
        for p in paths:
            for q in (p, sidecar_path(p)):
                if q.exists():
                    raise DataError(
                        f"{q} already exists; pass overwrite=True to replace it, or write "
                        "to an empty folder"
                    )
    for e, p in zip(exps, paths, strict=True):
        write_experiment(e, p, format=fmt, overwrite=overwrite)
    return paths


__all__ = [
    "REQUIRED_COLUMNS",
    "expand_paths",
    "read_experiment",
    "read_experiments",
    "read_sidecar",
    "read_table",
    "sidecar_path",
    "write_ensemble",
    "write_experiment",
]
