"""A small stand-in identification: Combined θ fitted to one (or a few) measured shifts.

Only for control development, tests and the robust option (several identified models)
while the full :mod:`shiftlab.identify` is not used: output-error cost on the measured
states (N̄f, N̄t, N̄p, Ῡp), initial state by :func:`shiftlab.control.problem.initial_state`
(so the fit and the control problem simulate from the same q0 rule), L-BFGS-B from the
nominal θ, the chain rule through q0(θ) included.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from shiftlab._jax import jax, jnp
from shiftlab.adjoint import OutputErrorCost
from shiftlab.data import Scales
from shiftlab.device import jit_arg, to_device
from shiftlab.models import Combined

from .problem import MEASURED, internal_torques


@dataclass
class QuickFit:
    """FitResult-like: ``theta`` (38,), ``model`` name, ``scales``, final cost, iterations,
    ``model_options`` (Combined's structural options, as in result.json)."""

    theta: np.ndarray
    scales: Scales = field(default_factory=Scales)
    model: str = "combined"
    cost: float = float("nan")
    iterations: int = 0
    model_options: dict = field(default_factory=dict)

    def to_result_json(self) -> dict:
        """The identification result.json layout (keys ``model``, ``theta``, ``scales``,
        ``model_options``)."""
        return {"model": self.model, "theta": Combined().theta_to_dict(self.theta),
                "scales": self.scales.to_dict(), "cost": self.cost,
                "model_options": dict(self.model_options)}


def quick_fit(shifts, scales: Scales | None = None, theta0=None, max_iter: int = 300,
              Q=(1.0, 1.0, 1.0, 1.0), model_options: dict | None = None) -> QuickFit:
    """Fit Combined to one or several Experiments (shared θ); returns a :class:`QuickFit`.

    ``model_options``: Combined's structural options (e.g. ``{"offgoing": "load_share",
    "return_spring": 0.09}``; :func:`shiftlab.models.combined_options` builds them in bar)."""
    scales = scales or Scales()
    shifts = list(shifts) if isinstance(shifts, (list, tuple)) else [shifts]
    m = Combined(**(model_options or {}))
    t = shifts[0].time
    y = np.stack([s.signals(list(MEASURED), scales) for s in shifts])
    u = np.stack([s.signals(list(m.input_names), scales) for s in shifts])
    cost = OutputErrorCost(m, t, u, y, measured=list(MEASURED), Q=np.asarray(Q, float))
    first = to_device(np.concatenate([y[:, 0], u[:, 0]], axis=1))  # (E, 4 + 3)

    def q0_of(theta):
        def one(f):
            nf, nt, np_, yp, yf, yc0, yc1 = f
            p = internal_torques(theta, yp, yf, yc0, yc1, model_options)
            return jnp.stack([nf, nt, np_, p[0], p[1], yp])
        return jax.vmap(one)(first)

    q0_jac = jax.jit(jax.jacfwd(q0_of))
    q0_fn = jax.jit(q0_of)

    def f(th):
        q0 = np.asarray(q0_fn(jit_arg(th)))
        J, g, gq0 = cost.value_and_grad(th, q0)
        if not np.isfinite(J):
            return 1e10, np.zeros_like(th)
        Jq = np.asarray(q0_jac(jit_arg(th)))  # (E, 6, 38)
        return J, g + np.einsum("en,enp->p", gq0, Jq)

    th0 = m.nominal_theta() if theta0 is None else np.asarray(theta0, float)
    r = minimize(f, th0, jac=True, method="L-BFGS-B", options={"maxiter": int(max_iter)})
    return QuickFit(np.asarray(r.x), scales, "combined", float(r.fun), int(r.nit),
                    m.options())
