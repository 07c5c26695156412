"""Eq. (4): linear transmission output model with 20 parameters θ19–θ38."""

from __future__ import annotations

import numpy as np

from shiftlab._jax import jnp
from shiftlab.models.base import Model


def transmission_rhs(np_, yp1, yp2, yp, yf, yc0, yc1, th):
    """Eq. (4) with ``th`` holding θ19..θ38 at th[0]..th[19] (θk at th[k-19]).

    Matrix positions exactly as printed: A rows (θ19,0,0,θ20), (0,θ21,θ22,θ23),
    (0,θ26,θ27,θ28), (0,θ31,θ32,θ33); B rows (0,0,0), (θ24,θ25,θ36), (θ29,θ30,θ37),
    (θ34,θ35,θ38) acting on (Υf, Υc0, Υc1).
    """
    t = lambda k: th[k - 19]  # noqa: E731
    dnp = t(19) * np_ + t(20) * yp
    d1 = t(21) * yp1 + t(22) * yp2 + t(23) * yp + t(24) * yf + t(25) * yc0 + t(36) * yc1
    d2 = t(26) * yp1 + t(27) * yp2 + t(28) * yp + t(29) * yf + t(30) * yc0 + t(37) * yc1
    dp = t(31) * yp1 + t(32) * yp2 + t(33) * yp + t(34) * yf + t(35) * yc0 + t(38) * yc1
    return dnp, d1, d2, dp


class Transmission(Model):
    """Eq. (4).  States (N̄p, Ῡp1, Ῡp2, Ῡp); inputs (Ῡf, Ῡc0, Ῡc1)."""

    name = "transmission"
    state_names = ("propshaft_speed", "propshaft_torque_1", "propshaft_torque_2",
                   "propshaft_torque")
    input_names = ("engine_torque", "offgoing_clutch", "oncoming_clutch")
    param_names = tuple(f"theta{i}" for i in range(19, 39))
    state_units = ("1 (N/N_scale)",) + ("1 (T/T_scale)",) * 3
    input_units = ("1 (T/T_scale)",) * 3
    # ∂f/∂q is block-triangular: the speed row on its own, the three torque states
    stability_blocks = (("propshaft_speed",),
                        ("propshaft_torque_1", "propshaft_torque_2", "propshaft_torque"))

    def rhs(self, q, theta, u):
        return jnp.stack(transmission_rhs(*jnp.unstack(q), *jnp.unstack(u),
                                          jnp.unstack(theta)))

    def nominal_theta(self) -> np.ndarray:
        return np.array(NOMINAL_TR, dtype=float)


# Stable 3rd-order torque path (poles ≈ -20, -35±20j 1/s) and a slow speed mode.
NOMINAL_TR = (
    -0.05, 0.3,                         # θ19, θ20   speed row
    -30.0, 5.0, 2.0, 4.0, 10.0,         # θ21..θ25   Υp1 row
    -5.0, -25.0, 6.0, 3.0, 3.0,         # θ26..θ30   Υp2 row
    12.0, 10.0, -20.0, 2.0, 2.0,        # θ31..θ35   Υp row
    14.0, 8.0, 4.0,                     # θ36..θ38   Υc1 column
)
