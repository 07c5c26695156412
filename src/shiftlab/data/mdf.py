"""ASAM MDF4 logs (``.mf4``/``.mdf``) via ``asammdf``.

Each MDF channel may have its own time raster; :func:`read_mdf` maps the channels to the
canonical ones with a :class:`~shiftlab.data.channel_map.ChannelMap` (unit from the map,
else the MDF channel unit), converts units and resamples everything onto one uniform
grid (:func:`shiftlab.data.resample.resample`, anti-aliased).
"""

from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from shiftlab.data import validate as _validate
from shiftlab.data.channel_map import ChannelMap
from shiftlab.data.experiment import CANONICAL_COLUMNS, REQUIRED_COLUMNS, Experiment
from shiftlab.data.resample import SHORT_CHANNEL_S, STEP_CHANNELS, on_change, resample
from shiftlab.errors import DataError

MDF_SUFFIXES = (".mf4", ".mdf", ".dat")


def _open(path: Path):
    from asammdf import MDF

    if not path.exists():
        raise DataError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise DataError(f"{path}: the file is empty; expected an ASAM MDF4 log")
    logging.getLogger("asammdf").setLevel(logging.ERROR)
    try:
        return MDF(str(path))
    except Exception as e:  # asammdf raises many types on corrupt input
        raise DataError(
            f"{path}: not a readable MDF file ({type(e).__name__}: {e}); it may be "
            "truncated or corrupt: export it again"
        ) from None


def read_mdf_channels(path) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[str, str]]:
    """All numeric 1-D channels of an MDF file: ({name: (time [s], values)}, {name: unit}).

    Master (time) channels are skipped; a name repeated in several groups keeps the first.
    """
    path = Path(path)
    mdf = _open(path)
    chans: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    units: dict[str, str] = {}
    try:
        for g, grp in enumerate(mdf.groups):
            master = mdf.masters_db.get(g)
            for i, ch in enumerate(grp.channels):
                if i == master or ch.name in chans:
                    continue
                sig = mdf.get(group=g, index=i)
                x = np.asarray(sig.samples)
                if x.ndim != 1 or x.dtype.kind not in "biuf" or x.size < 2:
                    continue
                chans[ch.name] = (np.asarray(sig.timestamps, dtype=float), x.astype(float))
                units[ch.name] = str(sig.unit or "")
    except DataError:
        raise
    except Exception as e:
        raise DataError(
            f"{path}: could not read the MDF channels ({type(e).__name__}: {e}); the file "
            "may be truncated or corrupt: export it again"
        ) from None
    finally:
        mdf.close()
    if not chans:
        raise DataError(f"{path}: the MDF file has no numeric channels")
    return chans, units


def read_mdf(path, channel_map: ChannelMap | dict | None = None, rate: float = 100.0,
             check_plausibility: bool = True) -> Experiment:
    """Read a whole MDF4 log as one Experiment on a uniform ``rate`` [Hz] grid.

    Channels not in the map (nor a built-in alias) are ignored and listed in
    ``metadata["unmapped_channels"]``; ``metadata["channel_sources"]`` records which file
    channel and unit each canonical channel came from.  A logging gap in a channel is
    refused (resampling would invent the samples); :func:`read_mdf_stretches` reads
    such a log as the stretches between its gaps.
    """
    return _read_mdf(path, channel_map, rate, check_plausibility, split=False)[0]


def read_mdf_stretches(path, channel_map: ChannelMap | dict | None = None,
                       rate: float = 100.0, check_plausibility: bool = True,
                       ) -> list[Experiment]:
    """An MDF4 log as its stretches between logging gaps, each as :func:`read_mdf` reads a
    log without gaps (a logger that records around events, or pauses): a gap is a step
    above ``validate.GAP_FACTOR`` × a channel's median step in any channel but the gear
    (logged on change).  Each stretch has ``metadata["stretch"]`` (its index) and
    ``metadata["stretch_s"]`` (its [first, last] time [s]).  A channel is absent where it
    has a gap and before its first or after its last sample (the gear: before its first
    only; one that covers :data:`SHORT_CHANNEL_S` less than the others is listed in
    ``metadata["short_channels"]``), and a stretch is where every channel is present; one
    shorter than :data:`MIN_STRETCH_S` is dropped (listed in the others'
    ``metadata["dropped_stretches_s"]``)."""
    return _read_mdf(path, channel_map, rate, check_plausibility, split=True)


#: a stretch between logging gaps shorter than this [s] is dropped (no shift fits in it)
MIN_STRETCH_S = 0.2


def _stretch_bounds(timed: dict, held: set, rate: float) -> tuple[list, list, dict]:
    """([a, b] of every stretch in which every channel is logged, [a, b] of the dropped
    ones, {channel: [first, last]} of the channels that start or end inside the others);
    ``held``: the channels held between their samples (:func:`~shiftlab.data.resample.
    on_change`)."""
    measured = {c: t for c, (t, _) in timed.items() if c not in held}
    lo = min(float(t[0]) for t, _ in timed.values())
    hi = max(float(t[-1]) for t in measured.values())
    gaps, short = [], {}
    for c, (t, _) in timed.items():
        t0, t1 = float(t[0]), float(t[-1])
        gaps.append((lo, t0))  # absent before its first sample ...
        if c in measured:  # ... and after its last, and in its gaps
            gaps += [(t1, hi), *_validate.gap_spans(t)]
            if t0 - lo > SHORT_CHANNEL_S or hi - t1 > SHORT_CHANNEL_S:
                short[c] = [t0, t1]
    keep, dropped, a = [], [], lo
    for g0, g1 in sorted(gaps) + [(hi, hi)]:
        b = min(g0, hi)
        if b - a >= MIN_STRETCH_S:
            keep.append([a, b])
        elif b - a >= 2.0 / rate:  # (not the sliver between two channels' first samples)
            dropped.append([a, b])
        a = max(a, g1)
    return keep, dropped, short


def _read_mdf(path, channel_map, rate, check_plausibility, split) -> list[Experiment]:
    path = Path(path)
    src = str(path)
    cmap = channel_map if isinstance(channel_map, ChannelMap) else ChannelMap(
        dict(channel_map or {}))
    raw, units = read_mdf_channels(path)
    values = {k: x for k, (_, x) in raw.items()}
    m = cmap.apply(values, units, source=src)
    for c in REQUIRED_COLUMNS:
        if c != "time_s" and c not in m.channels:
            raise DataError(cmap.missing_message(c, list(raw), src,
                                                 used=[v[0] for v in m.sources.values()]))
    timed, glitches, held_set = {}, [], set()
    for canon, x in m.channels.items():
        if canon == "time_s":
            continue
        sname = m.sources[canon][0]
        t = raw[sname][0]
        _validate.check_finite(sname, x, src)
        _validate.check_finite(f"{sname}` time `t", t, src)
        _validate.check_time(t, f"{src}: channel `{sname}`")
        held = on_change(canon, t)  # the gear, a command logged on change: held between
        gap = None if held else _validate.find_gap(t)  # its samples, so no gap
        if gap is not None and not split:  # resampling would invent the missing samples
            r, step, med = gap
            raise DataError(
                f"{src}: channel `{sname}` has a gap of {step:.6g} s at t = {t[r - 1]:.6g} s "
                f"(its step is {med:.6g} s elsewhere); resampling would invent the missing "
                "samples: `shiftlab import --segment` (Python: read_mdf_stretches) reads the "
                "stretches between gaps, or log the missing samples")
        g = None if not check_plausibility else _validate.glitch_problem(
            canon, x, t, name=sname)  # on the file's own samples:
        if g:  # resampling smears them; said after the unit checks (a unit slip first)
            glitches.append(g.replace("at row", "at sample", 1))
        timed[canon] = (t, x)
        if held:
            held_set.add(canon)
    meta = {
        "source": src,
        "channel_sources": {k: list(v) for k, v in m.sources.items()},
        "unmapped_channels": m.unmapped,
    }
    if m.assumed:
        meta["assumed_units"] = {c: CANONICAL_COLUMNS[c] for c in m.assumed}
    if m.overridden:  # the config's unit replaced the one the file declares
        meta["unit_overrides"] = {k: {"file": f, "config": c}
                                  for k, (f, c) in m.overridden.items()}
    if not split:
        return _validate.refuse_glitches([_checked(resample(timed, rate, name=path.stem,
                                                   metadata=meta),
                                          f"{src} (resampled to {rate:g} Hz)", m,
                                          check_plausibility)], glitches, src)
    keep, dropped, short = _stretch_bounds(timed, held_set, rate)
    if not keep:
        raise DataError(f"{src}: no stretch between its logging gaps, in which every channel "
                        f"is logged, lasts {MIN_STRETCH_S:g} s; log without gaps")
    out = []
    for i, (a, b) in enumerate(keep):
        part = {c: (t, x) if c in held_set else (t[(t >= a) & (t <= b)],
                                                   x[(t >= a) & (t <= b)])
                for c, (t, x) in timed.items()}
        info = stretch_metadata(i, [a, b], len(keep), dropped,
                                {m.sources[c][0]: v for c, v in short.items()})
        exp = resample(part, rate, name=path.stem, metadata={**meta, **info},
                       t_start=a, t_end=b, step_channels=STEP_CHANNELS | held_set)
        label = f"{src} (its stretch {a:.6g}..{b:.6g} s, resampled to {rate:g} Hz)"
        out.append(_checked(exp, label, m, check_plausibility))
    return _validate.refuse_glitches(out, glitches, src)


def stretch_metadata(i: int, span: list, n_stretches: int, dropped: list,
                     short: dict | None = None) -> dict:
    """The metadata of stretch ``i`` (its [first, last] time ``span`` [s]) of a log read as
    ``n_stretches`` (``dropped``: the [a, b] left out as too short; ``short``: file channel
    -> [first, last] of those logged over less of the log); ``stretches`` only where the
    log was split or something was left out (:func:`~shiftlab.data.segment.
    stretch_notes` says it then)."""
    info = {"stretch": i, "stretch_s": list(span)}
    if n_stretches > 1 or dropped or short:
        info["stretches"] = n_stretches
    if dropped:
        info["dropped_stretches_s"] = dropped
    if short:
        info["short_channels"] = short
    return info


def _checked(exp: Experiment, src: str, m, check_plausibility: bool) -> Experiment:
    """``exp``, checked for plausibility unless off (the config's unit overrides named)."""
    if check_plausibility:
        try:
            _validate.check_plausibility(exp, src, glitches=False)  # (raw: checked)
        except DataError as e:
            if not m.overridden:
                raise
            said = ", ".join(f"`{k}` `{f}` by `{c}`" for k, (f, c) in m.overridden.items())
            raise DataError(f"{e}; note: the config's units replaced the file's ({said}): "
                            "drop those [data] units entries to use the file's") from None
    return exp


def write_mdf(exp_or_signals, path, overwrite: bool = False) -> Path:
    """Write an MDF4 file with asammdf (mainly for tests and export).

    ``exp_or_signals`` is an Experiment (one group, canonical names and units) or a dict
    ``{name: (time [s], values, unit)}``; channels sharing a time array share a group.
    Atomic, and refuses to overwrite unless ``overwrite=True``.
    """
    from asammdf import MDF, Signal

    path = Path(path)
    if path.exists() and not overwrite:
        raise DataError(f"{path} already exists; pass overwrite=True to replace it")
    if isinstance(exp_or_signals, Experiment):
        e = exp_or_signals
        sigs = {k: (e.time, v, CANONICAL_COLUMNS.get(k, "")) for k, v in e.channels.items()}
    else:
        sigs = dict(exp_or_signals)
    groups: list[tuple[np.ndarray, list]] = []
    for name, (t, x, unit) in sigs.items():
        t = np.asarray(t, dtype=float)
        s = Signal(np.asarray(x, dtype=float), t, unit=str(unit), name=str(name))
        for gt, members in groups:
            if gt.shape == t.shape and np.array_equal(gt, t):
                members.append(s)
                break
        else:
            groups.append((t, [s]))
    mdf = MDF(version="4.10")
    for _, members in groups:
        mdf.append(members)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".mf4", dir=path.parent)
    os.close(fd)
    try:
        out = mdf.save(tmp, overwrite=True)
        mdf.close()
        os.replace(out, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


__all__ = ["MDF_SUFFIXES", "read_mdf", "read_mdf_channels", "read_mdf_stretches",
           "write_mdf"]
