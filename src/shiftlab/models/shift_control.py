"""Eq. (11): the augmented model for feedforward control optimization.

Engine torque becomes a state (q7 = Ῡf) driven by its rate (a control), the on-coming
clutch torque Ῡc1 is the other control, and the off-going clutch torque Ῡc0 is
exogenous (its capacity, under Combined's load-share structure: the torque it transmits
then follows the controls).  The paper also lists N̄p/N̄f, Ῡf/Ῡp and η as "states";
they are algebraic functions of the seven dynamic states, so here they are
:meth:`ShiftControl.outputs` (an optional eighth state, the propshaft torque low-passed,
serves a jerk cost).
η = N̄pῩp/(N̄fῩf) (the paper's printed denominator repeats N̄p: a typo).
"""

from __future__ import annotations

import numpy as np

from shiftlab._jax import jnp
from shiftlab.errors import ModelError
from shiftlab.models.base import Model
from shiftlab.models.combined import Combined

_DEN_EPS = 1e-6


def propshaft_torque_rate(q, jerk_tau: float):
    """(Ῡp − z)/τ [1/s (T/T_scale)] from states q (..., 8): dῩp/dt through the jerk filter
    of time constant ``jerk_tau`` [s] (:class:`ShiftControl`)."""
    return (q[..., 5] - q[..., 7]) / jerk_tau


def _safe_div(a, b):
    return a / jnp.where(jnp.abs(b) > _DEN_EPS, b, _DEN_EPS)


class ShiftControl(Model):
    """Augmented model on an identified ``Combined`` θ (38 values)."""

    name = "shift-control"
    state_names = Combined.state_names + ("engine_torque",)
    input_names = ("engine_torque_rate", "oncoming_clutch", "offgoing_clutch")
    control_names = ("engine_torque_rate", "oncoming_clutch")
    exogenous_names = ("offgoing_clutch",)
    param_names = Combined.param_names
    output_names = ("propshaft_torque", "engine_torque", "speed_ratio", "torque_ratio",
                    "efficiency")
    state_units = Combined.state_units + ("1 (T/T_scale)",)
    input_units = ("1/s (T/T_scale)", "1 (T/T_scale)", "1 (T/T_scale)")

    def __init__(self, theta=None, jerk_tau: float = 0.0, **combined_options):
        """``jerk_tau`` [s] > 0 adds an 8th state, Ῡp low-passed: dz/dt = (Ῡp − z)/τ, so
        that (Ῡp − z)/τ (:meth:`propshaft_torque_rate`) is the propshaft torque's rate
        through a first-order filter, a jerk proxy a cost can weigh.
        ``combined_options``: Combined's structural options (offgoing, return_spring)."""
        self._combined = Combined(**combined_options)
        if not (np.isfinite(jerk_tau) and jerk_tau >= 0):
            raise ModelError(f"ShiftControl: `jerk_tau` must be >= 0 s, got {jerk_tau!r}")
        self.jerk_tau = float(jerk_tau)
        if self.jerk_tau > 0:
            self.state_names = type(self).state_names + ("propshaft_torque_filtered",)
            self.state_units = type(self).state_units + ("1 (T/T_scale)",)
        th = self._combined.nominal_theta() if theta is None else np.asarray(theta, float)
        if th.shape != (38,):
            raise ModelError(f"ShiftControl needs the 38 Combined parameters, got {th.shape}")
        self.theta = th

    def nominal_theta(self) -> np.ndarray:
        return self.theta.copy()

    def _static_key(self):
        return (self.jerk_tau, *self._combined._static_key())

    def propshaft_torque_rate(self, q):
        """:func:`propshaft_torque_rate` with this model's filter."""
        return propshaft_torque_rate(q, self.jerk_tau)

    def options(self) -> dict:
        """The structural options of its Combined part (:meth:`Combined.options`)."""
        return self._combined.options()

    def rhs(self, q, theta, u):
        yf_rate, yc1, yc0 = jnp.unstack(u)
        dq6 = self._combined.rhs(q[:6], theta, jnp.stack([q[6], yc0, yc1]))
        if self.jerk_tau > 0:
            return jnp.concatenate([dq6, yf_rate[None], self.propshaft_torque_rate(q)[None]])
        return jnp.concatenate([dq6, yf_rate[None]])

    def outputs(self, q):
        """(Ῡp, Ῡf, N̄p/N̄f, Ῡf/Ῡp, η) from states q (..., 7 or 8)."""
        nf, np_, yp, yf = q[..., 0], q[..., 2], q[..., 5], q[..., 6]
        return jnp.stack(
            [yp, yf, _safe_div(np_, nf), _safe_div(yf, yp), _safe_div(np_ * yp, nf * yf)],
            axis=-1,
        )
