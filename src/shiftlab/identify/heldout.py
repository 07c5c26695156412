"""Validate an identified model on shifts it has not seen, after the fit (``shiftlab
validate``): MATLAB's ``compare(data, sys)`` for a result.json.

>>> v = validate_files("fit/result.json", ["logs/shift_031.csv"], out="val")
>>> v["validate"]["shift_031.csv"]["engine_speed"]      # NRMSE fit %

The protocol is the one ``identify --validate`` applies (:func:`shiftlab.identify.fit.
validation`): each shift starts from its first samples (hidden torques by the
first-sample rule), and where the fit estimated per-shift engine-torque gains, each
held-out shift's gain is calibrated on its own pre-command window only, with the fit's
channel weights and gain prior; the whole shift is then simulated with the fit's θ.  The
problem is rebuilt from result.json's ``setup`` (measured channels, substeps, input
delays, ...), its model from ``model`` and ``model_options``, so a shift validated here
scores what it scored, or would have, as an ``identify --validate`` file of that fit read
the same way (the fit's ``loader`` rate is the default here).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from shiftlab.errors import DataError, ShiftlabError
from shiftlab.identify.result import FitResult

#: at most this many per-shift figures are written (the first shifts; a warning says so)
MAX_FIGURES = 20

#: result.json ``setup`` keys and the types their values must have
SETUP_TYPES = {"measured": list, "substeps": int, "savgol_window": int,
               "input_delay_s": dict, "estimate_q0": str, "nuisance": list,
               "nuisance_weight": (int, float), "nuisance_sigma": (int, float),
               "nuisance_fit": str, "calibration_weights": list, "n_train": int}


def _bad(source: str, what: str) -> DataError:
    return DataError(f"{source}: {what}; pass the result.json `shiftlab identify` wrote (or "
                     "fit again)")


def checked_theta(result: FitResult, source: str) -> np.ndarray:
    """θ of ``result`` in its parameter order; a missing, non-numeric or non-finite entry
    is a DataError naming it (a hand-edited or truncated result.json)."""
    th = result.theta
    if not isinstance(th, dict) or not isinstance(result.param_names, list):
        raise _bad(source, "`theta` must map parameter names to values")
    for k in result.param_names:
        v = th.get(k)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            got = "missing" if k not in th else f"{v!r}"
            raise _bad(source, f"θ `{k}` is {got}, not a finite number")
    return np.array([float(th[k]) for k in result.param_names])


def _setup(result: FitResult, source: str) -> dict:
    """result.json's ``setup``, its types checked (empty: a result from before it)."""
    s = result.setup
    if not s:
        return {}
    if not isinstance(s, dict):
        raise _bad(source, f"`setup` must be an object, got {type(s).__name__}")
    for k, t in SETUP_TYPES.items():
        if k not in s:
            raise _bad(source, f"`setup` has no `{k}`")
        if isinstance(s[k], bool) or not isinstance(s[k], t):
            raise _bad(source, f"`setup.{k}` is {s[k]!r}")
    w = s["calibration_weights"]
    if len(w) != len(s["measured"]) or not all(
            isinstance(x, (int, float)) and math.isfinite(x) and x >= 0 for x in w):
        raise _bad(source, f"`setup.calibration_weights` must be {len(s['measured'])} "
                   "non-negative numbers, one per measured channel")
    if s["n_train"] < 1 or s["substeps"] < 1:
        raise _bad(source, "`setup.n_train` and `setup.substeps` must be at least 1")
    return s


def options_of(result: FitResult, source: str = ""):
    """The IdentifyOptions a fit ran with (result.json ``options``; for a result without
    ``setup``); keys this version does not know are a DataError naming them."""
    from shiftlab.identify.options import IdentifyOptions

    opts = result.options if result.options is not None else {}
    if not isinstance(opts, dict):
        raise _bad(source, f"`options` must be an object, got {type(opts).__name__}")
    known = {f.name for f in dataclasses.fields(IdentifyOptions)}
    extra = sorted(set(opts) - known)
    if extra:
        raise DataError(f"{source or 'result.json'}: options {', '.join(extra)} are not "
                        "ones this shiftlab knows; validate with the version that fitted it")
    try:
        return IdentifyOptions(**{**opts, "model": result.model})
    except (TypeError, ValueError) as e:
        raise _bad(source, f"its `options` do not make options ({e})") from None


def _problem(result: FitResult, exps, source: str, warn: list):
    """The problem the held-out ``exps`` are scored under (see the module docstring)."""
    from shiftlab.data import Scales
    from shiftlab.identify.api import build_model, problem_from_options
    from shiftlab.identify.fit import structural_options
    from shiftlab.identify.problem import IdentificationProblem

    s = _setup(result, source)
    try:
        sc = Scales(**result.scales)
    except TypeError as e:
        raise _bad(source, f"its `scales` are not shiftlab's ({e})") from None
    if s:
        try:
            model = build_model(result.model, result.model_options or {})
        except TypeError as e:
            raise _bad(source, f"its `model_options` are not the model's ({e})") from None
        try:
            prob = IdentificationProblem(
                model, exps, measured=s["measured"], scales=sc, Q=1.0,
                substeps=s["substeps"], savgol_window=s["savgol_window"],
                input_delay_s=s["input_delay_s"] or None, estimate_q0=s["estimate_q0"],
                nuisance=s["nuisance"], nuisance_weight=s["nuisance_weight"],
                nuisance_sigma=s["nuisance_sigma"], nuisance_fit=s["nuisance_fit"],
                stability="none")
        except (ShiftlabError, TypeError, ValueError) as e:  # (values from the file)
            raise _bad(source, f"its `setup` does not make a problem ({e})") from None
        prob.calibration_from = (s["calibration_weights"], s["n_train"])
        return prob
    # a result.json from before `setup`: its options (defaults where it recorded none)
    o = options_of(result, source)
    n_train = max(len(result.train or ()), 1)
    if o.estimate_q0 == "auto":  # resolved by the fit's shift count, not these shifts'
        o = dataclasses.replace(o, estimate_q0="rule" if n_train >= 2 else "unmeasured")
    o = dataclasses.replace(o, stability="none")
    nu = result.nuisance if isinstance(result.nuisance, dict) else {}
    inputs = list(nu.get("inputs", []))
    prob = problem_from_options(o, exps, nuisance=inputs)
    built = structural_options(prob.base_model)
    if result.model_options and built != result.model_options:
        raise _bad(source, f"its `model_options` {result.model_options} are not those its "
                   f"`options` build ({built})")
    if inputs:  # ``Q`` divides by the shift count: the fit's was its training shifts'
        q, n = prob.calibration
        prob.calibration_from = (q * n / n_train, n_train)
    warn.append("this result.json predates its `setup` record: the shifts are scored under "
                "its recorded options (defaults where it has none: a fit made through the "
                "Python API records few) and, where it has gains, calibrated with the first "
                "held-out shift's channel variances, so the scores can differ from identify "
                "--validate's (and the gains with the order of the files); fit again to "
                "record it")
    return prob


def validate_experiments(result: FitResult, experiments, source: str = "") -> dict:
    """Score ``result``'s θ on held-out Experiments (named by file).

    Returns {"model", "structure", "fit_status", "validate": {shift: {channel: NRMSE
    %}}, "metrics": {shift: {channel: {fit, rmse, unit, ...}}}, "metrics_plain" (gain 1,
    where gains are calibrated), "gains": {shift: {input: gain}}, "warnings": [...],
    "states" (E, K, n; not JSON, for figures)}.
    """
    from shiftlab.identify.fit import validation

    src = source or "result.json"
    exps = list(experiments)
    if not exps:
        raise DataError("no shifts to validate on; pass --validate FILE...")
    theta = checked_theta(result, src)
    warn: list = []
    if result.status not in ("converged", "max_iter", "line_search_failed"):
        warn.append(f"the fit ended with status `{result.status}` ({result.message})")
    stab = result.stability if isinstance(result.stability, dict) else {}
    worst = max((b.get("max_real_eig_1_s", -np.inf) for b in stab.get("blocks", ())
                 if isinstance(b, dict) and isinstance(b.get("max_real_eig_1_s"), (int, float))),
                default=-np.inf)
    if worst > 0:
        warn.append(f"the fitted model is unstable at its training states (max Re λ = "
                    f"{worst:+.3g} 1/s): a held-out shift can diverge from it, and small "
                    "changes of a shift's start move its score a lot")
    prob = _problem(result, exps[:1], src, warn)
    if list(prob.model.param_names) != list(result.param_names):
        raise _bad(src, f"its parameters are not those of the {result.model} model this "
                   "shiftlab builds")
    v = validation(prob, theta, exps)
    digests = result.digests if isinstance(result.digests, dict) else {}
    trained = {d: name for name, d in digests.items()}
    for e in exps:
        twin = trained.get(e.digest())
        if twin is not None:
            warn.append(f"{e.name} has the same data as the fit's training shift {twin}: "
                        "its score is not a held-out one")
    for e, st in zip(exps, v["states"], strict=True):
        bad = np.flatnonzero(np.isnan(st[: e.time.size]).any(axis=-1))
        if bad.size:
            warn.append(f"{e.name}: the model's simulation left its valid region at t = "
                        f"{e.time_from_command[bad[0]]:.3g} s (diverged), so its fit is "
                        "-inf; the identified model does not carry over to this shift")
    for e, info in zip(exps, v.get("calibration", ()), strict=False):
        if "note" in info:
            warn.append(f"{e.name}: engine-torque gain calibration: {info['note']}")
    gains = {}
    if "gains" in v:  # (E, inputs): each held-out shift's calibrated gain
        inputs = list(prob.nuisance)
        g = np.asarray(v["gains"], float).reshape(len(exps), len(inputs))
        gains = {e.name: dict(zip(inputs, map(float, g[i]), strict=True))
                 for i, e in enumerate(exps)}
    out = {
        "model": result.model, "structure": result.structure_label().strip(" ()"),
        "fit_status": result.status,
        "validate": {s: {c: m["fit"] for c, m in d.items()} for s, d in v["metrics"].items()},
        "metrics": v["metrics"], "gains": gains, "warnings": warn, "states": v["states"],
    }
    if "metrics_plain" in v:
        out["metrics_plain"] = v["metrics_plain"]
    return out


def validate_files(fit, files, out=None, channel_map=None, check_plausibility: bool = True,
                   rate: float | None = None, force: bool = False) -> dict:
    """Load ``fit`` (result.json or its folder) and shift ``files`` (read as ``identify``
    reads them: ``channel_map``, ``rate`` - None: the fit's own, where it recorded one -
    and ``check_plausibility``), validate (:func:`validate_experiments`); with ``out``,
    write ``out/validation.json`` and one figure per shift (``validation_<file>.png``,
    model vs measurement, the first :data:`MAX_FIGURES`).  Returns the JSON content
    (``files``: what was written)."""
    from shiftlab.control.fits import fit_json_path
    from shiftlab.data.channel_map import ChannelMap
    from shiftlab.identify.api import expand_shift_paths, load_shifts

    path = fit_json_path(fit)
    if path.is_dir() and (path / "validation.json").is_file():
        raise DataError(f"{path}: holds a validation (validation.json), not a fit; pass the "
                        "folder `identify --out` wrote (validation.json's `fit` names it)")
    result = FitResult.load(path)
    paths = expand_shift_paths(files)
    if not paths:
        raise DataError("no shifts to validate on; pass --validate FILE...")
    if out is not None:
        from shiftlab.cli.common import prepare_out

        prepare_out(Path(out), force, ("validation.json",))  # refused before the work
    notes = []
    loader = result.loader if isinstance(result.loader, dict) else {}
    fit_rate = loader.get("rate_hz")
    if rate is None and isinstance(fit_rate, (int, float)):
        rate = float(fit_rate)
        notes.append(f"the shifts are read at the fit's {rate:g} Hz (its [data] rate_hz)")
    elif rate is not None and isinstance(fit_rate, (int, float)) and rate != fit_rate:
        notes.append(f"the shifts are read at {rate:g} Hz, the fit's at {fit_rate:g} Hz")
    fit_map = loader.get("channel_map")
    given = None if channel_map is None else ChannelMap.from_dict(dict(channel_map)) \
        if not isinstance(channel_map, ChannelMap) else channel_map
    if given is None and isinstance(fit_map, dict):
        try:
            channel_map = ChannelMap.from_dict(fit_map)
        except (ShiftlabError, TypeError, ValueError) as e:
            raise _bad(str(path), f"its `loader.channel_map` is not a channel map ({e})") \
                from None
        notes.append("the shifts are read with the fit's channel map ([data] of its "
                     "--config); pass --config to read them another way")
    elif given is not None and isinstance(fit_map, dict) and given.to_dict() != fit_map:
        notes.append("the shifts are read with another channel map than the fit's")
    exps, said = load_shifts(paths, channel_map, rate, check_plausibility)
    v = validate_experiments(result, exps, str(path))
    v["warnings"][:0] = said
    v["notes"] = notes  # how the shifts were read (not a problem)
    if len(exps) > MAX_FIGURES and out is not None:
        v["warnings"].append(f"figures are written for the first {MAX_FIGURES} of the "
                             f"{len(exps)} shifts; validation.json scores every one")
    payload = {"fit": str(path), "shifts": [str(p) for p in paths],
               **{k: x for k, x in v.items() if k != "states"}}
    if out is not None:
        payload["files"] = _write(Path(out), result, exps, v, payload)
    return payload


def _write(out: Path, result: FitResult, exps, v: dict, payload: dict) -> list:
    """validation.json and the per-shift figures into ``out`` (the figures an earlier
    validation.json there listed are removed first: they would be taken for this one's)."""
    import json

    from shiftlab.atomic import json_safe, write_json_atomic
    from shiftlab.identify.plots import fig3
    from shiftlab.report.figures import save_figures

    try:
        old = json.loads((out / "validation.json").read_text(encoding="utf-8"))["files"]
    except (OSError, ValueError, KeyError, TypeError):
        old = []
    for f in old if isinstance(old, list) else ():
        p = Path(str(f))
        if p.parent == out and p.name.startswith("validation_") and p.suffix == ".png":
            p.unlink(missing_ok=True)
    shown = dataclasses.replace(result, fit={"validate": v["validate"]})
    def figure(e, i):  # Fig. 3's layout, titled with the fit and the shift's gain
        fig = fig3(shown, e, split="validate", states=v["states"][i])
        gain = ", ".join(f"{k.replace('_', ' ')} gain {g:.4g} (pre-command window)"
                         for k, g in v["gains"].get(e.name, {}).items())
        fig.suptitle(f"{result.model} fit {payload['fit']} ({result.status}), validated on "
                     f"held-out {e.name}" + (f"\n{gain}" if gain else ""), fontsize=10)
        return fig

    todo = [(f"validation_{e.name}.png", lambda e=e, i=i: figure(e, i))
            for i, e in enumerate(exps[:MAX_FIGURES])]
    files = [str(p) for p in save_figures(todo, out)]
    files.append(str(out / "validation.json"))
    write_json_atomic(out / "validation.json", json_safe({**payload, "files": files}))
    return files


__all__ = ["checked_theta", "options_of", "validate_experiments", "validate_files"]
