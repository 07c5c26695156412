"""Closed evaluation on the truth plant: optimized profiles → plant commands → metrics.

Mapping (documented, nominal-plant values; see :class:`CommandMapping`):

* **On-coming pressure.**  The identified model's clutch input is the *measured* clutch
  pressure times ``Scales.clutch_gain_Nm_per_bar`` over ``Scales.torque_Nm`` (exactly how
  :meth:`Experiment.signals` built it — no return-spring subtraction), so the desired
  actual pressure is p(t) = Ῡc1(t)·torque_Nm/clutch_gain + ``return_spring_bar`` (0 by
  default, the right inverse of that convention; set it to p_rs for a model identified on
  torque above the return spring).  The plant's hydraulics sit between command and actual
  pressure: a fill (no pressure until the fill volume is in), a 10 ms transport delay and a
  2nd-order lag (10 Hz, ζ 0.7).  Hence the command keeps the baseline's fast-fill + fill
  hold until the measured fill end, and after it p_cmd(τ) = p(τ + ``oncoming_lead_s``)
  with lead = delay + 2ζ/ω_n ≈ 32 ms (the low-frequency group delay of the hydraulics).
* **Engine torque.**  The plant delivers T_e = map(N_e)·(1 − reduction) through a fast
  spark-retard path (15 ms delay, 10 ms lag).  The optimized engine-torque state is mapped
  to a reduction relative to the map-scaled pre-shift level: reduction(τ) = clip(1 −
  Ῡf(τ + lead)/(Ῡf_pre·m(N̄f(τ + lead))), 0, ``max_reduction``), with m the map ratio at
  the model's engine speed and lead = ``reduction_lead_s`` (25 ms).  Where the profile
  *raises* the torque above the map (fill-in; ``engine_torque_max_frac`` > 1 allows it),
  a reduction cannot deliver it: the request becomes map(N_e)·Ῡf/(Ῡf_pre·m), capped at
  the full-load curve and sent ``request_lead_s`` (50 ms) early (before the command the
  request is the driver's map at the variation's measured speed).  Without a raise the
  request stays the engine map, as in the baseline.
* **Off-going pressure**: exogenous in eq. (11) — the baseline command, unchanged.
* **Baseline**: the calibration these keep (fill, off-going pressure) is the optimized
  shift's own logged pressure commands (``ControlResult.baseline_commands``, recorded by
  ``optimize`` from the shift file's ``offgoing_pressure_cmd_bar`` /
  ``oncoming_pressure_cmd_bar`` channels or its plant metadata), else the plant's
  nominal calibration (``baseline_source`` says which).
* **Invalid model trajectory**: a result whose model states are not finite (status
  ``invalid_model_trajectory``, e.g. an identified model that diverges under the
  optimized controls) cannot be mapped: :func:`to_commands` raises a DataError naming it
  instead of passing NaN on.

**Robust plant-tuned feedforward** (``ControlOptions.plant_robust = True``, the demo's choice): a
result with a ``feedforward`` dict maps through :func:`plant_tune.commands` instead
(fill kept from the baseline; engine torque *request* = driver-map × (1 + boost) up to
the full-load curve, the fast reduction path for the inertia phase; see that module).
The map row follows the variation's driver throttle (``throttle_pct``; the pedal is known
to the ECU), so :func:`evaluate_result` builds the commands per plant variation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shiftlab.errors import DataError, SimulationError
from shiftlab.metrics import METRIC_NAMES, shift_quality, summarize

#: metrics reported by the evaluation (all in shift_quality's units)
#: the shift-quality metrics ``evaluate`` compares, each better lower (the overshoot: the
#: propshaft-torque bump over its post-shift level, at lock)
EVAL_METRICS = ("torque_dip_Nm", "overshoot_Nm", "peak_jerk_m_s3", "rms_jerk_m_s3",
                "vdv_m_s175", "shift_time_s", "clutch_energy_J")


@dataclass(frozen=True)
class CommandMapping:
    """How normalized profiles become plant commands (units in the names)."""

    torque_scale_Nm: float = 500.0
    clutch_gain_Nm_per_bar: float = 45.0
    return_spring_bar: float = 0.0
    oncoming_lead_s: float = 0.032
    reduction_lead_s: float = 0.025
    max_reduction: float = 0.7
    line_pressure_bar: float = 15.0
    throttle_pct: float = 30.0
    speed_scale_rpm: float = 5000.0
    request_lead_s: float = 0.05  # engine-torque request path lag (plant.md: 50 ms)
    full_load_throttle_pct: float = 100.0  # cap of a raised request

    @classmethod
    def from_scales(cls, scales: dict, **kw) -> CommandMapping:
        return cls(torque_scale_Nm=float(scales.get("torque_Nm", 500.0)),
                   clutch_gain_Nm_per_bar=float(scales.get("clutch_gain_Nm_per_bar", 45.0)),
                   speed_scale_rpm=float(scales.get("speed_rpm", 5000.0)), **kw)

    @classmethod
    def for_result(cls, result, **kw) -> CommandMapping:
        """The mapping of a ControlResult: its scales and the settings ``optimize`` used
        (``result.command_mapping``, e.g. the engine map's row), so the exported table and
        ``evaluate``'s commands are the same."""
        rec = dict(getattr(result, "command_mapping", None) or {})
        return cls.from_scales(result.scales, **{**rec, **kw})


def baseline_commands(result):
    """The calibration a result's commands start from and keep (fill, off-going
    pressure): the optimized shift's logged pressure commands when ``optimize`` recorded
    them, else - and for a plant-tuned feedforward, whose phases are the plant's - the
    plant's nominal calibration."""
    from shiftlab.plant import Commands

    d = getattr(result, "baseline_commands", None)
    if d and not getattr(result, "feedforward", None):
        return Commands.from_dict(d)
    return Commands.nominal()


def baseline_description(result) -> str:
    """Where :func:`baseline_commands` comes from, in words."""
    if getattr(result, "feedforward", None):
        return ("the plant's nominal calibration (the phase feedforward that the "
                "plant-tuned one replaces)")
    src = getattr(result, "baseline_source", "")
    if getattr(result, "baseline_commands", None):
        return src or "the shift's logged commands"
    return "the plant's nominal calibration (no logged pressure commands)"


def to_commands(result, mapping: CommandMapping | None = None, baseline=None,
                throttle_pct: float | None = None, model_mapping: bool = False,
                params=None):
    """Plant :class:`~shiftlab.plant.Commands` for a :class:`ControlResult` (mapping above).

    ``throttle_pct``: driver throttle of the map row of a plant-tuned feedforward or of a
    raised engine-torque request (None: ``mapping.throttle_pct``, 30 %); ``params``: the
    plant variation whose measured pre-shift engine speed the ECU's map lookup uses (None:
    nominal). ``model_mapping``: map the model profiles even when a plant-tuned feedforward
    is present.
    """
    from shiftlab.plant import Commands

    m = mapping or CommandMapping.for_result(result)
    ff = getattr(result, "feedforward", None)
    if ff and not model_mapping:
        from .plant_tune import FeedforwardParams, commands

        thr = m.throttle_pct if throttle_pct is None else throttle_pct
        return commands(FeedforwardParams.from_dict(ff), thr, params)
    if result.status == "invalid_model_trajectory":
        raise DataError(f"to_commands: {result.invalid_reason()}")
    base = baseline or baseline_commands(result)
    p = result.profiles
    t, rpm, target = map_target(result, m)
    pos = t >= 0
    t_end = window_end(result)
    # on-coming pressure: the baseline's fill up to its end (a sample there, so the fill's
    # last value is not interpolated towards the model's first one), then the model's;
    # every model sample of the window is a grid point (the engine torque is optimized
    # from τ = 0: with the fill's few points only, the exported torque strayed 5 N*m)
    fill_end = float(result.knots.get("oncoming_clutch", [0.15])[0]) if result.knots else 0.15
    tau = _grid(np.concatenate([base.time[base.time <= fill_end], [fill_end],
                                t[pos & (t <= t_end)],
                                [t_end, t_end + HANDBACK_S], base.time[base.time > t_end],
                                [base.time[-1]]]))
    w = handback(tau, t_end)
    p_des = p["oncoming_clutch"] * m.torque_scale_Nm / m.clutch_gain_Nm_per_bar \
        + m.return_spring_bar
    p_on = np.interp(tau + m.oncoming_lead_s, t, p_des)
    b = base.at(tau)
    on = np.where(tau <= fill_end, b["oncoming_pressure_cmd_bar"], p_on)
    on = (1.0 - w) * np.clip(on, 0.0, m.line_pressure_bar) + w * b["oncoming_pressure_cmd_bar"]
    # engine torque -> reduction of the map torque
    red = np.clip(1.0 - np.interp(tau + m.reduction_lead_s, t, target), 0.0, m.max_reduction)
    red[tau <= 0] = 0.0
    red = (1.0 - w) * red + w * b["torque_reduction"]
    off = b["offgoing_pressure_cmd_bar"]
    thr = m.throttle_pct if throttle_pct is None else throttle_pct
    raised = _raised_request(m, tau, t, rpm, target, params, thr, t_end)
    if raised is None:
        return Commands.from_arrays(tau, off, on, None, red)
    ta, req = raised  # its grid adds the pre-shift samples (values held there, as before)
    return Commands.from_arrays(ta, np.interp(ta, tau, off), np.interp(ta, tau, on), req,
                                np.interp(ta, tau, red))


#: command grid points closer than this [s] are one (a log's 0.15000000000009 s and the
#: baseline's 0.15 s printed as one time in the exported table, whose axis then repeated)
GRID_TOL_S = 1e-4


def _grid(points) -> np.ndarray:
    """Sorted unique times, points within :data:`GRID_TOL_S` of the previous merged."""
    x = np.unique(np.asarray(points, float))
    keep = np.ones(x.size, bool)
    last = -np.inf
    for i, v in enumerate(x):
        if v - last < GRID_TOL_S:
            keep[i] = False
        else:
            last = v
    return x[keep]


def window_end(result) -> float:
    """Where a model optimum's optimized window ends [s after the command]: its last knot
    (``[control] window_end_s``; the record's end by default)."""
    t_last = float(np.asarray(result.time, float)[-1])
    knots = [np.max(np.asarray(k, float)) for k in (result.knots or {}).values()
             if np.size(k)]
    return min(max(knots), t_last) if knots else t_last


def map_target(result, m: CommandMapping):
    """(t [s], model engine speed [rpm], target) of a model optimum: target = the
    optimized engine torque over the engine map's torque at the model's engine speed,
    relative to that ratio just before the shift command (1: the map; < 1 a reduction,
    > 1 a raise).  The reference is the last sample before the command (the first one of
    a record that starts at it): the pre-command mean put the engine speed of a shift
    that accelerates before its command ~90 rpm low, so an unchanged torque read as a 4 %
    raise at τ = 0 and every reduction 3-4 points small."""
    from shiftlab.plant.tables import engine_torque

    p = result.profiles
    t = np.asarray(result.time, float)
    yf = np.asarray(p["engine_torque"], float)
    k0 = max(int(np.searchsorted(t, 0.0)) - 1, 0)  # the last sample before τ = 0
    nf = p.get("model_engine_speed")
    if nf is None:
        raise DataError("to_commands: the control result has no `model_engine_speed` "
                        "profile (needed for the map ratio of the torque reduction)")
    for name, v in (("model_engine_speed", nf), ("engine_torque", yf),
                    ("oncoming_clutch", p["oncoming_clutch"])):
        v = np.asarray(v, float)
        if not np.all(np.isfinite(v)):
            bad = int(np.argmax(~np.isfinite(v)))
            raise DataError(
                f"to_commands: profile `{name}` is not finite from t = {t[bad]:.3f} s "
                "(invalid model trajectory: the identified model diverged under these "
                "controls); re-run `shiftlab optimize` with another fit or the robust option")
    rpm = np.asarray(nf) * m.speed_scale_rpm
    mr = engine_torque(rpm, m.throttle_pct) / engine_torque(rpm[k0], m.throttle_pct)
    return t, rpm, yf / (yf[k0] * mr)


#: a profile counts as raising the engine torque above the map from this factor on
RAISE_THRESHOLD = 1.01
#: after the optimized window a model optimum's commands return to the baseline
#: calibration's over this time [s] (they held the window's last values to the end of the
#: record: a 26 % torque reduction kept through the next gear)
HANDBACK_S = 0.2


def handback(tau, t_end: float) -> np.ndarray:
    """Weight of the baseline calibration at times ``tau`` [s]: 0 in the optimized window
    (to ``t_end``), rising linearly to 1 over :data:`HANDBACK_S`."""
    return np.clip((np.asarray(tau, float) - t_end) / HANDBACK_S, 0.0, 1.0)


def raise_gain(m: CommandMapping, tau, t, target, t_end: float) -> np.ndarray:
    """Factor over the driver's map torque at command times ``tau`` [s] that a model
    optimum's engine-torque request asks for (1: the map): the target where it is above
    1, sent ``request_lead_s`` early, 1 up to the command and handed back after the
    window.  The request is this times the map at the engine's speed, capped at full
    load."""
    tau = np.asarray(tau, float)
    gain = np.maximum(np.interp(tau + m.request_lead_s, t, target), 1.0)
    gain[tau <= 0] = 1.0
    return 1.0 + (gain - 1.0) * (1.0 - handback(tau, t_end))  # after the window: back


def _raised_request(m: CommandMapping, tau, t, rpm, target, params, throttle_pct,
                    t_end: float):
    """(grid [s], engine-torque request [N*m], NaN where the driver's map applies) where
    the profile raises the torque above the map, or None.  A torque *increase* (fill-in)
    cannot come from a spark-retard reduction: the request is map(N_e) × target, capped
    at full load, sent ``request_lead_s`` early;
    N_e = the plant variation's measured pre-shift speed for τ ≤ 0 (the driver's request
    is unchanged there) and the model's engine speed, shifted to it at τ = 0, after."""
    from shiftlab.plant.tables import engine_torque

    from .plant_tune import pre_shift_engine_speed

    gain = raise_gain(m, tau, t, target, t_end)
    if not np.any(gain > RAISE_THRESHOLD):
        return None
    tpre, nepre = pre_shift_engine_speed(params)
    ta = _grid(np.r_[tpre[tpre < 0], tau])
    gain = np.interp(ta, tau, gain)
    off = float(np.interp(0.0, tpre, nepre) - np.interp(0.0, t, rpm))
    # the request at τ is the torque wanted at τ + lead: the map at that time's speed
    tl = ta + np.where(ta > 0, m.request_lead_s, 0.0)
    ne = np.where(ta <= 0, np.interp(ta, tpre, nepre), np.interp(tl, t, rpm) + off)
    req = np.minimum(engine_torque(ne, throttle_pct) * gain,
                     engine_torque(ne, m.full_load_throttle_pct))
    # the driver's map wherever the profile does not raise the torque: before the
    # command, where it only reduces (the reduction acts on the live map, not on a
    # request made from the model's speed) and once handed back
    req[~(gain > 1.0)] = np.nan
    req[handback(ta, t_end) >= 1.0] = np.nan
    return ta, req


def _metrics(traj, rate=1000.0):
    exp = traj.to_experiment(rate=rate)
    q = shift_quality(exp, command_time=0.0, true_signals=traj.true_signals(exp.time))
    return q


#: the lowest driver throttle [%] at which the reference plant holds 1st gear steadily
MIN_THROTTLE_PCT = 12.0
#: shift speeds [km/h] the reference plant's 1-2 upshift runs at (its 1st-gear start and
#: engine-speed range)
SHIFT_SPEED_RANGE_KMH = (15.0, 50.0)
#: an operating point this close to the plant's defaults is evaluated at the defaults
#: (within the plant's own shift-to-shift variation: throttle +-1 %, shift speed +-1 km/h)
OPERATING_POINT_TOLERANCE = {"throttle_pct": 2.0, "shift_speed_kmh": 2.0}


def operating_point(exp) -> dict:
    """The reference plant's operating point for a logged shift, for ``evaluate``: its
    driver throttle [%] and shift speed [km/h].  A shift the plant made gives its own
    (its metadata); any other gives the throttle whose engine-map torque at the shift's
    pre-command engine speed is its pre-command engine torque, and its vehicle speed at
    the command where logged.  {} when the shift has no samples before the command."""
    from scipy.optimize import brentq

    from shiftlab.plant.tables import engine_torque

    plant = exp.metadata.get("plant")
    if isinstance(plant, dict) and "throttle_pct" in plant:
        return {"throttle_pct": float(plant["throttle_pct"]),
                "shift_speed_kmh": float(plant.get("shift_speed_kmh", 30.0)),
                "source": "the shift's plant metadata"}
    tau = exp.time_from_command
    pre = tau < 0
    if not pre.any():
        return {}
    ne = float(np.median(exp["engine_speed_rpm"][pre]))
    T = float(np.median(exp["engine_torque_Nm"][pre]))
    lo, hi = MIN_THROTTLE_PCT, 100.0
    f = lambda x: float(engine_torque(ne, x)) - T  # noqa: E731
    thr = lo if f(lo) >= 0 else hi if f(hi) <= 0 else brentq(f, lo, hi, xtol=1e-6)
    out = {"throttle_pct": float(thr),
           "source": f"the reference plant's engine-map row for the shift's {T:.0f} N*m at "
                     f"{ne:.0f} rpm before the command"
                     + (f" (clipped to {thr:g} %)" if thr in (lo, hi) else "")}
    if "vehicle_speed_kmh" in exp:
        v = float(np.interp(0.0, tau, exp["vehicle_speed_kmh"]))
        lo, hi = SHIFT_SPEED_RANGE_KMH
        out["shift_speed_kmh"] = min(max(v, lo), hi)
        if not lo <= v <= hi:
            out["source"] += f"; shift speed {v:.3g} km/h clipped to {out['shift_speed_kmh']:g}"
    return out


def evaluate_commands(commands_by_label: dict, n_shifts: int = 20, seed: int = 0,
                      keep_trajectories: bool = False, sim_kw: dict | None = None,
                      nominal=None) -> dict:
    """Run each command set on the same ``n_shifts`` plant variations (draw_params around
    ``nominal``, a PlantParams; None: the plant's defaults).

    A value of ``commands_by_label`` is a Commands or a callable ``params -> Commands``.

    Returns {label: {"per_shift": [metrics...], "mean": {metric: value}, "std": {...},
    "n_ok": shifts simulated, "n_paired": shifts in the means}} (+ "trajectories" when
    ``keep_trajectories``).  A shift that fails to simulate gets ``{"error": message}``;
    the means are paired: over the variations every command set simulated, so a failure
    of one set leaves that variation out of all the means (unpaired means compared
    different plants: identical commands read as -4.5 % overshoot).
    """
    from shiftlab.errors import ShiftlabError
    from shiftlab.plant import draw_params, simulate_shift

    if n_shifts < 1:
        raise DataError(f"--shifts must be >= 1, got {n_shifts}")
    kw = {"t_before": 0.3, "t_after": 1.2, "dt": 2e-4, **(sim_kw or {})}
    from shiftlab.plant.ensemble import EVALUATION_STREAM, variation_rng

    # the evaluation's own stream: `shiftlab plant --seed S` data and plant tuning draw
    # from the data stream, so their plants are never the ones evaluated on (seed 0 used
    # to rerun the demo's identification shifts' own plants)
    params = [draw_params(variation_rng(seed, i, EVALUATION_STREAM), nominal)
              for i in range(n_shifts)]
    runs = {}
    for label, cmds in commands_by_label.items():
        per, ok, trajs = [], {}, {}
        for i, pp in enumerate(params):
            try:
                tr = simulate_shift(pp, cmds(pp) if callable(cmds) else cmds, **kw)
                q = _metrics(tr)
            except ShiftlabError as e:
                per.append({"shift": i, "error": str(e).splitlines()[0]})
                continue
            ok[i] = q
            d = {"shift": i}
            d.update({k: _clean(getattr(q, k)) for k in METRIC_NAMES})
            per.append(d)
            if keep_trajectories:
                trajs[i] = tr
        runs[label] = (per, ok, trajs)
    sets = [set(ok) for _, ok, _ in runs.values()]
    paired = sorted(set.intersection(*sets)) if sets else []
    out = {}
    for label, (per, ok, trajs) in runs.items():
        qs = [ok[i] for i in paired]
        s = summarize(qs) if qs else {}
        out[label] = {"per_shift": per,
                      "mean": {k: _clean(s[k]["mean"]) if s else None for k in METRIC_NAMES},
                      "std": {k: _clean(s[k]["std"]) if s else None for k in METRIC_NAMES},
                      "n_ok": len(ok), "n_paired": len(qs)}
        if keep_trajectories:  # the paired ones: the i-th of each label is one variation
            out[label]["trajectories"] = [trajs[i] for i in paired]
    return out


def _clean(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    v = float(v)
    return v if np.isfinite(v) else None


def evaluate_result(result, n_shifts: int = 20, seed: int = 1,
                    mapping: CommandMapping | None = None, keep_trajectories=False) -> dict:
    """{"baseline": ..., "optimized": ..., "change_pct": {metric: %}} on the plant; the
    baseline is the calibration the optimized commands keep (:func:`baseline_commands`)
    with the engine map's torque.  The variations are drawn around the optimized shift's
    operating point (``result.operating_point``: throttle and shift speed; the plant's
    defaults for a result without one), recorded as ``operating_point``."""
    from shiftlab.plant import PlantParams

    if not result.has_commands:
        raise DataError(f"{result.invalid_reason()}: there are no commands to evaluate; "
                        "re-run `shiftlab optimize` (fewer iterations, another fit, or "
                        "[control] plant_robust = true)")

    def optimized(p):  # per variation: its driver throttle and pre-shift speed (the
        # ECU's map lookup) - matters whenever the commands carry a torque request
        return to_commands(result, mapping, throttle_pct=p.throttle_pct, params=p)

    op = dict(getattr(result, "operating_point", None) or {})
    d = PlantParams()
    keys = {k: float(op[k]) for k, tol in OPERATING_POINT_TOLERANCE.items()
            if k in op and abs(float(op[k]) - getattr(d, k)) > tol}  # (within: the defaults)
    nominal = PlantParams(**keys) if keys else None
    ev = evaluate_commands({"baseline": baseline_commands(result), "optimized": optimized},
                           n_shifts, seed, keep_trajectories, nominal=nominal)
    if ev["optimized"]["n_paired"] == 0:  # nothing to compare: an error, not a NaN table
        errs = [d["error"] for lab in ("optimized", "baseline")
                for d in ev[lab]["per_shift"] if "error" in d]
        raise SimulationError(f"no plant variation ran both command sets ({errs[0]}); "
                              "check the control result, or rerun `shiftlab optimize`")
    used = nominal or d  # what the variations were drawn around, and why
    ev["operating_point"] = {
        "throttle_pct": used.throttle_pct, "shift_speed_kmh": used.shift_speed_kmh,
        "source": (op.get("source", "recorded") + ("" if keys else "; within the plant's own "
                                                   "variation of its defaults: those")
                   if op else "the plant's defaults (no operating point recorded)"),
        "recorded": op}
    ev["change_pct"] = change_pct(ev["baseline"]["mean"], ev["optimized"]["mean"])
    ev["baseline_calibration"] = baseline_description(result)
    return ev


#: a metric this many percent above the baseline is named as worse (all are better lower)
WORSE_PCT = 5.0


def worse_metrics(change: dict, pct: float = WORSE_PCT) -> list[str]:
    """The metrics of ``change`` (:func:`change_pct`) more than ``pct`` % worse."""
    return [k for k, v in change.items() if v is not None and v > pct]


def change_pct(base: dict, new: dict) -> dict:
    out = {}
    for k in EVAL_METRICS:
        b, n = base.get(k), new.get(k)
        out[k] = None if b in (None, 0) or n is None else 100.0 * (n - b) / abs(b)
    return out
