"""Eqs. (3) & (4) together: 6 states, 3 inputs, θ1–θ38."""

from __future__ import annotations

import numpy as np

from shiftlab._jax import jnp
from shiftlab.models.base import Model
from shiftlab.models.torque_converter import NOMINAL_TC, torque_converter_rhs
from shiftlab.models.transmission import NOMINAL_TR, transmission_rhs

#: how the off-going clutch input enters eq. (4) (see :class:`Combined`)
OFFGOING_INPUTS = ("capacity", "load_share")


def offgoing_load_share(yf, yc0, yc1, return_spring=0.0):
    """The off-going clutch's transmitted torque under the load-share rule [T/T_scale]:
    min(c(Ῡc0), max(Ῡf − c(Ῡc1), 0)), c(x) = max(x − ``return_spring``, 0) the torque a
    clutch at pressure-torque x can carry above its return spring (see :class:`Combined`)."""
    def c(x):
        return jnp.maximum(x - return_spring, 0.0)

    return jnp.minimum(c(yc0), jnp.maximum(yf - c(yc1), 0.0))


def combined_options(offgoing: str = "capacity", return_spring_bar: float = 1.0,
                     scales=None) -> dict:
    """:class:`Combined`'s options from physical units: ``return_spring_bar`` [bar] (the
    plant's p_rs ≈ 1 bar; used by ``load_share`` only) through ``scales``'s clutch gain and
    torque scale (:class:`shiftlab.data.Scales`, default 45 N·m/bar, 500 N·m)."""
    if offgoing != "load_share":
        return {"offgoing": offgoing, "return_spring": 0.0}
    if scales is None:
        from shiftlab.data import Scales

        scales = Scales()
    return {"offgoing": offgoing, "return_spring": float(return_spring_bar)
            * scales.clutch_gain_Nm_per_bar / scales.torque_Nm}


class Combined(Model):
    """States (N̄f, N̄t, N̄p, Ῡp1, Ῡp2, Ῡp) in the paper's order; inputs (Ῡf, Ῡc0, Ῡc1).

    The converter's inputs Υp and Np are the transmission's states.

    ``offgoing``: what eq. (4)'s off-going clutch column acts on.

    * ``"capacity"`` (the paper's eq. 4 as printed): the input itself, the measured
      clutch pressure times the clutch gain, i.e. the clutch's torque *capacity*.
    * ``"load_share"``: the torque the off-going clutch *transmits*,
      min(c(Ῡc0), max(Ῡf − c(Ῡc1), 0)) with c(x) = max(x − ``return_spring``, 0) (a
      clutch carries torque only above its return-spring pressure; ``return_spring`` =
      p_rs·gain/T_scale, normalized; None: 1 bar at the default 45 N·m/bar and 500 N·m,
      as :func:`combined_options`).  While it is locked (before and through the torque
      phase) a clutch carries the load, not its capacity: the turbine torque, taken here
      as the engine torque (converter near coupling, inertia neglected), less what the
      on-coming clutch already carries; it lets go (transmits at most its capacity) when
      the on-coming takes over or its pressure is released.  This puts the
      torque-phase-end kink of the propshaft torque into the model (docs/
      identification_results.md).  Eq. (4)'s on-coming column keeps Ῡc1 as given (its
      return spring there made the control transfer worse, measured), and the model
      stays linear in θ, so the equation-error start holds with the mapped input.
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

    def __init__(self, offgoing: str = "capacity", return_spring: float | None = None):
        from shiftlab.errors import ModelError

        if return_spring is None:  # 1 bar at the default scales, as combined_options
            return_spring = combined_options(offgoing)["return_spring"]
        if offgoing not in OFFGOING_INPUTS:
            raise ModelError(f"Combined: `offgoing` must be one of {', '.join(OFFGOING_INPUTS)},"
                             f" got {offgoing!r}")
        ok = (not isinstance(return_spring, bool)
              and isinstance(return_spring, (int, float, np.number)))
        if not (ok and np.isfinite(return_spring) and return_spring >= 0):
            raise ModelError(f"Combined: `return_spring` must be >= 0, got {return_spring!r}")
        self.offgoing = offgoing
        # used by the load share only: the capacity model is one structure whatever it says
        self.return_spring = float(return_spring) if offgoing == "load_share" else 0.0

    def _static_key(self):
        return (self.offgoing, self.return_spring)

    def clutch_inputs(self, yf, yc0, yc1):
        """(off-going, on-coming) clutch torques as eq. (4) takes them (``offgoing``)."""
        if self.offgoing == "load_share":
            return offgoing_load_share(yf, yc0, yc1, self.return_spring), yc1
        return yc0, yc1

    def options(self) -> dict:
        """The structural options (result.json ``model_options``)."""
        return {"offgoing": self.offgoing, "return_spring": self.return_spring}

    def __repr__(self) -> str:
        return f"Combined(offgoing={self.offgoing!r}, return_spring={self.return_spring:g})"

    def rhs(self, q, theta, u):
        nf, nt, np_, yp1, yp2, yp = jnp.unstack(q)
        yf, yc0, yc1 = jnp.unstack(u)
        yc0, yc1 = self.clutch_inputs(yf, yc0, yc1)
        th = jnp.unstack(theta)  # split: its transpose is one concatenate, not 38 pads
        dnf, dnt = torque_converter_rhs(nf, nt, np_, yp, yf, th[:18])
        tr = transmission_rhs(np_, yp1, yp2, yp, yf, yc0, yc1, th[18:])
        return jnp.stack([dnf, dnt, *tr])

    def nominal_theta(self) -> np.ndarray:
        return np.array(NOMINAL_TC + NOMINAL_TR, dtype=float)

