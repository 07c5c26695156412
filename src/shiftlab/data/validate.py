"""Checks of loaded tables: structure (numbers, finiteness, time axis) and plausibility.

Every error names the source (file), the column and the row, and says how to fix it.
Row numbers are 0-based data rows; for CSV files the file line is given too (the header
is line 1).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from shiftlab.data import units as _units
from shiftlab.data.experiment import CANONICAL_COLUMNS, REQUIRED_COLUMNS, Experiment
from shiftlab.errors import DataError, suggest

#: a speed channel whose peak stays below this [rpm] is a dead sensor / wrong channel
NEAR_ZERO_RPM = 50.0
#: pressures below this [bar] are more than sensor noise (gauge pressure is >= 0)
NEGATIVE_PRESSURE_TOL_BAR = 0.5
#: a record shorter than this [s] cannot be a shift log (~0.6-0.8 s command to sync): its
#: time is in the wrong unit
MIN_SPAN_S = 0.05

SPEED_COLUMNS = ("engine_speed_rpm", "turbine_speed_rpm", "propshaft_speed_rpm")
PRESSURE_COLUMNS = (
    "offgoing_pressure_bar",
    "oncoming_pressure_bar",
    "offgoing_pressure_cmd_bar",
    "oncoming_pressure_cmd_bar",
)
TORQUE_COLUMNS = ("propshaft_torque_Nm", "engine_torque_Nm", "engine_torque_request_Nm")

# Lower bounds and ratios (a unit slip is a factor of 10 or more; each bound keeps a
# factor of 2 or more to the plant's and the tests' data, see tests/test_data_io.py):
#: a torque whose peak stays below this [N*m] is dead or not in N*m: a running engine
#: overcomes its own friction (10 N*m and more) and drives the car through the shift
NEAR_ZERO_NM = 1.0
#: the propshaft torque peak is at least this times the engine torque peak: a forward gear
#: (>= ~0.6) times the converter's torque ratio (>= 1) times the efficiency (>= ~0.85)
#: gives >= ~0.5 (the plant ~2); kN*m declared as N*m gives ~0.002.  (Too large a
#: propshaft torque, N*mm as N*m, exceeds 20000 N*m.)
MIN_OUTPUT_TORQUE_RATIO = 0.1
#: ... checked when the engine torque peaks at this [N*m] or more (under load)
LOADED_ENGINE_NM = 20.0
#: an applied clutch's pressure peaks above this [bar]: its return spring (~1 bar) plus
#: the torque it holds (line pressures are 4-25 bar: MPa declared as bar gives 0.4-2.5)
MIN_APPLIED_PRESSURE_BAR = 2.0
#: the most torque one bar of clutch pressure holds [N*m/bar] (clutch packs 20-100, the
#: plant 45): a pressure peak below engine torque / this cannot transmit the engine torque
MAX_CLUTCH_NM_PER_BAR = 200.0
#: a measured pressure's peak and its command's agree within this factor (a solenoid's
#: gain is about 1; a command above what the line pressure delivers reads up to ~3)
PRESSURE_COMMAND_FACTOR = 5.0


def where(row: int, csv: bool | int) -> str:
    """'row r' (0-based data row), plus the file line for CSV files (``csv``: the lines
    before the data, True for the header alone, 2 with a units row; 0 for Parquet)."""
    return f"row {row} (line {row + 1 + int(csv)})" if csv else f"row {row}"


def numeric_frame(df: pd.DataFrame, source: str, csv: bool = False) -> pd.DataFrame:
    """Check that every column is numeric; name the first text cell (column, row, value)."""
    out = {}
    for c in df.columns:
        s = df[c]
        if pd.api.types.is_datetime64_any_dtype(s) or pd.api.types.is_timedelta64_dtype(s):
            what = "timestamps" if pd.api.types.is_datetime64_any_dtype(s) else "durations"
            raise DataError(  # as numbers they are nanoseconds, not the seconds expected
                f"{source}: column `{c}` holds {what} ({s.dtype}), not numbers in its unit; "
                "convert it, e.g. to seconds since the log's start: "
                "`(t - t.iloc[0]).dt.total_seconds()`")
        if pd.api.types.is_bool_dtype(s):
            s = s.astype(float)
        if not pd.api.types.is_numeric_dtype(s):
            num = pd.to_numeric(s, errors="coerce")
            bad = num.isna() & s.notna()
            if bad.any():
                r = int(np.flatnonzero(bad.to_numpy())[0])
                units = (" If that line names units: shiftlab reads a units row under the "
                         "header when its cells are units it knows (rpm, N*m, bar, s, ...) "
                         "or `-`; correct its spelling") if csv == 1 and r == 0 else ""
                raise DataError(
                    f"{source}: column `{c}` has text {s.iloc[r]!r} at {where(r, csv)}; "
                    "every value must be a number (use an empty cell for a missing value, "
                    f"then fix or drop that row).{units}"
                )
            s = num
        out[c] = s.to_numpy(dtype=float)
    return pd.DataFrame(out, index=df.index)


def check_rows(n: int, source: str) -> None:
    if n == 0:
        raise DataError(
            f"{source}: has a header but no data rows; a shift needs at least 2 samples "
            "(typically 100 or more)"
        )
    if n == 1:
        raise DataError(
            f"{source}: has only 1 sample; a shift needs at least 2 samples "
            "(typically 100 or more)"
        )


def check_required(columns, source: str, required=tuple(REQUIRED_COLUMNS)) -> None:
    """DataError for the first missing required column, with the closest present name."""
    cols = [str(c) for c in columns]
    for c in required:
        if c not in cols:
            raise DataError(
                f"{source}: missing required channel `{c}`{suggest(c, cols)}; rename the "
                "column to the canonical name or load the file with a ChannelMap"
            )


def _runs(mask: np.ndarray) -> tuple[int, int, int]:
    """(first index, last index of the first run, total count) of True in mask."""
    idx = np.flatnonzero(mask)
    first = int(idx[0])
    last = first
    for i in idx[1:]:
        if i != last + 1:
            break
        last = int(i)
    return first, last, int(idx.size)


def raster_stride(values: np.ndarray) -> int | None:
    """Every how many rows a channel logged at a slower raster than the table holds a
    value (a multi-raster export: empty cells between its samples): the median step
    between its values, where every non-finite cell is empty (NaN), at least two hold
    values and that step is 2 rows or more; else None.  (A gap in its own samples is
    then resampling's to refuse, in seconds.)"""
    x = np.asarray(values, float)
    ok = ~np.isnan(x)
    if ok.all() or ok.sum() < 2 or not np.isfinite(x[ok]).all():
        return None
    med = float(np.median(np.diff(np.flatnonzero(ok))))
    return int(round(med)) if med >= 2 else None


def check_finite(name: str, values: np.ndarray, source: str, csv: bool = False) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        a, b, n = _runs(bad)
        rows = f"rows {a}-{b}" if b > a else where(a, csv)
        kind = "NaN/empty" if np.isnan(values[a]) else "infinite"
        more = f" ({n} non-finite values in total)" if n > b - a + 1 else ""
        raise DataError(
            f"{source}: channel `{name}` is {kind} at {rows}{more}; fill the gap "
            "(e.g. interpolate) or cut those rows before loading"
        )


def check_time(t: np.ndarray, source: str, csv: bool = False) -> None:
    d = np.diff(t)
    if np.any(d <= 0):
        r = int(np.argmax(d <= 0)) + 1
        what = "repeats" if d[r - 1] == 0 else "goes back to"
        raise DataError(
            f"{source}: `time_s` must be strictly increasing; {where(r, csv)} {what} "
            f"{t[r]:.9g} s after {t[r - 1]:.9g} s; sort the rows and drop duplicated "
            "timestamps"
        )


#: how to declare a unit, from the command line and from Python
UNIT_HINT = ("declare its unit (`[data] units = { <file channel> = \"unit\" }` in the "
             "--config TOML; Python: a ChannelMap) or convert the channel")

#: a time step this many times the median step is a gap (a few lost samples are not)
GAP_FACTOR = 3.0
#: steps deviating from the median by more than this fraction count as another rate
#: (a CAN logger's ±2 ms jitter at 100 Hz moves steps by up to 40 %: not another rate) ...
RATE_DEVIATION = 0.5
#: ... and more than this share of such steps means mixed sampling rates (not jitter)
MIXED_SHARE = 0.05


def sampling_problem(t: np.ndarray, csv: bool = False) -> str | None:
    """A gap or mixed sampling rates in a strictly increasing time axis (or None).

    Identification and segmentation assume one sample rate; interpolating over a gap
    would invent data, so both are reported (by :func:`plausibility`) with the row and
    the fix.
    """
    d = np.diff(np.asarray(t, float))
    if d.size < 2:
        return None
    med = float(np.median(d))
    off = np.abs(d - med) > RATE_DEVIATION * med
    if off.mean() > MIXED_SHARE:
        r = int(np.argmax(off)) + 1
        lo, hi = float(d.min()), float(d.max())
        return (
            f"`time_s` mixes sampling rates, or its time stamps jitter by more than half a "
            f"step (steps from {lo:.6g} s to {hi:.6g} s, first off-rate step at "
            f"{where(r, csv)}); resample the file to one rate (`[data] rate_hz`; Python: "
            "shiftlab.data.resample) or log at one rate"
        )
    gap = find_gap(t)
    if gap is not None:
        r, step, med = gap
        return (
            f"`time_s` has a gap of {step:.6g} s before {where(r, csv)} "
            f"(the step is {med:.6g} s elsewhere); cut the file at the gap or log the "
            "missing samples"
        )
    return None


def gap_indices(t) -> np.ndarray:
    """The i with t[i+1] − t[i] above :data:`GAP_FACTOR` × the median step of ``t``."""
    d = np.diff(np.asarray(t, float))
    if d.size < 2:
        return np.zeros(0, dtype=int)
    return np.flatnonzero(d > GAP_FACTOR * float(np.median(d)))


def gap_spans(t) -> list[tuple[float, float]]:
    """Every gap of ``t`` as (last time before it, first time after it) [s]."""
    t = np.asarray(t, float)
    return [(float(t[i]), float(t[i + 1])) for i in gap_indices(t)]


def find_gap(t) -> tuple[int, float, float] | None:
    """The first gap of ``t`` (:func:`gap_indices`): (index of the sample after it, the
    step [s], the median step [s]), or None."""
    i = gap_indices(t)
    if i.size == 0:
        return None
    d = np.diff(np.asarray(t, float))
    return int(i[0]) + 1, float(d[i[0]]), float(np.median(d))


#: a run of samples that leaves both its neighbours and comes back ...
GLITCH_RUN = 3
#: ... by more than this (per measured channel, its unit; at 100 Hz and faster, scaled
#: up with the step below: :func:`glitch_floor`) is a logging glitch (a lost or "not
#: available" frame: 8191.875 rpm, a torque read as 0), not physics.  On the truth plant
#: no run departs by more than 58 rpm, 64 N*m or 0.3 bar (40 shifts, 20-1000 Hz), on
#: strongly varied calibrations (``plant --excite 1``) at 100 Hz by less than half these
GLITCH_FLOOR = {**{c: 300.0 for c in SPEED_COLUMNS}, "propshaft_torque_Nm": 200.0,
                "engine_torque_Nm": 200.0, "offgoing_pressure_bar": 5.0,
                "oncoming_pressure_bar": 5.0}
#: the longest run [samples] of any value counted per channel: a speed cannot jump and
#: come back within 3 samples (inertia); a torque or pressure can in 2 (a 20 ms torque
#: cut, a fast-fill pulse), so only single samples there, and the engine torque (an
#: ECU's estimate, cut for a combustion or two) not at all.  Runs of exact zeros up to
#: :data:`GLITCH_RUN` samples between neighbours above a quarter of the floor count on
#: every channel: a lost frame read as 0, which no sensor with noise logs
GLITCH_MAX_RUN = {**{c: GLITCH_RUN for c in SPEED_COLUMNS}, "propshaft_torque_Nm": 1,
                  "engine_torque_Nm": 0, "offgoing_pressure_bar": 1,
                  "oncoming_pressure_bar": 1}


def glitch_floor(channel: str, dt: float) -> float | None:
    """:data:`GLITCH_FLOOR` of ``channel`` at a sample step ``dt`` [s] (None: not checked):
    × dt/10 ms below 100 Hz, where the physics moves further between samples."""
    f = GLITCH_FLOOR.get(channel)
    return None if f is None else f * max(1.0, float(dt) / 0.01)


def glitch_rows(x, floor: float, max_run: int = GLITCH_RUN) -> np.ndarray:
    """First rows of the glitches of ``x``.  A sample is off when it departs from the
    median of the 2·:data:`GLITCH_RUN` + 1 samples around it by more than ``floor``; a
    glitch is a run of 1..``max_run`` off samples each more than ``floor`` beyond both of
    the run's neighbours (on one side), which agree within ``floor``/2, or a run of up to
    :data:`GLITCH_RUN` exact zeros between neighbours above ``floor``/4 (a lost frame)."""
    from scipy.ndimage import median_filter

    x = np.asarray(x, float)
    n = x.size
    if n < 3:
        return np.zeros(0, dtype=int)
    dev = x - median_filter(x, size=2 * GLITCH_RUN + 1, mode="nearest")
    off = (np.abs(dev) > floor) | ((x == 0.0) & (np.abs(dev) > 0.25 * floor))  # (lost: 0)
    edges = np.flatnonzero(np.diff(np.r_[0, off.astype(int), 0]))
    rows = []
    for i, j in zip(edges[::2], edges[1::2], strict=True):  # runs [i, j) of off samples
        if i == 0 or j == n or j - i > GLITCH_RUN:
            continue  # at the record's ends, or too long to be a glitch
        a, b, run = x[i - 1], x[j], x[i:j]
        if abs(b - a) >= 0.5 * floor:
            continue  # the signal moved across it: a step, not a glitch
        zero = np.all(run == 0.0) and min(a, b) > 0.25 * floor
        away = np.all(run - max(a, b) > floor) or np.all(min(a, b) - run > floor)
        if zero or (j - i <= max_run and away):
            rows.append(i)
    return np.asarray(rows, dtype=int)


def glitch_problem(channel: str, x, t, name: str | None = None,
                   csv: bool = False) -> str | None:
    """The logging glitches of the canonical ``channel`` (called ``name`` in the file) in
    words, or None (none, or a channel not checked)."""
    t = np.asarray(t, float)
    floor = glitch_floor(channel, np.median(np.diff(t)) if t.size > 1 else 0.01)
    if floor is None:
        return None
    rows = glitch_rows(x, floor, GLITCH_MAX_RUN[channel])
    if rows.size == 0:
        return None
    label = f"`{channel}`" if name in (None, channel) else f"`{name}` (read as `{channel}`)"
    r = int(rows[0])
    more = f" (and {rows.size - 1} more)" if rows.size > 1 else ""
    return (f"{label} jumps from {x[r - 1]:.6g} to {x[r]:.6g} and back at {where(r, csv)} (t "
            f"= {t[r]:.6g} s){more}, faster than any shift moves it: a logging glitch (a "
            "lost or 'not available' frame); remove or interpolate those rows, or log "
            "without them")


def refuse_glitches(out: list, glitches: list, src: str) -> list:
    """``out``, unless the log's own samples have logging glitches (then a DataError)."""
    if glitches:
        more = f" (and {len(glitches) - 1} more channel(s): " + "; ".join(glitches[1:]) + ")" \
            if len(glitches) > 1 else ""
        raise DataError(f"{src}: channel {glitches[0]}{more}; to read it anyway set `[data] "
                        "check_plausibility = false` in the --config TOML (Python: "
                        "check_plausibility=False)")
    return out


def check_excitation(values: np.ndarray, names, source: str) -> None:
    """DataError if a channel of ``values`` (K, m) never changes: nothing to identify."""
    v = np.asarray(values, float)
    ptp = np.ptp(v, axis=0)
    flat = ptp <= 1e-12 * (np.abs(v).max(axis=0) + 1.0)
    if np.any(flat):
        bad = [n for n, f in zip(names, flat, strict=True) if f]
        raise DataError(
            f"{source}: {', '.join(f'`{b}`' for b in bad)} constant throughout, so there "
            "is nothing to identify; train on shift files in which the measured channels "
            "change (a recorded gear shift)"
        )


def check_table(df: pd.DataFrame, source: str, csv: bool = False, required=None) -> pd.DataFrame:
    """Structural checks of a canonical table; returns it as float64 columns."""
    check_rows(len(df), source)
    check_required(df.columns, source, tuple(REQUIRED_COLUMNS) if required is None else required)
    df = numeric_frame(df, source, csv)
    check_finite("time_s", df["time_s"].to_numpy(), source, csv)
    check_time(df["time_s"].to_numpy(), source, csv)
    for c in df.columns:
        if c != "time_s":
            check_finite(c, df[c].to_numpy(), source, csv)
    return df


def _unit_hint(exp: Experiment, c: str) -> str:
    """:data:`UNIT_HINT` with the file's name of channel ``c`` where a map read it."""
    src = exp.metadata.get("channel_sources", {}).get(c)
    return UNIT_HINT.replace("<file channel>", str(src[0])) if src else UNIT_HINT


def _probable_speed_unit(peak: float) -> str:
    if 500.0 <= peak * 60.0 / (2.0 * np.pi) <= 9000.0:
        return f"rad/s ({peak * 60.0 / (2.0 * np.pi):.0f} rpm if so)"
    if 500.0 <= peak * 60.0 <= 9000.0:
        return f"rev/s ({peak * 60.0:.0f} rpm if so)"
    return "not rpm"


def _rescaled(exp: Experiment, c: str, k: float | None) -> str:
    """How to fix channel ``c`` of ``exp`` whose values are ``k`` times too small (k > 1)
    or too large: the unit to declare for its file channel, and where (``k`` None: no
    unit slip explains it, so only what to check)."""
    if k is None:
        return ("no unit slip explains the ratio; check the channel map (swapped or "
                "wrong channels) and the units, or " + UNIT_HINT)
    src = exp.metadata.get("channel_sources", {}).get(c)
    name, declared = (str(src[0]), str(src[1])) if src else (c, CANONICAL_COLUMNS[c])
    dim, f = _units.unit_info(declared)
    right = _units.unit_with_factor(dim, f * k)
    off = f"{k:g}x too small" if k > 1 else f"{1 / k:g}x too large"
    if right is None:
        return f"the values look {off} for `{declared}`: " + UNIT_HINT
    if src:
        fix = (f"`[data] units = {{ {name} = \"{right}\" }}` in the --config TOML (Python: "
               f"ChannelMap({{'{name}': ('{c}', '{right}')}}))")
    else:  # a canonical file: its sidecar declares the units (no channel map applies)
        side = Path(str(exp.metadata.get("source", "<file>"))).name + ".json"
        fix = f"`\"units\": {{\"{c}\": \"{right}\"}}` in its sidecar {side}, or convert it"
    return f"the values look {off} (logged in {right}, read as {declared}?): declare {right}: {fix}"


#: a ratio counts as a unit slip when it is this close to a power of ten (factor)
DECADE_TOLERANCE = 1.5


def _decade(ratio: float) -> float | None:
    """The power of ten (not 1) within :data:`DECADE_TOLERANCE` of ``ratio``, else None:
    a unit slip moves values by a decade, anything else is not a unit's doing."""
    d = float(10.0 ** round(np.log10(ratio)))
    return d if d != 1.0 and max(ratio / d, d / ratio) <= DECADE_TOLERANCE else None


def _varies(exp: Experiment, c: str) -> bool:
    """Channel ``c`` is logged and not constant (a constant one is unused: not judged)."""
    return c in exp and float(np.ptp(exp[c])) > 0.0


def _torque_problems(exp: Experiment, flagged: set) -> list[str]:
    """A torque near zero, and a propshaft torque below what any gear and converter give
    from the engine torque (:data:`MIN_OUTPUT_TORQUE_RATIO`): kN*m declared as N*m."""
    probs = []
    peak = {c: float(np.max(np.abs(exp[c]))) for c in TORQUE_COLUMNS[:2] if _varies(exp, c)}
    for c, p in peak.items():
        if p < NEAR_ZERO_NM:
            flagged.add(c)
            probs.append(
                f"`{c}` never exceeds {p:.4g} N*m in magnitude, far below what a running "
                "engine delivers (its friction alone is over 10 N*m); the sensor is dead, or "
                + _rescaled(exp, c, 1000.0))
    eng, out = peak.get("engine_torque_Nm"), peak.get("propshaft_torque_Nm")
    if eng is None or out is None or flagged & set(peak) or eng < LOADED_ENGINE_NM:
        return probs
    if out < MIN_OUTPUT_TORQUE_RATIO * eng:
        flagged.add("propshaft_torque_Nm")
        probs.append(
            f"`propshaft_torque_Nm` peaks at {out:.4g} N*m while `engine_torque_Nm` reaches "
            f"{eng:.4g} N*m (ratio {out / eng:.3g}); any forward gear and the converter give "
            f"{MIN_OUTPUT_TORQUE_RATIO:g} x the engine torque or more (typically about 2): "
            + _rescaled(exp, "propshaft_torque_Nm", _decade(2.0 * eng / out)))
    return probs


#: the turbine/propshaft speed ratio has left the first gear when it is this fraction of
#: its starting value (a 1-2 upshift takes it to ~0.6; any upshift to <= ~0.8)
SHIFTED_RATIO_FRACTION = 0.85


def _shifted(exp: Experiment) -> bool:
    """The record reaches the new gear: its speed ratio falls below
    :data:`SHIFTED_RATIO_FRACTION` of its level in the first tenth of the record (so the
    on-coming clutch applied inside it; a window that ends before, in the fill or the
    torque phase, holds no applied on-coming pressure)."""
    if "turbine_speed_rpm" not in exp or "propshaft_speed_rpm" not in exp:
        return False
    n_p = np.asarray(exp["propshaft_speed_rpm"], float)
    ok = n_p > 100.0
    if ok.sum() < 10:
        return False
    r = np.asarray(exp["turbine_speed_rpm"], float)[ok] / n_p[ok]
    start = float(np.median(r[: max(1, r.size // 10)]))
    return bool(start > 0 and np.min(r) < SHIFTED_RATIO_FRACTION * start)


def _pressure_problems(exp: Experiment, flagged: set, engine_Nm: float) -> list[str]:
    """Applied clutch pressures whose peak could hold no torque
    (:data:`MIN_APPLIED_PRESSURE_BAR`) or not the engine's (``engine_Nm`` /
    :data:`MAX_CLUTCH_NM_PER_BAR`), and measured pressures that do not follow their
    command (MPa declared as bar, hPa as Pa, ...).  The off-going clutch is applied before
    the command; the on-coming one is judged only when the record reaches the new gear
    (:func:`_shifted`)."""
    probs = []
    top = {c: float(np.max(exp[c])) for c in PRESSURE_COLUMNS
           if c not in flagged and _varies(exp, c)}
    hold = engine_Nm / MAX_CLUTCH_NM_PER_BAR
    need = max(MIN_APPLIED_PRESSURE_BAR, hold)
    why = (f"to transmit `engine_torque_Nm`'s {engine_Nm:.4g} N*m (>= {hold:.3g} bar at "
           f"{MAX_CLUTCH_NM_PER_BAR:g} N*m per bar)" if hold > MIN_APPLIED_PRESSURE_BAR else
           f"for an applied clutch (>= {MIN_APPLIED_PRESSURE_BAR:g} bar)")
    shifted = _shifted(exp)
    for c, p in top.items():
        if (c.startswith("offgoing") or shifted) and 0.0 < p < need:
            flagged.add(c)
            probs.append(f"`{c}` peaks at {p:.4g} bar, too low {why}; the sensor is dead, or "
                         + _rescaled(exp, c, _decade(10.0 / p) or 10.0))
    for m, c in zip(PRESSURE_COLUMNS[:2], PRESSURE_COLUMNS[2:], strict=True):
        pm, pc = top.get(m), top.get(c)
        if m in flagged or c in flagged or not pm or not pc or pm <= 0 or pc <= 0:
            continue
        if not 1 / PRESSURE_COMMAND_FACTOR <= pm / pc <= PRESSURE_COMMAND_FACTOR:
            # the one farther from a typical 10 bar took the wrong unit
            bad, ref = (m, c) if abs(np.log(pm / 10.0)) >= abs(np.log(pc / 10.0)) else (c, m)
            flagged.add(bad)
            probs.append(
                f"`{m}` peaks at {pm:.4g} bar while its command `{c}` peaks at {pc:.4g} bar "
                f"(ratio {pm / pc:.3g}); a pressure follows its command within a factor "
                f"{PRESSURE_COMMAND_FACTOR:g}, so `{bad}` looks wrong: "
                + _rescaled(exp, bad, _decade(top[ref] / top[bad])))
    return probs


def plausibility(exp: Experiment, csv: bool = False, resampled: bool = False,
                 glitches: bool = True) -> list[str]:
    """Physical sanity checks of canonical channels; a list of problems (empty if fine).

    Flags: speeds declared rpm that look like rad/s or rev/s (engine peak below 600 rpm;
    turbine peak below engine peak / 5; propshaft peak below turbine peak / 4), speeds
    above 15000 rpm, pressures below -0.5 bar (more than sensor noise) or above 60 bar
    (probably kPa or psi), torques above 20000 N*m, a speed that stays near zero (dead
    sensor), gaps and mixed sampling rates in ``time_s``, and a time step above 0.5 s
    (probably ms).  Lower bounds, each against a unit slip (kN*m as N*m, MPa as bar, hPa
    as Pa): a torque peak below 1 N*m; a propshaft torque peak below 0.1 x the engine's
    (engine above 20 N*m); a clutch pressure peak below 2 bar or below the engine
    torque / 200 N*m per bar (what no clutch could transmit the engine torque with); a
    measured pressure peak off its command's by more than a factor 5 (a unit is proposed
    only for a ratio near a power of ten).  Constant channels (unused) are not judged,
    nor an on-coming pressure in a record that does not reach the new gear.
    """
    probs: list[str] = []
    peak = {c: float(np.max(np.abs(exp[c]))) for c in SPEED_COLUMNS if c in exp}
    flagged = set()
    # a speed that stays near zero through a shift is a dead / unplugged sensor (or the
    # wrong channel), never a unit problem: say so first
    for c in SPEED_COLUMNS:
        p = peak.get(c)
        if p is not None and p < NEAR_ZERO_RPM:
            flagged.add(c)
            probs.append(
                f"`{c}` stays near zero (peak {p:.4g} rpm) through the whole file; the "
                "sensor is dead, unplugged or mapped to the wrong channel: fix the channel "
                "mapping or drop the file"
            )
    eng = peak.get("engine_speed_rpm")
    if eng is not None and "engine_speed_rpm" not in flagged and 0.0 < eng < 600.0:
        flagged.add("engine_speed_rpm")
        probs.append(
            f"`engine_speed_rpm` never exceeds {eng:.4g} rpm, below idle; the values look "
            f"like {_probable_speed_unit(eng)}: " + _unit_hint(exp, "engine_speed_rpm")
        )
    # reference speed each channel is compared with, and the largest plausible ratio:
    # turbine <= engine under power (rad/s would give ~9.5); propshaft >= turbine / 2.393
    # in any forward gear (rad/s would give >= 6.5)
    refs = (("turbine_speed_rpm", "engine_speed_rpm", 5.0),
            ("propshaft_speed_rpm", "turbine_speed_rpm", 4.0))
    for c, ref, lim in refs:
        p, q = peak.get(c), peak.get(ref)
        if (p is None or q is None or c in flagged or ref in flagged or q < 600.0
                or not 0.0 < p < 600.0):
            continue
        if q / p > lim:
            flagged.add(c)
            probs.append(
                f"`{c}` peaks at {p:.4g} rpm while `{ref}` reaches {q:.4g} rpm "
                f"(ratio {q / p:.3g}); the values look like {_probable_speed_unit(p)}: "
                + _unit_hint(exp, c)
            )
    # too fast against a slower shaft, peak against peak: no forward gear drives the
    # propshaft above ~1.5 x the turbine (overdrive 0.677; 3 x leaves room for a log that
    # coasts in neutral), and the converter's turbine runs at most a little above the
    # engine (coasting: < 1.2 x); a unit slip gives 2 pi x (rad/s read as rev/s) or 9.5 x
    # (rad/s vs rpm)
    for c, ref, lim, why in (
            ("propshaft_speed_rpm", "turbine_speed_rpm", 3.0,
             "which no forward gear gives (at most ~1.5 x)"),
            ("turbine_speed_rpm", "engine_speed_rpm", 2.0,
             "which a torque converter never gives (at most ~1.2 x, coasting)")):
        p, q = peak.get(c), peak.get(ref)
        if (p is None or q is None or q < 600.0 or p <= lim * q or flagged & {c, ref}):
            continue
        flagged.add(c)
        probs.append(
            f"`{c}` peaks at {p:.4g} rpm, {p / q:.3g} x `{ref}`'s {q:.4g} rpm, {why}; one "
            "of the two has the wrong unit (e.g. rad/s declared as rev/s or rpm, or rpm as "
            "rad/s): " + _unit_hint(exp, c))
    for c, p in peak.items():
        if p > 15000.0:
            probs.append(f"`{c}` reaches {p:.4g} rpm, above any road vehicle's; check its unit")
    for c in PRESSURE_COLUMNS:
        if c not in exp:
            continue
        x = exp[c]
        r = int(np.argmin(x))
        top = float(np.max(x))
        if x[r] < -NEGATIVE_PRESSURE_TOL_BAR and top <= 60.0:  # (else the unit is the cause)
            probs.append(
                f"`{c}` is {x[r]:.4g} bar at {where(r, csv)} (t = {exp.time[r]:.6g} s), "
                "negative beyond sensor noise; "
                "clutch pressures are gauge pressures >= 0: fix the sensor offset or sign "
                "(absolute pressure? subtract 1.013 bar)"
            )
        if top > 60.0:
            flagged.add(c)
            guess = "Pa" if top > 1e4 else "kPa or psi"
            probs.append(
                f"`{c}` reaches {top:.4g} bar, above any transmission line pressure; the "
                f"values look like {guess}: " + UNIT_HINT
            )
    for c in TORQUE_COLUMNS:
        if c in exp and float(np.max(np.abs(exp[c]))) > 20000.0:
            flagged.add(c)
            probs.append(f"`{c}` exceeds 20000 N*m; check its unit (N*m expected)")
    for c in GLITCH_FLOOR if glitches else ():  # (an MDF log's: on its own samples)
        if c in exp and c not in flagged:
            g = glitch_problem(c, exp[c], exp.time, csv=csv)
            if g:
                probs.append(g)
    probs += _torque_problems(exp, flagged)
    eng_ok = "engine_torque_Nm" in exp and "engine_torque_Nm" not in flagged
    probs += _pressure_problems(
        exp, flagged, float(np.max(np.abs(exp["engine_torque_Nm"]))) if eng_ok else 0.0)
    # a file that is resampled next may jitter or mix rates (a gap, resample refuses)
    samp = None if resampled else sampling_problem(exp.time, csv)
    if samp:
        probs.append(samp)
    if exp.time.size > 1 and exp.dt > 0.5:
        probs.append(
            f"`time_s` steps by {exp.dt:.4g} s; a shift log is sampled at 10 Hz or faster, "
            "so the time is probably in ms: declare its unit or divide by 1000"
        )
    span = float(exp.time[-1] - exp.time[0]) if exp.time.size > 1 else 0.0
    if exp.time.size > 1 and 0.0 < span < MIN_SPAN_S:
        probs.append(
            f"`time_s` spans {1e3 * span:.4g} ms in steps of {exp.dt:.3g} s "
            f"({1.0 / exp.dt:.4g} Hz); a gear shift lasts ~1 s and is logged at 10 Hz to "
            "10 kHz, so the time is probably in s declared as ms (or µs): fix its unit"
        )
    return probs


def check_plausibility(exp: Experiment, source: str, csv: bool = False,
                       resampled: bool = False, glitches: bool = True) -> None:
    """Raise DataError listing every :func:`plausibility` problem of ``exp``
    (``resampled``: it is resampled next, so its time steps may vary; ``glitches=False``:
    the caller checked the file's own samples for logging glitches)."""
    probs = plausibility(exp, csv, resampled, glitches)
    if probs:
        extra = "" if len(probs) == 1 else f" (and {len(probs) - 1} more: " + "; ".join(
            probs[1:]) + ")"
        raise DataError(
            f"{source}: {probs[0]}{extra}; to read it anyway set `[data] check_plausibility "
            "= false` in the --config TOML (Python: check_plausibility=False)"
        )
