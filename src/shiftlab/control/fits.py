"""The identification results (``result.json`` of ``shiftlab identify``) a control problem
is built on: found, read and checked with the file's name in every error."""

from __future__ import annotations

import json
from pathlib import Path

from shiftlab.errors import DataError


def fit_json_path(path) -> Path:
    """``path``, or ``path/result.json`` for the folder ``identify --out`` wrote."""
    path = Path(path)
    return path / "result.json" if path.is_dir() and (path / "result.json").is_file() else path


def read_fit_json(path) -> dict:
    """result.json of an identification (keys ``model``, ``theta``, ``scales``), or the
    folder holding it."""
    path = fit_json_path(path)
    if not path.is_file():
        raise DataError(f"{path}: fit result not found; pass --fit DIR/result.json")
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    except UnicodeDecodeError:
        raise DataError(f"{path}: not UTF-8 text, so not a result.json; pass the "
                        "result.json that `shiftlab identify` wrote") from None
    if not isinstance(d, dict) or "theta" not in d:
        raise DataError(f"{path}: no `theta` key; expected an identification result.json")
    if "model" not in d:  # e.g. a control.json, which has a theta too
        what = " (it is a control result)" if "profiles" in d else ""
        raise DataError(f"{path}: not an identification result: no `model` key{what}; pass "
                        "the result.json that `shiftlab identify --model combined` wrote")
    if d["model"] != "combined":
        raise DataError(f"{path}: model is `{d['model']}`, control needs a `combined` fit")
    _check_fit_values(path, d)
    return d


def _check_fit_values(path, d: dict) -> None:
    """θ by name, every one of the 38, a finite number (a missing one was taken from the
    nominal θ, silently; :func:`shiftlab.control.problem.theta_and_scales` refuses that
    too, without the path), scales that are positive numbers, model options the combined
    model takes: named with the file."""
    import dataclasses
    import math

    from shiftlab.data import Scales
    from shiftlab.errors import ModelError
    from shiftlab.models import Combined

    th, names = d["theta"], Combined().param_names
    if not isinstance(th, dict):
        raise DataError(f"{path}: `theta` must map parameter names to values, got "
                        f"{type(th).__name__}; pass the result.json `shiftlab identify` wrote")
    missing = [n for n in names if n not in th]
    if missing:
        raise DataError(f"{path}: `theta` lacks {', '.join(missing[:4])}"
                        f"{', ...' if len(missing) > 4 else ''} ({len(missing)} of the "
                        f"{len(names)} needed); pass the result.json that `shiftlab identify "
                        "--model combined` wrote")
    extra = [n for n in th if n not in names]
    if extra:
        raise DataError(f"{path}: `theta` has unknown parameter `{extra[0]}`; a combined fit "
                        f"has {names[0]} ... {names[-1]}")
    for n in names:
        v = th[n]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise DataError(f"{path}: theta `{n}` = {v!r} is not a finite number; rerun "
                            "`shiftlab identify`")
    sc = d.get("scales") or {}
    if not isinstance(sc, dict):
        raise DataError(f"{path}: `scales` must be a table of scales, got {type(sc).__name__}")
    known = [f.name for f in dataclasses.fields(Scales)]
    for k, v in sc.items():
        if k not in known:
            raise DataError(f"{path}: unknown scale `{k}`; scales are {', '.join(known)}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                math.isfinite(v) and v > 0):
            raise DataError(f"{path}: scale `{k}` = {v!r} must be a positive number")
    mo = d.get("model_options") or {}
    if not isinstance(mo, dict):
        raise DataError(f"{path}: `model_options` must be a table, got {type(mo).__name__}")
    try:
        Combined(**mo)
    except (ModelError, TypeError, ValueError) as e:
        raise DataError(f"{path}: `model_options` {mo}: {e}; rerun `shiftlab identify`") \
            from None
