"""Resample channels onto one uniform time grid.

The grid is ``k / rate`` for every integer k inside the time span common to all channels
(no extrapolation).  A channel sampled faster than ``rate`` is first low-pass filtered
with a zero-phase Butterworth filter (order 4, ``scipy.signal.sosfiltfilt``) at
0.8 x the target Nyquist frequency (40 Hz for 100 Hz) to prevent aliasing, then linearly
interpolated; an unevenly sampled fast channel is first put on a uniform grid at its
median rate.  Step channels (``gear`` by default) take the previous value (zero-order
hold), never an interpolated one.  Command channels (the clutch-pressure commands and the
engine-torque request by default) are interpolated linearly without the filter: a
command is a set value, wanted at each grid time, and a filter rings at its steps (a
0 -> 4.5 bar fill step read 1.36 bar before the step and 15.7 bar on a 15 bar line).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from shiftlab.data.experiment import Experiment
from shiftlab.errors import DataError

#: channels resampled by previous value
STEP_CHANNELS = frozenset({"gear"})
#: channels interpolated linearly, never low-pass filtered (set values, not measurements)
COMMAND_CHANNELS = ("offgoing_pressure_cmd_bar", "oncoming_pressure_cmd_bar",
                    "engine_torque_request_Nm")
#: anti-alias cut-off as a fraction of the target Nyquist frequency
ANTIALIAS_FRACTION = 0.8
ANTIALIAS_ORDER = 4


def uniform_grid(t_start: float, t_end: float, rate: float) -> np.ndarray:
    """Times ``k / rate`` [s] with ``t_start <= k / rate <= t_end``."""
    k0 = int(np.ceil(t_start * rate - 1e-9))
    k1 = int(np.floor(t_end * rate + 1e-9))
    if k1 - k0 + 1 < 2:
        raise DataError(
            f"the common time span {t_start:.6g}-{t_end:.6g} s holds fewer than 2 samples "
            f"at {rate:g} Hz; use a higher rate or longer channels"
        )
    return np.arange(k0, k1 + 1) / rate


def lowpass(values: np.ndarray, fs: float, cutoff_hz: float, order: int = ANTIALIAS_ORDER):
    """Zero-phase Butterworth low-pass of a uniformly sampled signal (fs, cutoff in Hz)."""
    x = np.asarray(values, dtype=float)
    if cutoff_hz >= 0.5 * fs:
        return x.copy()
    from scipy import signal as _signal  # here: importing scipy.signal takes 0.7 s

    sos = _signal.butter(order, cutoff_hz, btype="low", fs=fs, output="sos")
    padlen = min(3 * (2 * len(sos) + 1), x.size - 1)
    if padlen < 1:
        return x.copy()
    return _signal.sosfiltfilt(sos, x, padlen=padlen)


def resample_channel(t: np.ndarray, x: np.ndarray, grid: np.ndarray, rate: float,
                     step: bool = False, antialias: bool = True) -> np.ndarray:
    """One channel (t [s], x) onto ``grid`` (uniform at ``rate`` Hz)."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    if step:
        i = np.searchsorted(t, grid, side="right") - 1
        return x[np.clip(i, 0, x.size - 1)]
    dt = float(np.median(np.diff(t)))
    fs = 1.0 / dt
    if antialias and fs > 1.01 * rate:
        d = np.diff(t)
        if not np.allclose(d, dt, rtol=1e-3, atol=0.0):
            tu = np.arange(t[0], t[-1] + 0.5 * dt, dt)
            x = np.interp(tu, t, x)
            t = tu
        x = lowpass(x, fs, ANTIALIAS_FRACTION * 0.5 * rate)
    return np.interp(grid, t, x)


def _check(name: str, t, x) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    if t.ndim != 1 or t.shape != x.shape or t.size < 2:
        raise DataError(
            f"channel `{name}`: time and values must be 1-D of equal length >= 2 "
            f"(got {t.shape} and {x.shape})"
        )
    d = np.diff(t)
    if np.any(d <= 0) or not np.all(np.isfinite(t)):
        r = int(np.argmax(~(d > 0))) + 1
        raise DataError(f"channel `{name}`: time must be finite and increasing; row {r}")
    return t, x


def resample(exp_or_channels, rate: float = 100.0, *, t_start: float | None = None,
             t_end: float | None = None, step_channels=STEP_CHANNELS,
             command_channels=COMMAND_CHANNELS, antialias: bool = True,
             name: str | None = None,
             metadata: dict | None = None) -> Experiment:
    """Resample an Experiment, or ``{channel: (time [s], values)}``, onto ``rate`` [Hz].

    The grid covers the span common to all channels (narrowed by ``t_start``/``t_end``).
    ``step_channels`` take the previous value; ``command_channels`` are interpolated
    without the anti-alias filter.
    Returns a new Experiment; ``metadata["resample_rate_Hz"]`` records the rate.
    """
    rate = float(rate)
    if not np.isfinite(rate) or rate <= 0:
        raise DataError(f"`rate` must be a positive frequency in Hz, got {rate!r}")
    if isinstance(exp_or_channels, Experiment):
        e = exp_or_channels
        chans = {k: (e.time, v) for k, v in e.channels.items()}
        meta = dict(e.metadata)
        nm = e.name if name is None else name
        if not chans:
            chans = {"_": (e.time, e.time)}
    elif isinstance(exp_or_channels, Mapping):
        chans = dict(exp_or_channels)
        meta = {}
        nm = "shift" if name is None else name
        if not chans:
            raise DataError("resample: no channels given")
    else:
        raise DataError(
            "resample: expected an Experiment or a dict {channel: (time_s, values)}, got "
            f"{type(exp_or_channels).__name__}"
        )
    chans = {k: _check(k, *tv) for k, tv in chans.items()}
    held = {k for k, (t, _) in chans.items()
            if on_change(k, t, step_channels, command_channels)}
    source = _source_rate(chans, held | set(command_channels), rate,
                          (metadata or {}).get("source", meta.get("source", nm)))
    _refuse_gaps(chans, held)
    lo, hi = _common_span(chans, held)
    if t_start is not None:
        lo = max(lo, float(t_start))
    if t_end is not None:
        hi = min(hi, float(t_end))
    grid = uniform_grid(lo, hi, rate)
    out = {
        k: resample_channel(t, x, grid, rate, step=k in held,
                            antialias=antialias and k not in command_channels)
        for k, (t, x) in chans.items() if k != "_"
    }
    meta.update(metadata or {})
    meta["resample_rate_Hz"] = rate
    if source is not None:
        meta["source_rate_Hz"] = source
    return Experiment(grid, out, meta, nm)


def mean_rate(t) -> float:
    """The mean sample rate [Hz] of increasing times ``t`` [s] (of a jittered log: its
    nominal rate, where 1 / median step is off by the jitter)."""
    t = np.asarray(t, float)
    return (t.size - 1) / float(t[-1] - t[0])


#: a grid this many times faster than the fastest measured channel is said (upsampling)
UPSAMPLE_FACTOR = 1.5


def _source_rate(chans: dict, not_measured, rate: float, source: str) -> float | None:
    """The sample rate [Hz] of the fastest measured channel (None: none measured), with a
    warning when ``rate`` exceeds it by :data:`UPSAMPLE_FACTOR`: the grid's samples in
    between are interpolated, they add no information, and a fit that counts them as
    independent measurements reports confidence intervals too narrow."""
    import warnings

    rates = [mean_rate(t) for k, (t, _) in chans.items() if k not in not_measured and k != "_"]
    if not rates:
        return None
    fastest = max(rates)
    if rate > UPSAMPLE_FACTOR * fastest:
        warnings.warn(
            f"{source}: resampled to {rate:g} Hz, but no measured channel is logged faster than "
            f"{fastest:.4g} Hz: the samples in between are interpolated, add no information "
            "and make a fit's confidence intervals too narrow; resample to the log's rate "
            f"(`--rate {fastest:.4g}` for import, `[data] rate_hz` in the --config TOML; "
            "Python: rate=...)", stacklevel=3)
    return fastest


def on_change(channel: str, t, step_channels=STEP_CHANNELS,
              command_channels=COMMAND_CHANNELS) -> bool:
    """True for a channel held between its samples: a step channel (the gear), or a
    command logged on change - a set value whose time steps have gaps (steps over
    ``validate.GAP_FACTOR`` × its median): it holds between them (a ramp drawn across a
    5 s hold would be invented), where a measured channel's gap is missing data.  A
    command logged at a steady rate, however slow, is interpolated (a ramp sampled at
    20 Hz is exact that way)."""
    from shiftlab.data.validate import find_gap

    if channel in step_channels:
        return True
    return channel in command_channels and np.size(t) > 2 and find_gap(t) is not None


def _refuse_gaps(chans: dict, step_channels) -> None:
    """A channel (not a step channel: logged on change) with a time step over
    ``validate.GAP_FACTOR`` × its median step: interpolating across it would invent the
    missing samples."""
    from shiftlab.data.validate import find_gap

    for k, (t, _) in chans.items():
        gap = None if k in step_channels or k == "_" else find_gap(t)
        if gap is not None:
            r, step, med = gap
            raise DataError(
                f"channel `{k}` has a gap of {step:.6g} s at t = {t[r - 1]:.6g} s (its step "
                f"is {med:.6g} s elsewhere); resampling would invent the missing samples: "
                "`shiftlab import --segment` reads the stretches between gaps, or log them")


#: a channel that covers this much [s] less of the log than the others is named
SHORT_CHANNEL_S = 0.5


def _common_span(chans: dict, step_channels) -> tuple[float, float]:
    """[first, last] time covered by every channel [s].  A step channel (logged on
    change: the gear) holds its last value to the end, so it does not end the span; a
    channel that ends the span (or starts it) more than :data:`SHORT_CHANNEL_S` inside
    the others' is named in a warning (the record is cut to it)."""
    import warnings

    ends = {k: float(t[-1]) for k, (t, _) in chans.items() if k not in step_channels}
    starts = {k: float(t[0]) for k, (t, _) in chans.items()}
    lo = max(starts.values())
    hi = min(ends.values()) if ends else max(float(t[-1]) for t, _ in chans.values())
    for edge, times, sign, later in (("ends", ends, 1.0, "later"),
                                     ("starts", starts, -1.0, "earlier")):
        if len(times) < 2:
            continue
        k = min(times, key=lambda c: sign * times[c])  # the channel that sets the edge
        rest = min((v for c, v in times.items() if c != k), key=lambda v: sign * v)
        if sign * (rest - times[k]) > SHORT_CHANNEL_S:
            warnings.warn(f"channel `{k}` {edge} at t = {times[k]:.6g} s, the others at "
                          f"{rest:.6g} s or {later}: the resampled record {edge} with it; "
                          "leave it out of the channel map (if optional) or log it "
                          "throughout", stacklevel=3)
    return lo, hi


__all__ = ["COMMAND_CHANNELS", "STEP_CHANNELS", "lowpass", "mean_rate", "on_change", "resample",
           "resample_channel",
           "uniform_grid"]
