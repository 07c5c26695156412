"""Validate an identified model on shifts it has not seen, after the fit (``shiftlab
validate``): MATLAB's ``compare(data, sys)`` for a result.json.

>>> v = validate_files("fit/result.json", ["logs/shift_031.csv"], out="val")
>>> v["validate"]["shift_031.csv"]["engine_speed"]      # NRMSE fit %

The protocol is the one ``identify --validate`` applies (:func:`shiftlab.identify.fit.
validation`): each shift starts from its first samples (hidden torques by the
first-sample rule), and where the fit estimated per-shift engine-torque gains, each
held-out shift's gain is calibrated on its own pre-command window only; the whole shift
is then simulated with the fit's θ.  So a shift validated here scores what it would
have scored as an ``identify --validate`` file of that fit.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from shiftlab.errors import DataError
from shiftlab.identify.result import FitResult

#: at most this many per-shift figures are written (the first shifts)
MAX_FIGURES = 20


def options_of(result: FitResult, source: str = ""):
    """The IdentifyOptions a fit ran with (result.json ``options``); keys a newer version
    wrote that this one does not know are a DataError naming them."""
    from shiftlab.identify.options import IdentifyOptions

    known = {f.name for f in dataclasses.fields(IdentifyOptions)}
    opts = dict(result.options or {})
    extra = sorted(set(opts) - known)
    if extra:
        raise DataError(f"{source or 'result.json'}: options {', '.join(extra)} are not "
                        "ones this shiftlab knows; validate with the version that fitted it")
    return IdentifyOptions(**{**opts, "model": result.model})


def validate_experiments(result: FitResult, experiments, source: str = "") -> dict:
    """Score ``result``'s θ on held-out Experiments (named by file).

    Returns {"model", "structure", "validate": {shift: {channel: NRMSE %}}, "metrics":
    {shift: {channel: {fit, rmse, unit, ...}}}, "metrics_plain" (gain 1, where gains are
    calibrated), "gains": {shift: {input: gain}}, "warnings": [...], "states" (E, K, n)
    and "problems" (not JSON; for figures)}.
    """
    from shiftlab.identify.api import problem_from_options
    from shiftlab.identify.fit import validation

    exps = list(experiments)
    if not exps:
        raise DataError("no shifts to validate on; pass --validate FILE...")
    o = options_of(result, source)
    nu = result.nuisance or {}
    inputs = list(nu.get("inputs", []))
    prob = problem_from_options(o, exps[:1], nuisance=inputs)
    if list(prob.model.param_names) != list(result.param_names):
        raise DataError(f"{source or 'result.json'}: its parameters are not those of the "
                        f"{result.model} model this shiftlab builds from its options")
    warn = []
    if inputs and "channel_weights" in nu:  # the fit's calibration, not these shifts'
        prob.calibration_from = (nu["channel_weights"], nu["n_train"])
    elif inputs:
        prob.calibration_from = (prob.calibration[0], max(len(result.train), 1))
        warn.append("this result.json predates the record of its gain calibration's "
                    "channel weights: the held-out gains are calibrated with these shifts' "
                    "own, so they may differ slightly from identify --validate's")
    v = validation(prob, result.theta_vector(), exps)
    trained = {d: name for name, d in (result.digests or {}).items()}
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
        g = np.asarray(v["gains"], float).reshape(len(exps), len(inputs))
        gains = {e.name: dict(zip(inputs, map(float, g[i]), strict=True))
                 for i, e in enumerate(exps)}
    out = {
        "model": result.model, "structure": result.structure_label().strip(" ()") or "",
        "validate": {s: {c: m["fit"] for c, m in d.items()} for s, d in v["metrics"].items()},
        "metrics": v["metrics"], "gains": gains, "warnings": warn,
        "states": v["states"], "problems": v.get("problems") or [v["problem"]],
    }
    if "metrics_plain" in v:
        out["metrics_plain"] = v["metrics_plain"]
    return out


def validate_files(fit, files, out=None, channel_map=None, check_plausibility: bool = True,
                   rate: float | None = None, force: bool = False) -> dict:
    """Load ``fit`` (result.json or its folder) and shift ``files`` (read as ``identify``
    reads them: ``channel_map``, ``rate``, ``check_plausibility``), validate
    (:func:`validate_experiments`); with ``out``, write ``out/validation.json`` and one
    figure per shift (``validation_<shift>.png``, model vs measurement, the first
    :data:`MAX_FIGURES`).  Returns the JSON content (``files``: what was written)."""
    from shiftlab.control.fits import fit_json_path
    from shiftlab.identify.api import _expand_patterns, load_shifts

    path = fit_json_path(fit)
    result = FitResult.load(path)
    paths = _expand_patterns(files)
    if not paths:
        raise DataError("no shifts to validate on; pass --validate FILE...")
    exps, said = load_shifts(paths, channel_map, rate, check_plausibility)
    v = validate_experiments(result, exps, str(path))
    v["warnings"][:0] = said
    payload = {k: x for k, x in v.items() if k not in ("states", "problems")}
    payload = {"fit": str(path), "shifts": [str(p) for p in paths], **payload}
    if out is not None:
        payload["files"] = _write(Path(out), result, exps, v, payload, force)
    return payload


def _write(out: Path, result: FitResult, exps, v: dict, payload: dict, force: bool) -> list:
    """validation.json and the per-shift figures into ``out``."""
    from shiftlab.atomic import write_json_atomic
    from shiftlab.cli.common import prepare_out
    from shiftlab.identify.plots import fig3
    from shiftlab.identify.result import json_safe
    from shiftlab.report.figures import save_figures

    prepare_out(out, force, ("validation.json",))
    shown = dataclasses.replace(result, fit={"validate": v["validate"]})
    todo = [(f"validation_{Path(e.name).stem}.png",
             lambda e=e, i=i: fig3(shown, e, split="validate", states=v["states"][i]))
            for i, e in enumerate(exps[:MAX_FIGURES])]
    files = [str(p) for p in save_figures(todo, out)]
    body = {**payload, "files": files + [str(out / "validation.json")]}
    files.append(str(write_json_atomic(out / "validation.json", json_safe(body))))
    return files


__all__ = ["options_of", "validate_experiments", "validate_files"]
