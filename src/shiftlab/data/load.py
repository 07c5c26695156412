"""One entry point for shift files of any supported kind (used by the CLI).

:func:`load_shift_files` dispatches on the suffix: ``.csv``/``.parquet`` tables (canonical
files via :func:`~shiftlab.data.io.read_experiment`; other column names through a
:class:`~shiftlab.data.channel_map.ChannelMap`, with units from the map, the column
header such as ``EngSpeed [rad/s]``, or the sidecar) and ``.mf4``/``.mdf`` logs via
:func:`~shiftlab.data.mdf.read_mdf`.  :func:`load_log_stretches` reads a drive log to be
segmented as its stretches between logging gaps.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from shiftlab.data import validate as _validate
from shiftlab.data.channel_map import ChannelMap
from shiftlab.data.experiment import CANONICAL_COLUMNS, REQUIRED_COLUMNS, Experiment
from shiftlab.data.io import (
    csv_header,
    expand_paths,
    read_experiment,
    read_sidecar,
    read_table_units,
    row_units,
)
from shiftlab.data.mdf import (
    MDF_SUFFIXES,
    MIN_STRETCH_S,
    read_mdf,
    read_mdf_stretches,
    stretch_metadata,
)
from shiftlab.data.resample import (
    COMMAND_CHANNELS,
    STEP_CHANNELS,
    mean_rate,
    on_change,
    resample,
)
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


#: what to do with a table channel logged at a slower raster (validate.raster_stride)
RASTER_HINT = ("resample the file, which reads each channel at its own samples: "
               "`shiftlab import` does (at `--rate`, 100 Hz unless told), identify, validate "
               "and optimize with `[data] rate_hz` in the --config TOML (Python: rate=...)")


def read_mapped_table(path, channel_map: ChannelMap | None = None,
                      check_plausibility: bool = True, resampled: bool = False,
                      rasters: bool = False) -> Experiment:
    """Read a CSV/Parquet table with user channel names through a ChannelMap
    (``resampled``: it is resampled next, so jittered or mixed time steps pass).

    ``rasters`` (it is resampled next): a channel with empty cells between its samples,
    logged at a slower raster than the table (:func:`~shiftlab.data.validate.
    raster_stride`) or on change (the gear, a pressure command), keeps them as NaN for
    :func:`resample_table` to read it at its own samples (``metadata["raster_rates_Hz"]``
    and ``["logged_on_change"]`` name them).  The table is checked for plausibility as a
    whole, those channels filled in between their samples, and a slower channel's glitches
    on its own samples.  Without ``rasters`` such a channel is refused with that advice."""
    path = Path(path)
    src = str(path)
    cmap = channel_map or ChannelMap()
    df, csv, row = read_table_units(path)
    side = read_sidecar(path)
    df.columns = [str(c).strip() for c in df.columns]
    _validate.check_rows(len(df), src)
    df = _validate.numeric_frame(df, src, csv)
    m = cmap.apply({c: df[c].to_numpy() for c in df.columns}, row_units(path, side, row),
                   src)
    for c in REQUIRED_COLUMNS:
        if c not in m.channels:
            raise DataError(cmap.missing_message(c, df.columns, src,
                                                 used=[v[0] for v in m.sources.values()]))
    t = m.channels["time_s"]
    sparse = {}  # canonical -> "raster" / "on change": empty cells between its samples
    for canon, x in m.channels.items():
        name = m.sources[canon][0]
        how = None if canon == "time_s" else _sparse(canon, t, x)
        if how and rasters:
            sparse[canon] = how
            continue
        if how:
            k = _validate.raster_stride(x)
            said = (f"holds a value in every {k}th row only, empty between: it was logged at "
                    "a slower raster than the table (a multi-raster export)" if how == "raster"
                    else "is empty between its values: it was logged on change")
            more = [m.sources[c][0] for c, y in m.channels.items()
                    if c not in ("time_s", canon) and _sparse(c, t, y)]
            also = f" (so are {', '.join(f'`{n}`' for n in more)})" if more else ""
            raise DataError(f"{src}: channel `{name}` {said}{also}; {RASTER_HINT}")
        _validate.check_finite(name, x, src, csv)
    _validate.check_time(t, src, csv)
    meta = dict(side.get("metadata", {}))
    meta.update({
        "source": src,
        "channel_sources": {k: list(v) for k, v in m.sources.items()},
        "unmapped_channels": m.unmapped,
    })
    if m.assumed:
        meta["assumed_units"] = {c: CANONICAL_COLUMNS[c] for c in m.assumed}
    if m.overridden:  # the config's unit replaced the one the file declares
        meta["unit_overrides"] = {k: {"file": f, "config": c}
                                  for k, (f, c) in m.overridden.items()}
    if sparse:
        rate = mean_rate(t)
        meta["raster_rates_Hz"] = {
            m.sources[c][0]: rate / _validate.raster_stride(m.channels[c])
            for c, how in sparse.items() if how == "raster"}
        meta["logged_on_change"] = [m.sources[c][0] for c, h in sparse.items()
                                    if h == "on change"]
    chans = {k: v for k, v in m.channels.items() if k != "time_s"}
    exp = Experiment(t, chans, meta, str(side.get("name", path.stem)))
    if check_plausibility:
        _validate.check_plausibility(_filled(exp, sparse), src, csv, resampled)
        glitches = [g.replace("at row", "at sample", 1) for c, how in sparse.items()
                    if how == "raster" for x in [chans[c]] for ok in [~np.isnan(x)]
                    if (g := _validate.glitch_problem(c, x[ok], t[ok], m.sources[c][0]))]
        _validate.refuse_glitches([], glitches, src)  # (its own samples: as an MDF log's)
    return exp


def _held(canon: str, t, x) -> bool:
    """Whether a table channel with empty cells is held between its values: the gear, or
    a command logged on change (gaps between its own samples, :func:`~shiftlab.data.
    resample.on_change`); a command at a steady slower rate is interpolated."""
    return canon in STEP_CHANNELS or (canon in COMMAND_CHANNELS
                                      and on_change(canon, t[~np.isnan(x)]))


def _sparse(canon: str, t, x) -> str | None:
    """How a table channel with empty cells (NaN) between its values was logged: "on
    change" (:func:`_held`), "raster" (a slower raster than the table's,
    :func:`~shiftlab.data.validate.raster_stride`), or None (no empty cells, or missing
    data)."""
    x = np.asarray(x, float)
    ok = ~np.isnan(x)
    if ok.all() or not ok.any() or not np.isfinite(x[ok]).all():
        return None
    if _held(canon, t, x):
        return "on change"
    return "raster" if _validate.raster_stride(x) else None


def _filled(exp: Experiment, sparse: dict) -> Experiment:
    """``exp`` with its sparse channels filled between their samples (held on change,
    else linear; their first and last values outward), for the plausibility checks."""
    if not sparse:
        return exp
    ch = dict(exp.channels)
    for c, how in sparse.items():
        x = ch[c]
        ok = np.flatnonzero(~np.isnan(x))
        if how == "on change":
            i = np.maximum.accumulate(np.where(~np.isnan(x), np.arange(x.size), ok[0]))
            ch[c] = x[i]
        else:
            ch[c] = np.interp(exp.time, exp.time[ok], x[ok])
    return Experiment(exp.time, ch, dict(exp.metadata), exp.name)


def held_channels(exp: Experiment) -> set[str]:
    """The channels of a table's ``exp`` held between their values when resampled: the
    gear, and a command with empty cells logged on change (:func:`_held`)."""
    return {c for c, x in exp.channels.items() if c in STEP_CHANNELS
            or (np.isnan(x).any() and _held(c, exp.time, x))}


def resample_table(exp: Experiment, rate: float, span=None, held=None) -> Experiment:
    """A table's Experiment resampled to ``rate`` [Hz] (``span``: only its [a, b] [s]).
    Channels with empty cells (NaN, :func:`read_mapped_table` with ``rasters``) are read
    at their own samples: one logged on change is held (its value from before ``span``
    included), one at a slower raster is interpolated; one that holds fewer than two
    samples in the span is a DataError (:func:`thin_channels` finds them first).
    ``held``: :func:`held_channels` of ``exp``, where the caller has them (one log read
    stretch by stretch), else found here."""
    a, b = (float(exp.time[0]), float(exp.time[-1])) if span is None else span
    if not any(np.isnan(x).any() for x in exp.channels.values()):
        return resample(exp if span is None else exp.slice(a, b), rate)
    src = exp.metadata.get("source", exp.name)
    names = {c: v[0] for c, v in exp.metadata.get("channel_sources", {}).items()}
    held = held_channels(exp) if held is None else set(held)
    timed = {}
    for c, x in exp.channels.items():
        ok = ~np.isnan(x)
        t, v = exp.time[ok], x[ok]
        if c in held:  # (one value alone: held to the end)
            t, v = (np.r_[t, max(t[-1], b) + 1.0], np.r_[v, v]) if t.size == 1 else (t, v)
        else:
            inside = (t >= a) & (t <= b)
            t, v = t[inside], v[inside]
            if t.size < 2:
                raise DataError(f"{src}: channel `{names.get(c, c)}` holds {t.size} sample(s) "
                                f"in t = {a:.6g}..{b:.6g} s; log it there or cut the record")
        timed[c] = (t, v)
    try:
        return resample(timed, rate, name=exp.name, metadata=exp.metadata, t_start=a,
                        t_end=b, step_channels=STEP_CHANNELS | held)
    except DataError as e:  # (a gap in a channel's own samples; resample names no file)
        msg = str(e)
        for c, name in names.items():
            msg = msg.replace(f"channel `{c}`", f"channel `{name}` (read as `{c}`)")
        raise DataError(f"{src}: {msg}") from None


def thin_channels(exp: Experiment, a: float, b: float, held=None) -> list[str]:
    """The file names of ``exp``'s channels with empty cells that [a, b] [s] cannot be
    resampled for: one held between its values (``held``, :func:`held_channels`) with
    none at or before ``b``, another with fewer than two samples in [a, b]."""
    names = {c: v[0] for c, v in exp.metadata.get("channel_sources", {}).items()}
    held = held_channels(exp) if held is None else held
    out = []
    for c, x in exp.channels.items():
        ok = ~np.isnan(x)
        if ok.all():
            continue
        if c in held:
            thin = not (ok & (exp.time <= b)).any()
        else:
            thin = (ok & (exp.time >= a) & (exp.time <= b)).sum() < 2
        if thin:
            out.append(names.get(c, c))
    return out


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
        same = unit is None or _units.same_unit(unit, CANONICAL_COLUMNS[src])  # 1/min = rpm
        if canon != src or not same:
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
    because their channels have their own rasters; so, with ``rate``, are the channels of
    a table exported from a multi-raster log (empty cells between a slower channel's
    samples, :func:`read_mapped_table`).  A CSV's units row under the header declares
    its columns' units (:func:`~shiftlab.data.io.csv_units_row`).  ``locate``: a file
    that gives no shift command time gets one at the on-coming clutch's fill start, with
    a warning (:func:`~shiftlab.data.segment.locate_command`); False for a drive log to be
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
    exp = _read_table(path, cmap, check_plausibility, resampled=rate is not None,
                      rasters=rate is not None)
    if rate is not None:
        exp = resample_table(exp, rate)
    return locate_command(exp) if locate else exp


def _read_table(path: Path, cmap, check_plausibility: bool, resampled: bool,
                rasters: bool = False) -> Experiment:
    """A CSV/Parquet shift table: canonical (its sidecar's units) or through ``cmap``."""
    if _is_canonical(path):  # shiftlab's own columns (and sidecar): no map applies
        _refuse_map_of_canonical(path, cmap)
        return read_experiment(path, check_plausibility, resampled=resampled)
    return read_mapped_table(path, cmap, check_plausibility, resampled=resampled,
                             rasters=rasters)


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
    whole = _read_table(path, cmap, check_plausibility, resampled=True,  # (gaps: cut here)
                        rasters=rate is not None)
    t = whole.time
    cuts = [0, *(int(i) + 1 for i in _validate.gap_indices(t)), t.size]
    parts = [(float(t[a]), float(t[b - 1])) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
    keep = [p for p in parts if p[1] - p[0] >= MIN_STRETCH_S]
    dropped = [list(p) for p in parts if p not in keep and p[1] > p[0]]  # (too short)
    held = held_channels(whole) if rate is not None else set()  # (once for the log)
    for a, b in list(keep) if rate is not None else ():
        thin = thin_channels(whole, a, b, held)
        if thin:  # (a slower channel's samples: too few to resample it there)
            keep.remove((a, b))
            warnings.warn(f"{path}: its stretch {a:.6g}..{b:.6g} s is left out: channel "
                          f"`{thin[0]}` has too few samples there to be resampled (a "
                          "slower channel needs 2 in it, a held one a value by its end)",
                          stacklevel=2)
    if not keep:
        raise DataError(f"{path}: no stretch between its time gaps lasts {MIN_STRETCH_S:g} s "
                        "with every channel logged in it; log without gaps")
    out = []
    for i, (a, b) in enumerate(keep):
        exp = whole.slice(a, b) if rate is None else resample_table(whole, rate, (a, b), held)
        exp.metadata.update(stretch_metadata(i, [a, b], len(keep), dropped))
        out.append(exp)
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
           "read_mapped_table", "resample_table"]
