"""One entry point for shift files of any supported kind (used by the CLI).

:func:`load_shift_files` dispatches on the suffix: ``.csv``/``.parquet`` tables (canonical
files via :func:`~shiftlab.data.io.read_experiment`; other column names through a
:class:`~shiftlab.data.channel_map.ChannelMap`, with units from the map, the column
header such as ``EngSpeed [rad/s]``, or the sidecar) and ``.mf4``/``.mdf`` logs via
:func:`~shiftlab.data.mdf.read_mdf`.  :func:`load_log_stretches` reads a drive log to be
segmented as its stretches between logging gaps.
"""

from __future__ import annotations

from pathlib import Path

from shiftlab.data import validate as _validate
from shiftlab.data.channel_map import ChannelMap
from shiftlab.data.experiment import CANONICAL_COLUMNS, REQUIRED_COLUMNS, Experiment
from shiftlab.data.io import (
    csv_header,
    expand_paths,
    read_experiment,
    read_sidecar,
    read_table,
)
from shiftlab.data.mdf import (
    MDF_SUFFIXES,
    MIN_STRETCH_S,
    read_mdf,
    read_mdf_stretches,
    stretch_metadata,
)
from shiftlab.data.resample import resample
from shiftlab.data.segment import locate_command
from shiftlab.errors import ConfigError, DataError

TABLE_SUFFIXES = (".csv", ".parquet", ".pq")
SUFFIXES = TABLE_SUFFIXES + MDF_SUFFIXES
#: the rate [Hz] where none is given: of MDF logs (their channels have their own rasters)
#: and of ``shiftlab import``
DEFAULT_RATE_HZ = 100.0


def _as_map(channel_map) -> ChannelMap | None:
    if channel_map is None or isinstance(channel_map, ChannelMap):
        return channel_map
    return ChannelMap.from_dict(dict(channel_map))


def read_mapped_table(path, channel_map: ChannelMap | None = None,
                      check_plausibility: bool = True, resampled: bool = False) -> Experiment:
    """Read a CSV/Parquet table with user channel names through a ChannelMap
    (``resampled``: it is resampled next, so jittered or mixed time steps pass)."""
    path = Path(path)
    src = str(path)
    cmap = channel_map or ChannelMap()
    df, csv = read_table(path)
    side = read_sidecar(path)
    df.columns = [str(c).strip() for c in df.columns]
    _validate.check_rows(len(df), src)
    df = _validate.numeric_frame(df, src, csv)
    m = cmap.apply({c: df[c].to_numpy() for c in df.columns}, side.get("units"), src)
    for c in REQUIRED_COLUMNS:
        if c not in m.channels:
            raise DataError(cmap.missing_message(c, df.columns, src,
                                                 used=[v[0] for v in m.sources.values()]))
    for canon, x in m.channels.items():
        _validate.check_finite(m.sources[canon][0], x, src, csv)
    _validate.check_time(m.channels["time_s"], src, csv)
    meta = dict(side.get("metadata", {}))
    meta.update({
        "source": src,
        "channel_sources": {k: list(v) for k, v in m.sources.items()},
        "unmapped_channels": m.unmapped,
    })
    if m.assumed:
        meta["assumed_units"] = {c: CANONICAL_COLUMNS[c] for c in m.assumed}
    chans = {k: v for k, v in m.channels.items() if k != "time_s"}
    exp = Experiment(m.channels["time_s"], chans, meta, str(side.get("name", path.stem)))
    if check_plausibility:
        _validate.check_plausibility(exp, src, csv, resampled)
    return exp


def _is_canonical(path: Path) -> bool:
    """Whether the table's header holds every required canonical column (cheap)."""
    try:
        if path.suffix.lower() == ".csv":
            cols = csv_header(path)[1]
        else:
            import pyarrow.parquet as pq

            cols = pq.read_schema(path).names
    except Exception:  # unreadable: the full reader below reports it properly
        return False
    cols = {str(c).strip() for c in cols}
    return all(c in cols for c in REQUIRED_COLUMNS)


def _refuse_map_of_canonical(path: Path, cmap: ChannelMap | None) -> None:
    """A map entry that would rename or re-unit a canonical column of a canonical file is
    an error: such a file is read as it is (its column names carry their units), and the
    entry used to be ignored silently - rad/s values were stored as rpm."""
    if cmap is None:
        return
    from shiftlab.data import units as _units

    for src, (canon, unit) in cmap.mapping.items():
        if src not in CANONICAL_COLUMNS:
            continue
        same_unit = unit is None or abs(_units.convert(
            1.0, unit, CANONICAL_COLUMNS[src], reference=1.0) - 1.0) < 1e-12  # 1/min = rpm
        if canon != src or not same_unit:
            to = f" as `{canon}`" if canon != src else f" in {unit}"
            raise ConfigError(
                f"{path}: `[data]` declares its canonical column `{src}`{to}, but a file in "
                "shiftlab's canonical format is read as it is (each column's name carries "
                f"its unit); set the unit in its sidecar ({path.name}.json, `\"units\": "
                f"{{\"{src}\": \"{unit or CANONICAL_COLUMNS[src]}\"}}`), convert the column, or "
                "rename it so the map applies")


def load_shift_file(path, channel_map=None, rate: float | None = None,
                    check_plausibility: bool = True, locate: bool = True) -> Experiment:
    """Load one shift file (CSV, Parquet or MDF4); resample to ``rate`` [Hz] if given.

    MDF logs are always resampled (to :data:`DEFAULT_RATE_HZ` when ``rate`` is None),
    because their channels have their own rasters.  ``locate``: a file that gives no shift
    command time gets one at the on-coming clutch's fill start, with a warning
    (:func:`~shiftlab.data.segment.locate_command`); False for a drive log to be
    segmented.
    """
    path = Path(path)
    cmap = _as_map(channel_map)
    sfx = path.suffix.lower()
    if sfx in MDF_SUFFIXES:
        exp = read_mdf(path, cmap, DEFAULT_RATE_HZ if rate is None else rate,
                       check_plausibility)
        return locate_command(exp) if locate else exp
    if sfx not in TABLE_SUFFIXES:
        raise DataError(
            f"{path}: unsupported file type `{path.suffix}`; supported: "
            + ", ".join(SUFFIXES)
        )
    exp = _read_table(path, cmap, check_plausibility, resampled=rate is not None)
    if rate is not None:
        exp = resample(exp, rate)
    return locate_command(exp) if locate else exp


def _read_table(path: Path, cmap, check_plausibility: bool, resampled: bool) -> Experiment:
    """A CSV/Parquet shift table: canonical (its sidecar's units) or through ``cmap``."""
    if _is_canonical(path):  # shiftlab's own columns (and sidecar): no map applies
        _refuse_map_of_canonical(path, cmap)
        return read_experiment(path, check_plausibility, resampled=resampled)
    return read_mapped_table(path, cmap, check_plausibility, resampled=resampled)


def load_log_stretches(path, channel_map=None, rate: float | None = None,
                       check_plausibility: bool = True) -> list[Experiment]:
    """A drive log to be segmented (``shiftlab import --segment``), as its stretches
    between logging gaps: one Experiment for a log without gaps.  A gap is a time step
    above ``validate.GAP_FACTOR`` × the median step (MDF4: of any channel, or where one is
    not logged; :func:`~shiftlab.data.mdf.read_mdf_stretches`); a stretch shorter than
    :data:`~shiftlab.data.mdf.MIN_STRETCH_S` is dropped.  A table is checked for
    plausibility as a whole (rows as in the file), an MDF4 log per stretch; each stretch
    carries ``metadata["stretch"]`` and ``metadata["stretch_s"]``; no shift command is
    placed (segmentation finds them)."""
    path = Path(path)
    cmap = _as_map(channel_map)
    if path.suffix.lower() in MDF_SUFFIXES:
        return read_mdf_stretches(path, cmap, DEFAULT_RATE_HZ if rate is None else rate,
                                  check_plausibility)
    if path.suffix.lower() not in TABLE_SUFFIXES:
        raise DataError(f"{path}: unsupported file type `{path.suffix}`; supported: "
                        + ", ".join(SUFFIXES))
    whole = _read_table(path, cmap, check_plausibility, resampled=True)  # (gaps: cut here)
    t = whole.time
    cuts = [0, *(int(i) + 1 for i in _validate.gap_indices(t)), t.size]
    parts = [(float(t[a]), float(t[b - 1])) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
    keep = [p for p in parts if p[1] - p[0] >= MIN_STRETCH_S]
    if not keep:
        raise DataError(f"{path}: no stretch between its time gaps lasts {MIN_STRETCH_S:g} s; "
                        "log without gaps")
    dropped = [list(p) for p in parts if p not in keep and p[1] > p[0]]
    out = []
    for i, (a, b) in enumerate(keep):
        exp = whole.slice(a, b)
        exp.metadata.update(stretch_metadata(i, [a, b], len(keep), dropped))
        out.append(exp if rate is None else resample(exp, rate))
    return out


def load_shift_files(paths, channel_map=None, rate: float | None = None,
                     check_plausibility: bool = True, locate: bool = True) -> list[Experiment]:
    """Load shift files given as a path, a folder, a glob pattern or a list of them."""
    return [load_shift_file(p, channel_map, rate, check_plausibility, locate)
            for p in expand_paths(paths, SUFFIXES)]


def loader_fingerprint(channel_map=None, rate: float | None = None) -> dict:
    """The loader options that change what a file's bytes mean, for a checkpoint's
    fingerprint: the channel map and the resampling rate, each where given (neither: {},
    so a checkpoint from before they were part of it still resumes)."""
    out = {}
    if channel_map is not None:
        out["channel_map"] = _as_map(channel_map).to_dict()
    if rate is not None:
        out["rate_hz"] = float(rate)
    return out


__all__ = ["load_log_stretches", "load_shift_file", "load_shift_files", "loader_fingerprint",
           "read_mapped_table"]
