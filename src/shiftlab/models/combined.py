"""Eqs. (3) & (4) together: 6 states, 3 inputs, θ1–θ38."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from shiftlab.models.base import Model
from shiftlab.models.torque_converter import NOMINAL_TC, torque_converter_rhs
from shiftlab.models.transmission import NOMINAL_TR, transmission_rhs


class Combined(Model):
    """States (N̄f, N̄t, N̄p, Ῡp1, Ῡp2, Ῡp) in the paper's order; inputs (Ῡf, Ῡc0, Ῡc1).

    The converter's inputs Υp and Np are the transmission's states.
    """

    name = "combined"
    state_names = ("engine_speed", "turbine_speed", "propshaft_speed",
                   "propshaft_torque_1", "propshaft_torque_2", "propshaft_torque")
    input_names = ("engine_torque", "offgoing_clutch", "oncoming_clutch")
    param_names = tuple(f"theta{i}" for i in range(1, 39))
    state_units = ("1 (N/N_scale)",) * 3 + ("1 (T/T_scale)",) * 3
    input_units = ("1 (T/T_scale)",) * 3
    # ∂f/∂q is block-triangular: converter (Nf, Nt) | speed Np | torque states (eq. 4)
    stability_blocks = (("engine_speed", "turbine_speed"), ("propshaft_speed",),
                        ("propshaft_torque_1", "propshaft_torque_2", "propshaft_torque"))
    # the converter's Υp, Np are model states here, not measurements: an unstable
    # converter mode is no longer held by measured inputs (see IdentificationProblem)
    stability_default = "all"

    def rhs(self, q, theta, u):
        nf, nt, np_, yp1, yp2, yp = jnp.unstack(q)
        yf, yc0, yc1 = jnp.unstack(u)
        th = jnp.unstack(theta)  # split: its transpose is one concatenate, not 38 pads
        dnf, dnt = torque_converter_rhs(nf, nt, np_, yp, yf, th[:18])
        tr = transmission_rhs(np_, yp1, yp2, yp, yf, yc0, yc1, th[18:])
        return jnp.stack([dnf, dnt, *tr])

    def nominal_theta(self) -> np.ndarray:
        return np.array(NOMINAL_TC + NOMINAL_TR, dtype=float)

