"""Checks of loaded tables: structure (numbers, finiteness, time axis) and plausibility.

Every error names the source (file), the column and the row, and says how to fix it.
Row numbers are 0-based data rows; for CSV files the file line is given too (the header
is line 1).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from shiftlab.data.experiment import REQUIRED_COLUMNS, Experiment
from shiftlab.errors import DataError, suggest

#: a speed channel whose peak stays below this [rpm] is a dead sensor / wrong channel
NEAR_ZERO_RPM = 50.0
#: pressures below this [bar] are more than sensor noise (gauge pressure is >= 0)
NEGATIVE_PRESSURE_TOL_BAR = 0.5

SPEED_COLUMNS = ("engine_speed_rpm", "turbine_speed_rpm", "propshaft_speed_rpm")
PRESSURE_COLUMNS = (
    "offgoing_pressure_bar",
    "oncoming_pressure_bar",
    "offgoing_pressure_cmd_bar",
    "oncoming_pressure_cmd_bar",
)
TORQUE_COLUMNS = ("propshaft_torque_Nm", "engine_torque_Nm", "engine_torque_request_Nm")


def where(row: int, csv: bool) -> str:
    """'row r' (0-based data row), plus the file line for CSV files."""
    return f"row {row} (line {row + 2})" if csv else f"row {row}"


def numeric_frame(df: pd.DataFrame, source: str, csv: bool = False) -> pd.DataFrame:
    """Check that every column is numeric; name the first text cell (column, row, value)."""
    out = {}
    for c in df.columns:
        s = df[c]
        if pd.api.types.is_bool_dtype(s):
            s = s.astype(float)
        if not pd.api.types.is_numeric_dtype(s):
            num = pd.to_numeric(s, errors="coerce")
            bad = num.isna() & s.notna()
            if bad.any():
                r = int(np.flatnonzero(bad.to_numpy())[0])
                raise DataError(
                    f"{source}: column `{c}` has text {s.iloc[r]!r} at {where(r, csv)}; "
                    "every value must be a number (use an empty cell for a missing value, "
                    "then fix or drop that row)"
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
#: steps deviating from the median by more than this fraction count as another rate ...
RATE_DEVIATION = 0.3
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
            f"`time_s` mixes sampling rates (steps from {lo:.6g} s to {hi:.6g} s, "
            f"first off-rate step at {where(r, csv)}); resample the file to one rate "
            "(shiftlab.data.resample) before loading"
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


def find_gap(t) -> tuple[int, float, float] | None:
    """The first step of ``t`` above :data:`GAP_FACTOR` × its median step: (index of the
    sample after it, the step [s], the median step [s]), or None."""
    d = np.diff(np.asarray(t, float))
    if d.size < 2:
        return None
    med = float(np.median(d))
    big = d > GAP_FACTOR * med
    if not big.any():
        return None
    r = int(np.argmax(big)) + 1
    return r, float(d[r - 1]), med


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


def _probable_speed_unit(peak: float) -> str:
    if 500.0 <= peak * 60.0 / (2.0 * np.pi) <= 9000.0:
        return f"rad/s ({peak * 60.0 / (2.0 * np.pi):.0f} rpm if so)"
    if 500.0 <= peak * 60.0 <= 9000.0:
        return f"rev/s ({peak * 60.0:.0f} rpm if so)"
    return "not rpm"


def plausibility(exp: Experiment, csv: bool = False) -> list[str]:
    """Physical sanity checks of canonical channels; a list of problems (empty if fine).

    Flags: speeds declared rpm that look like rad/s or rev/s (engine peak below 600 rpm;
    turbine peak below engine peak / 5; propshaft peak below turbine peak / 4), speeds
    above 15000 rpm, pressures below -0.5 bar (more than sensor noise) or above 60 bar
    (probably kPa or psi), torques above 20000 N*m, a speed that stays near zero (dead
    sensor), gaps and mixed sampling rates in ``time_s``, and a time step above 0.5 s
    (probably ms).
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
            f"like {_probable_speed_unit(eng)}: " + UNIT_HINT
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
                + UNIT_HINT
            )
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
                f"`{c}` is {x[r]:.4g} bar at {where(r, csv)}, negative beyond sensor noise; "
                "clutch pressures are gauge pressures >= 0: fix the sensor offset or sign "
                "(absolute pressure? subtract 1.013 bar)"
            )
        if top > 60.0:
            guess = "Pa" if top > 1e4 else "kPa or psi"
            probs.append(
                f"`{c}` reaches {top:.4g} bar, above any transmission line pressure; the "
                f"values look like {guess}: " + UNIT_HINT
            )
    for c in TORQUE_COLUMNS:
        if c in exp and float(np.max(np.abs(exp[c]))) > 20000.0:
            probs.append(f"`{c}` exceeds 20000 N*m; check its unit (N*m expected)")
    samp = sampling_problem(exp.time, csv)
    if samp:
        probs.append(samp)
    if exp.time.size > 1 and exp.dt > 0.5:
        probs.append(
            f"`time_s` steps by {exp.dt:.4g} s; a shift log is sampled at 10 Hz or faster, "
            "so the time is probably in ms: declare its unit or divide by 1000"
        )
    return probs


def check_plausibility(exp: Experiment, source: str, csv: bool = False) -> None:
    """Raise DataError listing every :func:`plausibility` problem of ``exp``."""
    probs = plausibility(exp, csv)
    if probs:
        extra = "" if len(probs) == 1 else f" (and {len(probs) - 1} more: " + "; ".join(
            probs[1:]) + ")"
        raise DataError(
            f"{source}: {probs[0]}{extra}; to read it anyway set `[data] check_plausibility "
            "= false` in the --config TOML (Python: check_plausibility=False)"
        )
