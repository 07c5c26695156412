"""Cut single upshifts out of a long drive log.

Detection, in order of preference:

* ``gear`` channel present: the shift command is the first sample at which the (rounded)
  gear changes from ``from_gear`` to ``to_gear``.
* otherwise the speed ratio r = turbine / propshaft speed (samples with propshaft speed
  below ``min_propshaft_rpm`` are ignored).  Each sample is labelled "in from-gear" when
  |r / R_from - 1| < ``ratio_tol`` and "in to-gear" likewise; an upshift is a stay of at
  least ``min_dwell_s`` in the from-gear band followed (with nothing else labelled in
  between) by a stay of at least ``min_dwell_s`` in the to-gear band.  The two bands and
  the dwell give the hysteresis.  The start of the ratio change is the straight line
  through the last from-gear-band sample and the first to-gear-band sample, extrapolated
  back to R_from; the command time is that minus ``ratio_delay_s`` (default 0.27 s =
  typical fill time 0.15 s + torque phase 0.12 s of a clutch-to-clutch 1-2 upshift,
  during which the ratio does not move yet).

Each segment is ``log.slice(t_cmd - before, t_cmd + after)`` with the absolute time axis
kept; its metadata records ``event_index``, ``command_time_s``, ``detection`` and
``source_log``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shiftlab.data.experiment import Experiment
from shiftlab.errors import DataError

#: gear ratios 1..4 of the reference transmission
GEAR_RATIOS = (2.393, 1.450, 1.000, 0.677)
#: typical time from the shift command to the start of the ratio change [s]
RATIO_DELAY_S = 0.27


def _runs(labels: np.ndarray) -> list[tuple[int, int, int]]:
    """Runs of equal non-zero labels: (label, first index, last index)."""
    idx = np.flatnonzero(labels)
    runs: list[tuple[int, int, int]] = []
    for i in idx:
        lab = int(labels[i])
        if runs and runs[-1][0] == lab:
            # also merges a band re-entered after unlabelled samples (noise, flare)
            runs[-1] = (lab, runs[-1][1], int(i))
        else:
            runs.append((lab, int(i), int(i)))
    return runs


#: on-coming pressure command [bar] whose upward crossing marks the fill start (= the
#: command)
FILL_START_BAR = 1.0
#: measured on-coming pressure [bar] (10 Hz-smoothed) whose upward crossing finds the
#: fill's pressure rise; the rise start is traced back from it (:func:`refine_by_pressure`)
FILL_RISE_BAR = 0.3
#: how far above its pre-rise level the smoothed measured pressure counts as risen [bar]
FILL_RISE_MARGIN_BAR = 0.05
#: how far before a located event the fill start is searched [s]
FILL_LOOKBACK_S = 1.5


def refine_by_pressure(log: Experiment, times, threshold_bar: float = FILL_START_BAR,
                       lookback_s: float = FILL_LOOKBACK_S, keep_within_s: float = 0.0,
                       first: bool = False):
    """Move each event time back to the on-coming clutch's fill start, when logged.

    A logged ``gear`` is often the *actual* gear, which changes at synchronisation, not at
    the command; the ratio rule estimates the command from typical phase times.  The
    last upward crossing of ``threshold_bar`` by the on-coming pressure command in
    ``[t - lookback_s, t]`` is the command (the fast fill steps it up there).  Without a
    command channel the measured pressure (10 Hz-smoothed) is used: it lags the command
    through the fill (it crosses 1 bar only at the fill's end, ~0.16 s late on the
    plant), so the command is where its rise started: from its last crossing of
    ``FILL_RISE_BAR`` back to the last sample within ``FILL_RISE_MARGIN_BAR`` of its level
    0.15-0.4 s before that crossing (on plant shifts 18-22 ms after the command, σ 2-7
    ms, at 100 and 1000 Hz).  An event already within ``keep_within_s`` of the found time
    is kept as it is (a gear channel that reports the commanded gear is exact;
    smoothing would only blur it).  ``first``: the first crossing in the window instead
    of the last (a record of one shift, whose fill may dip below the threshold again).
    """
    col = next((c for c in ("oncoming_pressure_cmd_bar", "oncoming_pressure_bar") if c in log),
               None)
    if col is None:
        return np.asarray(times, dtype=float), False
    t, p = log.time, np.asarray(log[col], dtype=float)
    measured = col == "oncoming_pressure_bar"
    if measured:
        threshold_bar = min(threshold_bar, FILL_RISE_BAR)
        if t.size > 12:
            from scipy.signal import butter, sosfiltfilt

            fs = 1.0 / np.median(np.diff(t))
            if fs > 25.0:
                p = sosfiltfilt(butter(2, 10.0, fs=fs, output="sos"), p)
    up = np.flatnonzero((p[:-1] < threshold_bar) & (p[1:] >= threshold_bar)) + 1
    out, moved = [], False
    for te in np.asarray(times, dtype=float):
        cand = up[(t[up] <= te + 1e-9) & (t[up] >= te - lookback_s)]
        if cand.size:
            k = cand[0] if first else cand[-1]
            if measured:  # back to where the rise started
                pre = (t >= t[k] - 0.4) & (t <= t[k] - 0.15)
                base = float(np.median(p[pre])) if pre.any() else float(p[max(k - 1, 0)])
                j = k
                while j > 0 and p[j] > base + FILL_RISE_MARGIN_BAR and t[k] - t[j] < 0.3:
                    j -= 1
                tc = float(t[j])
            else:  # interpolate the crossing between samples k-1 and k
                a, b = p[k - 1], p[k]
                frac = (threshold_bar - a) / (b - a) if b != a else 0.0
                tc = t[k - 1] + frac * (t[k] - t[k - 1])
            if te - tc > keep_within_s:
                out.append(tc)
                moved = True
            else:
                out.append(te)
        else:
            out.append(te)
    return np.asarray(out), moved


def locate_command(exp: Experiment) -> Experiment:
    """``exp`` with its shift command located when its file does not give one.

    A record with ``command_time_s`` (or the plant's ``shift_command_time_s``) in its
    metadata, or whose time axis runs from before 0 (time since the command, shiftlab's
    convention), is returned as it is.  Otherwise a command at t = 0 would leave no samples
    before it (a clock that starts at 0) or lie outside the record: the command is put at
    the on-coming clutch's fill start by :func:`refine_by_pressure` (the rule ``shiftlab
    import`` uses: the pressure command's first crossing of the fill level, else the start
    of the measured pressure's last rise), recorded as ``command_time_s`` with
    ``command_time_source`` (and ``command_time_located``, which ``import`` drops when it
    writes the file), and a warning says so.  A record with no fill found keeps t = 0, with
    a warning when that leaves no samples before the command.
    """
    import warnings

    md = exp.metadata
    t = exp.time
    if "command_time_s" in md or "shift_command_time_s" in md or t[0] < 0.0 <= t[-1]:
        return exp
    src = md.get("source", exp.name)
    col = next((c for c in ("oncoming_pressure_cmd_bar", "oncoming_pressure_bar") if c in exp),
               None)
    # the command's first crossing (its fill may dip below the level again); the measured
    # pressure's last rise (noise around a residual pressure crosses early)
    (tc,), found = refine_by_pressure(exp, [t[-1]], lookback_s=np.inf,
                                      first=col == "oncoming_pressure_cmd_bar")
    if not found:
        if t[0] >= 0.0 and col is not None:
            warnings.warn(f"{src}: no `command_time_s` in the file, its time axis does not run "
                          "from before 0, and no on-coming fill was found to place the shift "
                          "command: it is taken at t = 0, with no samples before it; "
                          + command_hint(src), stacklevel=3)
        return exp
    how = (f"the fill start of `{col}` (its crossing of {FILL_START_BAR:g} bar)"
           if col == "oncoming_pressure_cmd_bar" else
           f"the start of the rise of the measured `{col}`")
    warnings.warn(f"{src}: no `command_time_s` in the file and its time axis does not run "
                  f"from before 0: the shift command is placed at t = {tc:.4f} s, {how}; "
                  + command_hint(src), stacklevel=3)
    meta = {**md, "command_time_s": float(tc), "command_time_located": True,
            "command_time_source": f"{how}, placed by shiftlab (the file gave no command "
                                   "time)"}
    return Experiment(t, exp.channels, meta, exp.name)


def command_hint(source) -> str:
    """How to give a file's shift command time: its sidecar, by name and structure."""
    side = Path(str(source)).name + ".json"
    return (f"to set it, write the sidecar {side} beside the file: "
            '`{"metadata": {"command_time_s": <t [s] on its time axis>}}`')


def detect_upshifts(log: Experiment, from_gear: int = 1, to_gear: int = 2, *,
                    gear_ratios=GEAR_RATIOS, ratio_tol: float = 0.03,
                    min_dwell_s: float = 0.1, min_propshaft_rpm: float = 100.0,
                    ratio_delay_s: float = RATIO_DELAY_S,
                    use_gear: bool | None = None,
                    use_pressure: bool = True) -> tuple[np.ndarray, str]:
    """Command times [s] of the ``from_gear`` -> ``to_gear`` shifts and the method used.

    Events are located from the gear channel or the speed ratio, then refined to the
    on-coming fill start when a pressure is logged (:func:`refine_by_pressure`).
    """
    times, how = _locate_upshifts(log, from_gear, to_gear, gear_ratios=gear_ratios,
                                  ratio_tol=ratio_tol, min_dwell_s=min_dwell_s,
                                  min_propshaft_rpm=min_propshaft_rpm,
                                  ratio_delay_s=ratio_delay_s, use_gear=use_gear)
    if use_pressure and times.size:
        keep = 0.05 if how == "gear" else 0.0
        times, moved = refine_by_pressure(log, times, keep_within_s=keep)
        if moved:
            how += "+pressure"
    return times, how


def _locate_upshifts(log, from_gear, to_gear, *, gear_ratios, ratio_tol, min_dwell_s,
                     min_propshaft_rpm, ratio_delay_s, use_gear):
    t = log.time
    if use_gear is None:
        use_gear = "gear" in log
    if use_gear:
        g = np.rint(log["gear"])
        hit = np.flatnonzero((g[:-1] == from_gear) & (g[1:] == to_gear)) + 1
        return t[hit].astype(float), "gear"
    log.require(("turbine_speed_rpm", "propshaft_speed_rpm"))
    for gear in (from_gear, to_gear):
        if not 1 <= gear <= len(gear_ratios):
            raise DataError(
                f"gear {gear} has no ratio; `gear_ratios` lists gears 1-{len(gear_ratios)}"
            )
    r1, r2 = gear_ratios[from_gear - 1], gear_ratios[to_gear - 1]
    nt, npr = log["turbine_speed_rpm"], log["propshaft_speed_rpm"]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(npr > min_propshaft_rpm, nt / npr, np.nan)
    labels = np.zeros(t.size, dtype=int)
    labels[np.abs(r / r1 - 1.0) < ratio_tol] = 1
    labels[np.abs(r / r2 - 1.0) < ratio_tol] = 2
    # other gears break a from->to sequence
    for k, rk in enumerate(gear_ratios, start=1):
        if k not in (from_gear, to_gear):
            labels[np.abs(r / rk - 1.0) < ratio_tol] = 3
    labels[np.isnan(r)] = 3
    runs = [
        (lab, a, b) for lab, a, b in _runs(labels)
        if lab == 3 or t[b] - t[a] >= min_dwell_s
    ]
    times = []
    for (l1, _, b1), (l2, a2, _) in zip(runs[:-1], runs[1:], strict=True):
        if l1 == 1 and l2 == 2:
            # straight line through the last from-gear and first to-gear samples,
            # extrapolated back to R1: where the ratio change started
            slope = (r[a2] - r[b1]) / (t[a2] - t[b1])
            start = t[b1] + (r1 - r[b1]) / slope if slope * (r2 - r1) > 0 else t[b1]
            times.append(min(start, t[b1]) - ratio_delay_s)
    return np.asarray(times, dtype=float), "ratio"


#: command to synchronization of a 1-2 upshift, at most [s] (plant.md: 0.6-0.8 s): a
#: window that starts this soon after another shift's command holds part of that shift
SHIFT_SPAN_S = 0.8


def segment_upshifts(log: Experiment, before: float = 0.5, after: float = 1.5,
                     from_gear: int = 1, to_gear: int = 2, **detect_kw) -> list[Experiment]:
    """Segments [t_cmd - before, t_cmd + after] [s] around each detected upshift.

    ``detect_kw`` go to :func:`detect_upshifts` (``ratio_tol``, ``ratio_delay_s``,
    ``use_gear``, ...).  A window cut by the log's ends is kept (metadata
    ``window_truncated``) if it still holds the command.  A window that also holds
    another detected upshift's command lists those (metadata ``overlaps``: their
    segment names; :func:`overlap_warnings` words them).
    """
    return segment_stretches([log], before, after, from_gear, to_gear, **detect_kw)


def segment_stretches(stretches, before: float = 0.5, after: float = 1.5,
                      from_gear: int = 1, to_gear: int = 2, **detect_kw) -> list[Experiment]:
    """:func:`segment_upshifts` over the stretches of one log between its logging gaps
    (:func:`~shiftlab.data.load.load_log_stretches`), numbered through the log: a
    window is cut by a gap as by the log's ends."""
    if before < 0 or after <= 0:
        raise DataError(f"`before` must be >= 0 and `after` > 0 seconds (got {before}, {after})")
    segs, first = [], 0
    for log in stretches:
        times, how = detect_upshifts(log, from_gear, to_gear, **detect_kw)
        segs += _cut(log, times, how, before, after, (from_gear, to_gear), first)
        first += len(times)
    return segs


def _cut(log, times, how, before, after, gears, first) -> list[Experiment]:
    """The segments of ``log`` around the commands ``times`` of the ``gears`` (from, to)
    shift, numbered from ``first``."""
    tag = f"{gears[0]}{gears[1]}"
    segs = []
    for k, tc in enumerate(times, start=first):
        t0, t1 = tc - before, tc + after
        m = (log.time >= t0) & (log.time <= t1)
        if m.sum() < 2 or not (log.time[0] <= tc <= log.time[-1]):
            continue
        seg = log.slice(t0, t1)
        for stale in ("shift_command_time_s", "commands", "phases"):  # the log's, not
            seg.metadata.pop(stale, None)  # this segment's (command_time_s is)
        seg.name = f"{log.name}_{tag}_{k:03d}"
        seg.metadata.update({
            "event_index": k,
            "command_time_s": float(tc),
            "detection": how,
            "source_log": log.name,
            "window_s": [float(t0), float(t1)],
            "window_truncated": bool(t0 < log.time[0] or t1 > log.time[-1]),
            "shift": f"{gears[0]}-{gears[1]}",
        })
        # another shift in the window: its command, or its shift after a command just
        # before the window (identify then finds two upshifts in the file)
        seg.metadata["overlaps"] = [f"{log.name}_{tag}_{j:03d}"
                                    for j, tj in enumerate(times, start=first)
                                    if j != k and t0 - SHIFT_SPAN_S <= tj <= t1]
        segs.append(seg)
    return segs


def count_upshifts(exp: Experiment) -> int:
    """How many 1-2 upshifts ``exp`` holds, by gear or speed ratio (0 where it has no
    signals to tell by)."""
    try:
        return int(detect_upshifts(exp, use_pressure=False)[0].size)
    except DataError:
        return 0


def refuse_drive_log(exp: Experiment, path) -> None:
    """A file holding several 1-2 upshifts is a drive log, not a shift: fitting it, or
    optimizing on it, as one would be silently wrong (its pre-command window, its
    first-sample start, its command at the last shift)."""
    n = count_upshifts(exp)
    if n > 1:
        raise DataError(f"{path}: holds {n} 1-2 upshifts over {exp.time[-1] - exp.time[0]:.3g} "
                        "s, a drive log; shiftlab takes one shift per file: cut it with "
                        f"`shiftlab import {path} --config FILE.toml --out DIR` ([data] "
                        "segment = true)")


def stretch_notes(path, stretches) -> list[str]:
    """What reading ``path`` as ``stretches`` between logging gaps left out, in words
    (nothing for a log without gaps)."""
    meta = stretches[0].metadata if stretches else {}
    if "stretches" not in meta:
        return []
    spans = ", ".join(f"{a:.3f}..{b:.3f} s" for a, b in
                      (s.metadata["stretch_s"] for s in stretches))
    out = [f"{path}: logging gaps split it into {len(stretches)} stretches ({spans}); "
           "a shift across a gap is not cut"]
    dropped = meta.get("dropped_stretches_s")
    if dropped:
        out.append(f"{path}: dropped {len(dropped)} stretch(es) too short to hold a shift ("
                   + ", ".join(f"{a:.3f}..{b:.3f} s" for a, b in dropped) + ")")
    for name, (a, b) in (meta.get("short_channels") or {}).items():
        out.append(f"{path}: channel `{name}` is logged only from {a:.3f} to {b:.3f} s, so "
                   "the log outside that is left out; leave the channel out of the channel "
                   "map (if optional) or log it throughout")
    return out


def overlap_warnings(segments) -> list[str]:
    """One line per segment whose window holds (part of) another shift (``overlaps``) or
    is cut by the log's start or end (``window_truncated``)."""
    out = []
    t_cmd = {s.name: s.metadata.get("command_time_s") for s in segments}
    for s in segments:
        for other in s.metadata.get("overlaps") or ():
            dt = t_cmd.get(other)
            gap = ("" if dt is None else
                   f", its command {dt - s.metadata['command_time_s']:+.3g} s away")
            out.append(f"{s.name}: its window also holds (part of) the shift of {other}{gap}; "
                       "identify would find two upshifts in it: shorten --before/--after "
                       "below the gap, or leave one of the two files out of identify")
        if s.metadata.get("window_truncated"):
            w = s.metadata.get("window_s") or [np.nan, np.nan]
            by = ("start or end, or a logging gap" if "stretches" in s.metadata
                  else "start or end")
            out.append(f"{s.name}: its window {w[0]:.3f}..{w[1]:.3f} s is cut by the log's "
                       f"{by} (it spans {s.time[0]:.3f}..{s.time[-1]:.3f} s): it may "
                       "miss the pre-command window or the end of the shift")
    return out


__all__ = ["GEAR_RATIOS", "RATIO_DELAY_S", "count_upshifts", "detect_upshifts",
           "overlap_warnings", "refuse_drive_log", "segment_stretches", "segment_upshifts",
           "stretch_notes"]
