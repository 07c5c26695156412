"""Eq. (3): first-order quadratic torque-converter model with 18 parameters θ1–θ18."""

from __future__ import annotations

import numpy as np

from shiftlab._jax import jnp
from shiftlab.models.base import TURBINE_SPEED_EPS, Model


def _safe_ratio(nf, nt):
    """N_f/N_t with N_t clipped at ε (the simulation is flagged invalid there anyway)."""
    return nf / jnp.where(nt > TURBINE_SPEED_EPS, nt, TURBINE_SPEED_EPS)


def torque_converter_rhs(nf, nt, np_, yp, yf, th):
    """(dN_f/dt, dN_t/dt) of eq. (3); ``th`` holds θ1..θ18 at th[0]..th[17]."""
    r = _safe_ratio(nf, nt)
    dnf = ((th[0] + th[2] * nf + th[3] * nt) * nf + (th[1] + th[4] * nt) * nt
           + th[5] * np_ + th[6] * yp + (th[7] * r + th[8]) * yf)
    dnt = ((th[9] + th[11] * nf + th[12] * nt) * nf + (th[10] + th[13] * nt) * nt
           + th[14] * np_ + th[15] * yp + (th[16] * r + th[17]) * yf)
    return dnf, dnt


class TorqueConverter(Model):
    """Eq. (3).  States (N̄f, N̄t); inputs (Ῡf, Ῡp, N̄p): φ = (Ῡf, Ῡp), ψ = N̄p.

    Speeds are normalized by the engine-speed scale, torques by the propshaft-torque
    scale; time is in seconds, so θ has units of 1/s (per normalized unit).
    """

    name = "torque-converter"
    state_names = ("engine_speed", "turbine_speed")
    input_names = ("engine_torque", "propshaft_torque", "propshaft_speed")
    param_names = tuple(f"theta{i}" for i in range(1, 19))
    state_units = ("1 (N/N_scale)", "1 (N/N_scale)")
    input_units = ("1 (T/T_scale)", "1 (T/T_scale)", "1 (N/N_scale)")
    stability_blocks = (("engine_speed", "turbine_speed"),)

    def rhs(self, q, theta, u):
        nf, nt = jnp.unstack(q)
        yf, yp, np_ = jnp.unstack(u)
        dnf, dnt = torque_converter_rhs(nf, nt, np_, yp, yf, jnp.unstack(theta))
        return jnp.stack([dnf, dnt])

    def nominal_theta(self) -> np.ndarray:
        return np.array(NOMINAL_TC, dtype=float)


# A stable, shift-like operating point in normalized units (N ~ 0.3-0.45, Υ ~ 0.2-0.8):
# engine inertia driven by engine torque against an impeller load ~ (Nf - Nt), turbine
# driven by the coupling and loaded by the propshaft.  Eigenvalues ≈ -4, -25 1/s.
NOMINAL_TC = (
    -4.0, 2.0, -3.0, 2.0, 1.0,        # θ1..θ5   engine row, linear + quadratic
    0.5, -0.5, 0.2, 1.5,              # θ6..θ9   engine row, inputs
    30.0, -20.0, 4.0, -6.0, -4.0,     # θ10..θ14 turbine row
    -5.0, -4.0, 0.3, 0.5,             # θ15..θ18 turbine row, inputs
)
