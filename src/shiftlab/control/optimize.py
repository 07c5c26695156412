"""Optimizers for the control problem and the result object.

Two strategies, both generic in (fun_and_grad, x0, bounds):

* :func:`line_minimization` — the paper's method: steepest descent on the projected
  gradient, each step scaled by a line minimization (bracketing by doubling/halving, then
  a safeguarded parabolic step); +inf (left the model's valid region) is rejected.
* :func:`lbfgsb` — scipy's L-BFGS-B with the box bounds.

:func:`optimize_control` runs one on a :class:`ShiftControlProblem` and returns a
:class:`ControlResult` (profiles, cost history, outputs vs setpoints, status), saved as
JSON (``control.json``) + CSV (``control.csv``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shiftlab.errors import DataError

from .problem import OUTPUT_NAMES, ShiftControlProblem


def _project(x, lo, hi):
    return np.clip(x, lo, hi)


def _bounds_arrays(bounds, n):
    if bounds is None:
        return np.full(n, -np.inf), np.full(n, np.inf)
    lo = np.array([-np.inf if b[0] is None else b[0] for b in bounds], float)
    hi = np.array([np.inf if b[1] is None else b[1] for b in bounds], float)
    return lo, hi


def line_minimization(fun_and_grad, x0, bounds=None, max_iter: int = 100, tol: float = 1e-10,
                      callback=None, on_iterate=None):
    """Projected steepest descent with a line minimization per step.

    Returns dict(x, fun, nit, nfev, success, message, history).
    """
    x = np.asarray(x0, float).copy()
    lo, hi = _bounds_arrays(bounds, x.size)
    x = _project(x, lo, hi)
    J, g = fun_and_grad(x)
    nfev = 1
    if not np.isfinite(J):
        return dict(x=x, fun=J, nit=0, nfev=nfev, success=False, history=[J],
                    message="the initial guess leaves the model's valid region")
    hist = [J]
    alpha = 1.0 / max(np.linalg.norm(g), 1e-300)
    message, success = "maximum number of iterations reached", False
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - `it` is the count after the loop
        d = -g

        def phi(a, x=x, d=d):
            return fun_and_grad(_project(x + a * d, lo, hi))[0]

        # bracket: grow while improving, shrink until improving
        a, fa = alpha, phi(alpha)
        nfev += 1
        shrink = 0
        while not (fa < J) and shrink < 40:
            a *= 0.3
            fa = phi(a)
            nfev += 1
            shrink += 1
        if not fa < J:
            message, success = "line search found no decrease (stationary point)", True
            break
        b, fb = a, fa
        if shrink == 0:
            for _ in range(20):
                c = 2.0 * b
                fc = phi(c)
                nfev += 1
                if not fc < fb:
                    break
                a, fa, b, fb = b, fb, c, fc
            else:
                c, fc = b, fb
            # parabola through (a, fa), (b, fb), (c, fc) when bracketed
            if np.isfinite(fc) and c > b > a:
                num = (b - a) ** 2 * (fb - fc) - (b - c) ** 2 * (fb - fa)
                den = (b - a) * (fb - fc) - (b - c) * (fb - fa)
                if den != 0:
                    p = b - 0.5 * num / den
                    if a < p < c:
                        fp = phi(p)
                        nfev += 1
                        if fp < fb:
                            b, fb = p, fp
        x_new = _project(x + b * d, lo, hi)
        J_new, g = fun_and_grad(x_new)
        nfev += 1
        alpha = b
        dec = J - J_new
        x, J = x_new, J_new
        hist.append(J)
        if callback is not None:
            callback(x)
        if on_iterate is not None:  # e.g. a checkpoint: (iteration, x, J)
            on_iterate(it, x, J)
        if dec <= tol * max(1.0, abs(J)):
            message, success = "relative decrease below tol", True
            break
    return dict(x=x, fun=J, nit=it, nfev=nfev, success=success, message=message,
                history=hist)


def lbfgsb(fun_and_grad, x0, bounds=None, max_iter: int = 200, tol: float = 1e-10,
           on_iterate=None):
    """scipy L-BFGS-B; +inf costs are mapped to a large value with a zero gradient."""
    from scipy.optimize import minimize

    hist = []

    def f(x):
        J, g = fun_and_grad(x)
        if not np.isfinite(J):
            return 1e30, np.zeros_like(x)
        return J, g

    def cb(xk):
        hist.append(fun_and_grad(xk)[0])
        if on_iterate is not None:  # e.g. a checkpoint: (iteration, x, J)
            on_iterate(len(hist), np.array(xk), hist[-1])

    J0 = fun_and_grad(np.asarray(x0, float))[0]
    r = minimize(f, np.asarray(x0, float), jac=True, method="L-BFGS-B", bounds=bounds,
                 callback=cb, options={"maxiter": int(max_iter), "ftol": tol, "gtol": 1e-12})
    return dict(x=np.asarray(r.x), fun=float(r.fun), nit=int(r.nit), nfev=int(r.nfev),
                success=bool(r.success) or r.nit >= max_iter, message=str(r.message),
                history=[J0, *hist])


#: control.json's record of the non-finite numbers it holds as null
NONFINITE_KEY = "nonfinite"


def _numbers(v, what: str) -> np.ndarray:
    """``v`` as a float array (null -> NaN), or a DataError naming ``what``."""
    try:
        return np.asarray([np.nan if x is None else x for x in v] if isinstance(v, list)
                          else v, float)
    except (TypeError, ValueError):
        raise DataError(f"control result: {what} holds a value that is not a number") from None


@dataclass
class ControlResult:
    """Optimized feedforward profiles of one control problem.

    ``time`` [s] relative to the shift command; profiles (normalized, see ``scales``):
    ``engine_torque_rate`` [1/s], ``engine_torque``, ``oncoming_clutch`` (optimized),
    ``initial_*`` (initial guess), ``measured_*`` (the shift's measured inputs),
    ``offgoing_clutch`` (exogenous); ``outputs`` / ``initial_outputs``: (K, 5) model
    outputs (``output_names``), ``setpoints`` (K, 5); ``states`` (K, 7) optimized, (K,
    8) with the jerk filter (columns ``state_names``); ``model_options``: the structure
    (Combined's options) of the control model;
    ``cost_history`` per iteration, ``status`` ("converged" / "max_iter" / "failed") and
    ``message``.  Physical units: multiply torques by ``scales['torque_Nm']``.
    """

    time: np.ndarray
    profiles: dict
    outputs: np.ndarray
    initial_outputs: np.ndarray
    setpoints: np.ndarray
    states: np.ndarray
    cost_initial: float
    cost_final: float
    cost_history: list
    iterations: int
    status: str
    message: str
    optimizer: str
    scales: dict
    theta: list
    knots: dict = field(default_factory=dict)
    breakdown: dict = field(default_factory=dict)
    fit_source: str | list[str] = ""  # the result.json (a list for a robust --fit A B)
    shift_source: str = ""
    output_names: tuple = OUTPUT_NAMES
    #: plant-tuned phase feedforward (:class:`plant_tune.FeedforwardParams` dict) of the
    #: robust option; when present, :func:`plant_eval.to_commands` uses it
    feedforward: dict = field(default_factory=dict)
    plant_tune: dict = field(default_factory=dict)
    state_names: tuple = ()
    model_options: dict = field(default_factory=dict)
    #: every model the profile was optimized on (a robust --fit A B ...): per fit its
    #: ``source``, ``theta`` (name -> value) and ``model_options``; ``theta`` and
    #: ``model_options`` above are the first one's
    fits: list = field(default_factory=list)
    #: the calibration the profile keeps where it replaces nothing - the on-coming fill
    #: and the off-going pressure - and ``evaluate`` replays as its baseline
    #: (:meth:`shiftlab.plant.Commands.to_dict`): the shift's logged commands; {} = the
    #: plant's nominal calibration
    baseline_commands: dict = field(default_factory=dict)
    #: where ``baseline_commands`` came from ("" = the plant's nominal calibration)
    baseline_source: str = ""
    #: the optimized shift's operating point on the reference plant (``throttle_pct``,
    #: ``shift_speed_kmh``, ``source``), around which ``evaluate`` draws its variations
    #: (:func:`shiftlab.control.plant_eval.operating_point`; {}: the plant's defaults)
    operating_point: dict = field(default_factory=dict)
    #: the settings of :class:`~shiftlab.control.plant_eval.CommandMapping` that
    #: ``optimize`` exported with (``throttle_pct``: the engine map's row), which
    #: ``evaluate`` and a re-export use too ({}: the defaults)
    command_mapping: dict = field(default_factory=dict)

    @property
    def has_commands(self) -> bool:
        """Whether there are plant commands to export and evaluate: not when the profiles
        drove the model out of its valid region, unless a plant-tuned feedforward (whose
        commands are its own) replaces them."""
        return self.status != "invalid_model_trajectory" or bool(self.feedforward)

    def invalid_reason(self) -> str:
        """Why the model trajectory is invalid, from ``message`` (its own clause, without
        the optimizer's outcome before it)."""
        m = self.message
        return m[m.find("the model trajectory"):] if "the model trajectory" in m else m

    def to_dict(self) -> dict:
        from .plant_eval import baseline_description

        d = {
            "cost_initial": self.cost_initial, "cost_final": self.cost_final,
            "iterations": self.iterations, "status": self.status, "message": self.message,
            "optimizer": self.optimizer, "cost_history": list(map(float, self.cost_history)),
            "time": self.time.tolist(),
            "profiles": {k: np.asarray(v).tolist() for k, v in self.profiles.items()},
            "output_names": list(self.output_names),
            "outputs": self.outputs.tolist(), "initial_outputs": self.initial_outputs.tolist(),
            "setpoints": self.setpoints.tolist(), "states": self.states.tolist(),
            "scales": dict(self.scales), "theta": list(map(float, self.theta)),
            "knots": {k: np.asarray(v).tolist() for k, v in self.knots.items()},
            "breakdown": self.breakdown, "fit_source": self.fit_source,
            "shift_source": self.shift_source,
            "feedforward": dict(self.feedforward), "plant_tune": dict(self.plant_tune),
            "state_names": list(self.state_names), "model_options": dict(self.model_options),
            "fits": list(self.fits), "baseline_commands": dict(self.baseline_commands),
            "baseline_source": self.baseline_source,
            "baseline_description": baseline_description(self),  # (derived; not read)
            "operating_point": dict(self.operating_point),
            "command_mapping": dict(self.command_mapping),
        }
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ControlResult:
        nf = d.get(NONFINITE_KEY)
        if isinstance(nf, dict):  # the JSON's nulls that were inf / -inf / NaN
            import copy

            from shiftlab.atomic import restore_nonfinite

            d = copy.deepcopy(d)
            restore_nonfinite(d, nf.get("paths", []), nf.get("values", []))
        need = ("time", "profiles", "cost_initial", "cost_final", "status")
        for k in need:
            if k not in d:
                raise DataError(f"control result: missing key `{k}`")
        t = _numbers(d["time"], "`time`")
        if t.ndim != 1 or t.size < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise DataError("control result: `time` must be finite, increasing sample times")
        if not isinstance(d["profiles"], dict):
            raise DataError("control result: `profiles` must map names to sample lists")
        prof = {k: _numbers(v, f"profile `{k}`") for k, v in d["profiles"].items()}
        for k in ("engine_torque", "oncoming_clutch", "offgoing_clutch"):
            if k not in prof:
                raise DataError(f"control result: missing profile `{k}`")
        for k, v in prof.items():
            if v.shape != t.shape:
                raise DataError(f"control result: profile `{k}` has {v.size} samples, "
                                f"`time` {t.size}")
        for k in ("knots", "scales", "feedforward", "operating_point", "command_mapping",
                  "baseline_commands", "breakdown", "plant_tune", "model_options"):
            if d.get(k) is not None and not isinstance(d[k], dict):
                raise DataError(f"control result: `{k}` must be a JSON object, got "
                                f"{type(d[k]).__name__}")
        arr = lambda k: np.asarray(d.get(k, []), float)  # noqa: E731  (null -> NaN)
        num = lambda v: math.nan if v is None else float(v)  # noqa: E731  (null: not finite)
        return cls(time=t, profiles=prof, outputs=arr("outputs"),
                   initial_outputs=arr("initial_outputs"), setpoints=arr("setpoints"),
                   states=arr("states"), cost_initial=num(d["cost_initial"]),
                   cost_final=num(d["cost_final"]),
                   cost_history=[num(v) for v in d.get("cost_history", [])],
                   iterations=int(d.get("iterations", 0)), status=str(d["status"]),
                   message=str(d.get("message", "")), optimizer=str(d.get("optimizer", "")),
                   scales=dict(d.get("scales", {})), theta=list(d.get("theta", [])),
                   knots={k: np.asarray(v) for k, v in d.get("knots", {}).items()},
                   breakdown=dict(d.get("breakdown", {})), fit_source=d.get("fit_source", ""),
                   shift_source=d.get("shift_source", ""),
                   output_names=tuple(d.get("output_names", OUTPUT_NAMES)),
                   feedforward=dict(d.get("feedforward") or {}),
                   plant_tune=dict(d.get("plant_tune") or {}),
                   state_names=tuple(d.get("state_names") or ()),
                   model_options=dict(d.get("model_options") or {}),
                   fits=list(d.get("fits") or []),
                   baseline_commands=dict(d.get("baseline_commands") or {}),
                   baseline_source=str(d.get("baseline_source") or ""),
                   operating_point=dict(d.get("operating_point") or {}),
                   command_mapping=dict(d.get("command_mapping") or {}))

    def save(self, folder) -> tuple[Path, Path]:
        """Write ``control.json`` and ``control.csv`` into ``folder``.

        control.json is strict JSON: a non-finite number is null there, and its path and
        value ("inf", "-inf", "nan") are listed under ``nonfinite`` so :meth:`load`
        restores it."""
        from shiftlab.atomic import json_safe, replace_atomic, write_json_atomic

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        found = []  # strict JSON: non-finite numbers as null, recorded to load them back
        payload = json_safe(self.to_dict(), found)
        if found:
            payload[NONFINITE_KEY] = {"paths": [list(p) for p, _ in found],
                                      "values": [str(v) for _, v in found]}
        pj = write_json_atomic(folder / "control.json", payload)
        frame = self.to_frame()
        pc = replace_atomic(folder / "control.csv",
                            lambda f: frame.to_csv(f, index=False, float_format="%.9g"), "w")
        return pj, pc

    @classmethod
    def load(cls, path) -> ControlResult:
        """A control.json, or the folder ``optimize`` wrote it into."""
        path = Path(path)
        if path.is_dir() and (path / "control.json").is_file():
            path = path / "control.json"
        if not path.is_file():
            raise DataError(f"{path}: control result not found; pass --control "
                            "DIR/control.json (the folder `shiftlab optimize` wrote)")
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
        except UnicodeDecodeError:
            raise DataError(f"{path}: not UTF-8 text, so not a control.json; pass the "
                            "control.json that `shiftlab optimize` wrote") from None
        if not isinstance(d, dict):
            raise DataError(f"{path}: expected a JSON object")
        if "model" in d and "fit" in d and "profiles" not in d:
            raise DataError(f"{path}: this is an identification result (result.json); pass "
                            "the control.json that `shiftlab optimize` wrote")
        try:
            return cls.from_dict(d)
        except DataError as e:
            raise DataError(f"{path}: {e}; expected the control.json that `shiftlab "
                            "optimize` wrote") from None

    def to_frame(self):
        """pandas DataFrame: time, every profile, outputs and setpoints on the grid.

        Profiles and outputs are normalized (the paper's overbar: torques / ``scales
        ["torque_Nm"]``, speeds / ``scales["speed_rpm"]``); each torque, torque rate and
        speed also comes in physical units, in a column named with its unit
        (``engine_torque_Nm``, ``engine_torque_rate_Nm_per_s``, ``model_engine_speed_rpm``,
        ``output_propshaft_torque_Nm``, ...).
        """
        import pandas as pd

        T = float(self.scales.get("torque_Nm", 500.0))
        S = float(self.scales.get("speed_rpm", 5000.0))

        def physical(name):  # (suffix, scale) of a normalized column, or None
            base = name.split("_", 1)[1] if name.startswith(
                ("initial_", "measured_", "output_", "setpoint_")) else name
            if base in ("engine_torque", "oncoming_clutch", "offgoing_clutch",
                        "propshaft_torque"):
                return "Nm", T
            if base == "engine_torque_rate":
                return "Nm_per_s", T
            if base.endswith("engine_speed"):
                return "rpm", S
            return None

        cols = {"time_s": self.time}
        cols.update({k: v for k, v in self.profiles.items()})
        for j, n in enumerate(self.output_names):
            if self.outputs.size:
                cols[f"output_{n}"] = self.outputs[:, j]
            if self.setpoints.size:
                cols[f"setpoint_{n}"] = self.setpoints[:, j]
        for k in list(cols)[1:]:
            unit = physical(k)
            if unit is not None:
                cols[f"{k}_{unit[0]}"] = np.asarray(cols[k], float) * unit[1]
        return pd.DataFrame(cols)


def optimize_control(problem: ShiftControlProblem, x0=None, optimizer: str | None = None,
                     max_iter: int | None = None, tol: float | None = None,
                     checkpoint=None, resume=None) -> ControlResult:
    """Minimize the problem's J over its knot values from the initial guess (or ``x0``).

    checkpoint: object with ``save(iteration, x, state)`` called after every iteration;
    resume: ``{"iteration", "x", "state": {"history"}}`` from ``Checkpoint.load()`` to
    continue from (the optimizer restarts at that iterate; L-BFGS-B rebuilds its memory).
    """
    opt = problem.options
    optimizer = optimizer or opt.optimizer
    max_iter = max_iter or opt.max_iter
    tol = opt.tol if tol is None else tol
    base = problem.initial_profiles()
    x0 = problem.x_from_profiles(*base) if x0 is None else np.asarray(x0, float)
    lo, hi = _bounds_arrays(problem.bounds(), x0.size)
    x0 = np.clip(x0, lo, hi)
    fg = problem.value_and_grad
    xs, it0, hist0 = x0, 0, []
    if resume is not None:
        xs = np.clip(np.asarray(resume["x"], float), lo, hi)
        it0, hist0 = int(resume["iteration"]), list(resume["state"]["history"])
    hist_now = list(hist0)

    def on_iterate(it, x, J):
        hist_now.append(float(J))
        if checkpoint is not None:
            checkpoint.save(it0 + it, x, {"history": hist_now, "optimizer": optimizer})

    left = max_iter - it0
    if checkpoint is not None and resume is None:
        hist_now.append(float(fg(xs)[0]))
        checkpoint.save(0, xs, {"history": hist_now, "optimizer": optimizer})
    if optimizer not in ("lbfgsb", "linemin"):
        raise DataError(f"unknown optimizer {optimizer!r}; use 'lbfgsb' or 'linemin'")
    if left <= 0:  # resumed at the limit: the checkpoint's iterate is the result (one
        # more iteration made a 201-iteration run of max_iter 200)
        Jx = float(fg(xs)[0])
        r = dict(x=xs, fun=Jx, nit=0, nfev=1, success=True, history=[Jx],
                 message="maximum number of iterations reached (resumed at the limit)")
    elif optimizer == "lbfgsb":
        r = lbfgsb(fg, xs, problem.bounds(), left, tol, on_iterate=on_iterate)
    else:
        r = line_minimization(fg, xs, problem.bounds(), left, tol, on_iterate=on_iterate)
    if hist0:  # resumed: the whole run's history and iteration count
        r["history"] = hist0 + list(r["history"][1:])
        r["nit"] += it0
    J0 = float(r["history"][0])
    Jf = float(r["fun"])
    if not np.isfinite(Jf):
        status = "failed"
    elif r["nit"] >= max_iter and not r["message"].startswith("CONV"):
        status = "max_iter"
    else:
        status = "converged" if r["success"] else "failed"
    res = result_from_x(problem, r["x"], x0, J0, Jf, r["history"], r["nit"], status,
                        r["message"], optimizer)
    if getattr(opt, "plant_robust", False):
        robust_plant_refine(res, opt)
    return res


def robust_plant_refine(res: ControlResult, opt) -> ControlResult:
    """The robust option over plant variations (:mod:`plant_tune`), in place on ``res``.

    Start: the better (mean training cost) of the phase parameters derived from the model
    optimum (:func:`plant_tune.from_model_result`) and :data:`plant_tune.PRETUNED`; then
    ``opt.plant_max_evals`` Nelder-Mead evaluations on ``opt.plant_shifts`` variations.
    """
    from . import plant_tune as pt

    starts = {"pretuned": pt.FeedforwardParams(**pt.PRETUNED)}
    try:
        starts["model"] = pt.from_model_result(res)
    except DataError as e:  # invalid model trajectory: keep the pre-tuned start
        res.message += f"; model start not usable for the plant: {e}"
    t = pt.tune(n_train=opt.plant_shifts, seed=opt.plant_seed, starts=starts,
                max_evals=opt.plant_max_evals)
    res.feedforward = t.params.to_dict()
    res.plant_tune = {
        "start": t.start_label, "cost_initial": t.cost_initial, "cost_final": t.cost_final,
        "evaluations": t.nfev, "status": t.status, "shifts": opt.plant_shifts,
        "seed": opt.plant_seed, "metrics": ["torque_dip_Nm", "peak_jerk_m_s3", "shift_time_s",
                                                     "flare_rpm"],
        "baseline_mean": t.baseline_mean.tolist(), "tuned_mean": t.tuned_mean.tolist()}
    return res


def result_from_x(problem, x, x0, J0, Jf, history, nit, status, message, optimizer):
    rate, clutch = problem.profiles(x)
    rate0, clutch0 = problem.profiles(x0)
    q, h = problem.simulate(profiles=(rate, clutch))
    members = getattr(problem, "problems", [problem])  # a robust problem: every model
    for k, member in enumerate(members):
        qk, hk = (q, h) if k == 0 else member.simulate(profiles=(rate, clutch))
        if np.all(np.isfinite(qk)) and np.all(np.isfinite(hk)):
            continue
        bad = int(np.argmax(~np.all(np.isfinite(qk[0]), axis=-1)))
        which = f" of model {k + 1} of {len(members)}" if len(members) > 1 else ""
        status = "invalid_model_trajectory"
        message = (f"{message}; the model trajectory{which} of the optimized controls is "
                   f"not finite from t = {problem.tau[bad]:.3f} s (the identified model left "
                   "its valid region); these profiles cannot be mapped to plant commands")
        break
    _, h0 = problem.simulate(profiles=(rate0, clutch0))
    mi = problem.measured_inputs[0]
    prof = {
        "engine_torque_rate": rate, "engine_torque": problem.engine_torque(rate),
        "oncoming_clutch": clutch, "offgoing_clutch": mi[:, 2],
        "initial_engine_torque_rate": rate0, "initial_engine_torque": problem.engine_torque(rate0),
        "initial_oncoming_clutch": clutch0,
        "measured_engine_torque": mi[:, 0], "measured_oncoming_clutch": mi[:, 1],
        "model_engine_speed": q[0, :, 0],
    }
    bd = problem.cost_breakdown(profiles=(rate, clutch))
    bd0 = problem.cost_breakdown(profiles=(rate0, clutch0))
    bd = {"final": bd, "initial": bd0}
    return ControlResult(
        time=problem.tau.copy(), profiles=prof, outputs=h[0], initial_outputs=h0[0],
        setpoints=problem.setpoints.copy(), states=q[0], cost_initial=J0, cost_final=Jf,
        cost_history=list(history), iterations=int(nit), status=status, message=message,
        optimizer=optimizer, scales=problem.scales.to_dict(), theta=list(problem.theta),
        knots={"engine_torque_rate": problem.knots[0], "oncoming_clutch": problem.knots[1]},
        breakdown=bd, state_names=tuple(problem.model.state_names),
        model_options=dict(problem.model_options))
