"""Eq. (2): the turbine-torque approximation used to close eq. (3)."""

from __future__ import annotations


def turbine_torque(c, engine_speed, turbine_speed, propshaft_speed, propshaft_torque,
                   engine_torque):
    """Υt ≈ c1·Np + c2·Υp + c3·(Nf/Nt)·Υf (paper eq. 2), in the paper's normalized units.

    ``c`` = (c1, c2, c3).  Works on scalars or arrays (NumPy or JAX).
    """
    c1, c2, c3 = c[0], c[1], c[2]
    return c1 * propshaft_speed + c2 * propshaft_torque + c3 * (
        engine_speed / turbine_speed
    ) * engine_torque
