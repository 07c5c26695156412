"""FitResult: everything an identification produced, saved as JSON + ``.npz`` arrays."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shiftlab.atomic import json_safe, restore_nonfinite
from shiftlab.errors import DataError

#: arrays stored in the .npz next to result.json (not in the JSON)
ARRAY_FIELDS = ("theta_array", "q0_array", "cost_history", "grad_norm_history",
                "covariance", "correlation", "train_states", "validate_states", "t")


#: .npz entries recording the non-finite floats result.json holds as null: their JSON
#: paths (each a JSON list of keys and indices) and values
NONFINITE_PATHS, NONFINITE_VALUES = "nonfinite_paths", "nonfinite_values"


def _nulls_to(o, value):
    """``o`` with each null replaced by ``value(key)`` (its dict key or list index)."""
    if isinstance(o, dict):
        return {k: value(k) if v is None else _nulls_to(v, value) for k, v in o.items()}
    if isinstance(o, list):
        return [value(i) if v is None else _nulls_to(v, value) for i, v in enumerate(o)]
    return o


#: what a null stands for in a result.json without the .npz record (written before the
#: record existed, or copied alone), by section and key: a std is inf (a flat direction
#: of the cost), a CI [-inf, inf], a fit % -inf and an RMSE inf (a diverged simulation,
#: :mod:`shiftlab.identify.metrics`); any other metric NaN
CONTEXT_NULLS = {
    "std": lambda k: math.inf,
    "ci": lambda k: -math.inf if k == 0 else math.inf,
    "fit": lambda k: -math.inf,
    "metrics": lambda k: {"fit": -math.inf, "rmse": math.inf}.get(k, math.nan),
    "noise_std": lambda k: math.nan,
}


@dataclass
class FitResult:
    """Result of :func:`shiftlab.identify.fit`.

    theta: name -> value; q0: shift name -> {state: value}; fit: {"train"|"validate":
    {shift: {channel: NRMSE %}}}; metrics: same nesting with fit, rmse (physical unit),
    residual whiteness (with nuisance gains also "validate_plain": the gain-1 first-sample
    validation next to the pre-window-calibrated one in "validate"; with two or more
    training shifts and start values or gains estimated per shift, "train_validated":
    the training shifts validated as held-out ones, what a new shift would score - a
    warning says when it is > 10 points below "train"); ci: name -> [lo, hi]
    (95 %); std: name -> σ; poorly_identifiable: names; timings: seconds; status /
    message: optimizer outcome.
    """

    model: str
    param_names: list[str]
    theta: dict[str, float]
    free: list[str]
    state_names: list[str]
    measured: list[str]
    q0: dict[str, dict[str, float]]
    cost: float
    cost_start: float
    grad_norm: float
    iterations: int
    nfev: int
    status: str
    message: str
    optimizer: str
    scales: dict
    fit: dict
    metrics: dict
    ci: dict = field(default_factory=dict)
    std: dict = field(default_factory=dict)
    poorly_identifiable: list[str] = field(default_factory=list)
    noise_std: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    init: dict = field(default_factory=dict)
    roles: dict = field(default_factory=dict)
    train: list[str] = field(default_factory=list)
    validate: list[str] = field(default_factory=list)
    options: dict = field(default_factory=dict)
    #: per-shift nuisance gains: {"inputs": [...], "protocol": str, "train": {shift:
    #: {input: gain}}, "validate": {shift: {input: gain}}} (empty without nuisance)
    nuisance: dict = field(default_factory=dict)
    #: {"constrained": bool, "weight", "margin_1_s", "penalty", "points", "blocks":
    #: [{"states": [...], "max_real_eig_1_s": float}]} at the fitted θ
    stability: dict = field(default_factory=dict)
    #: profile-likelihood CIs (``profile_ci`` option): name -> {ci, linearized, points,
    #: converged, unbounded, why[, message]}; see :func:`shiftlab.identify.profile_ci`
    profile_ci: dict = field(default_factory=dict)
    #: shift name -> :meth:`Experiment.digest` of the training shifts (a later user of
    #: ``q0`` checks it is the same shift, not only the same name)
    digests: dict = field(default_factory=dict)
    #: the problem's settings a shift is simulated and scored under (measured channels,
    #: substeps, input delays, q0 rule, gain inputs and their calibration's weights):
    #: :meth:`IdentificationProblem.setup`; empty in result.json files written before it
    setup: dict = field(default_factory=dict)
    #: how ``identify_files`` read the files: {"channel_map", "rate_hz"} where given
    loader: dict = field(default_factory=dict)
    #: the model's structural options (Combined: {"offgoing": "capacity" | "load_share",
    #: "return_spring": normalized});
    #: empty in result.json files written before they existed (= the defaults)
    model_options: dict = field(default_factory=dict)
    # arrays (.npz)
    theta_array: np.ndarray | None = None
    q0_array: np.ndarray | None = None
    cost_history: np.ndarray | None = None
    grad_norm_history: np.ndarray | None = None
    covariance: np.ndarray | None = None
    correlation: np.ndarray | None = None
    train_states: np.ndarray | None = None
    validate_states: np.ndarray | None = None
    t: np.ndarray | None = None

    @property
    def success(self) -> bool:
        return self.status in ("converged", "line_search_failed")

    def structure_label(self) -> str:
        """" (load-share off-going input)" for a non-default structure, else "" (titles)."""
        og = (self.model_options or {}).get("offgoing", "capacity")
        return "" if og == "capacity" else f" ({og.replace('_', '-')} off-going input)"

    def theta_vector(self) -> np.ndarray:
        return np.array([self.theta[k] for k in self.param_names])

    def to_dict(self) -> dict:
        return self._json()

    def _json(self, found: list | None = None) -> dict:
        """The result.json content, non-finite floats as null (``found``: see json_safe)."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k not in ARRAY_FIELDS}
        d["cost_history"] = self.cost_history
        d["grad_norm_history"] = self.grad_norm_history
        return json_safe(d, found)

    def save(self, folder, name: str = "result") -> Path:
        """Write ``folder/result.json`` and ``folder/result.npz``; returns the JSON path.

        JSON has no inf or NaN, so result.json holds them as null; the .npz records
        which value each null stands for and :meth:`load` puts it back (exact round trip).
        """
        from shiftlab.atomic import replace_atomic, write_json_atomic

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        found: list = []
        payload = self._json(found)
        found = [(p, v) for p, v in found if p[0] not in ARRAY_FIELDS]  # (in the .npz)
        arrays = {k: np.asarray(getattr(self, k), float) for k in ARRAY_FIELDS
                  if getattr(self, k) is not None}
        arrays[NONFINITE_PATHS] = np.array([json.dumps(p) for p, _ in found], dtype=str)
        arrays[NONFINITE_VALUES] = np.array([v for _, v in found], float)
        replace_atomic(folder / f"{name}.npz", lambda f: np.savez(f, **arrays))
        return write_json_atomic(folder / f"{name}.json", payload)

    @classmethod
    def load(cls, path) -> FitResult:
        """Load from ``result.json`` (or a folder holding it); arrays and inf/NaN from the .npz.

        result.json holds inf / NaN as null: the .npz's record restores them exactly; a
        file without the record gets them by :data:`CONTEXT_NULLS`."""
        path = Path(path)
        if path.is_dir():
            path = path / "result.json"
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise DataError(f"{path}: no fit result there; check the path") from None
        except json.JSONDecodeError as e:
            raise DataError(f"{path}: not valid JSON ({e})") from None
        except UnicodeDecodeError:
            raise DataError(f"{path}: not UTF-8 text, so not a result.json; pass the "
                            "result.json that `shiftlab identify` wrote") from None
        except IsADirectoryError:
            raise DataError(f"{path}: is a folder; pass a fit's result.json") from None
        if not isinstance(d, dict):
            raise DataError(f"{path}: a JSON {type(d).__name__}, not the object a fit's "
                            "result.json holds; pass the result.json `shiftlab identify` "
                            "wrote")
        npz = path.with_suffix(".npz")
        arrays = {}
        if npz.exists():
            with np.load(npz) as z:
                arrays = {k: z[k] for k in z.files}
        if isinstance(d, dict) and NONFINITE_PATHS in arrays:
            restore_nonfinite(d, arrays[NONFINITE_PATHS], arrays[NONFINITE_VALUES])
        elif isinstance(d, dict):
            for k, value in CONTEXT_NULLS.items():
                if k in d:
                    d[k] = _nulls_to(d[k], value)
        fields = set(cls.__dataclass_fields__)
        kw = {k: v for k, v in d.items() if k in fields and k not in ARRAY_FIELDS}
        missing = [k for k in ("model", "param_names", "theta") if k not in kw]
        if missing:
            raise DataError(f"{path}: not a fit result (missing `{missing[0]}`)")
        defaults = dict(free=[], state_names=[], measured=[], q0={}, cost=float("nan"),
                        cost_start=float("nan"), grad_norm=float("nan"), iterations=0,
                        nfev=0, status="unknown", message="", optimizer="", scales={},
                        fit={}, metrics={})
        for k, v in defaults.items():
            kw.setdefault(k, v)
        for k in ("cost", "cost_start", "grad_norm"):
            kw[k] = float("nan") if kw[k] is None else kw[k]
        r = cls(**kw)
        for k in ARRAY_FIELDS:
            if k in arrays:
                setattr(r, k, arrays[k])
        return r

    def to_frame(self):
        """Parameters as a pandas DataFrame (value, std, 95 % CI, free)."""
        import pandas as pd

        rows = []
        for k in self.param_names:
            lo, hi = self.ci.get(k, [None, None])
            rows.append({"parameter": k, "value": self.theta[k], "std": self.std.get(k),
                         "ci_low": lo, "ci_high": hi, "free": k in self.free,
                         "poorly_identifiable": k in self.poorly_identifiable})
        return pd.DataFrame(rows).set_index("parameter")


