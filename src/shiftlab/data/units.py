"""Unit conversion to the canonical units of the file format.

Canonical units: speeds ``rpm``, torques ``N*m``, pressures ``bar``, time ``s``,
vehicle speed ``km/h``, gear ``-``.  Unit strings are matched case-insensitively, with
spaces removed and ``·``/``.`` read as ``*`` (``Nm``, ``N.m``, ``N·m`` are all ``N*m``).

``%`` is a torque in percent of a reference torque (ECU style): ``convert`` needs the
``reference`` torque [N*m] for it.
"""

from __future__ import annotations

import math

import numpy as np

from shiftlab.errors import DataError, suggest

#: dimension -> canonical unit
CANONICAL_UNITS: dict[str, str] = {
    "speed": "rpm",
    "torque": "N*m",
    "pressure": "bar",
    "time": "s",
    "velocity": "km/h",
    "dimensionless": "-",
}

_RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
_NM_PER_LBF_FT = 1.3558179483314004  # 1 lbf*ft in N*m (exact by definition of lbf, ft)
_BAR_PER_PSI = 0.0689475729316836

# normalized unit key -> (dimension, factor to the canonical unit)
_UNITS: dict[str, tuple[str, float]] = {
    # speeds
    "rpm": ("speed", 1.0),
    "1/min": ("speed", 1.0),
    "min^-1": ("speed", 1.0),
    "min-1": ("speed", 1.0),
    "rev/min": ("speed", 1.0),
    "r/min": ("speed", 1.0),
    "u/min": ("speed", 1.0),
    "rad/s": ("speed", _RPM_PER_RAD_S),
    "rad/sec": ("speed", _RPM_PER_RAD_S),
    "rev/s": ("speed", 60.0),
    "rps": ("speed", 60.0),
    "1/s": ("speed", 60.0),
    # torques
    "n*m": ("torque", 1.0),
    "nm": ("torque", 1.0),
    "n-m": ("torque", 1.0),
    "kn*m": ("torque", 1000.0),
    "knm": ("torque", 1000.0),
    "lbf*ft": ("torque", _NM_PER_LBF_FT),
    "ft*lbf": ("torque", _NM_PER_LBF_FT),
    "lb*ft": ("torque", _NM_PER_LBF_FT),
    "ft*lb": ("torque", _NM_PER_LBF_FT),
    "lbf-ft": ("torque", _NM_PER_LBF_FT),
    "lb-ft": ("torque", _NM_PER_LBF_FT),
    "ft-lb": ("torque", _NM_PER_LBF_FT),
    "%": ("torque", math.nan),  # needs a reference torque
    # pressures
    "bar": ("pressure", 1.0),
    "mbar": ("pressure", 1e-3),
    "pa": ("pressure", 1e-5),
    "kpa": ("pressure", 1e-2),
    "mpa": ("pressure", 10.0),
    "psi": ("pressure", _BAR_PER_PSI),
    # time
    "s": ("time", 1.0),
    "sec": ("time", 1.0),
    "ms": ("time", 1e-3),
    "us": ("time", 1e-6),
    "µs": ("time", 1e-6),
    # vehicle speed
    "km/h": ("velocity", 1.0),
    "kph": ("velocity", 1.0),
    "m/s": ("velocity", 3.6),
    "mph": ("velocity", 1.609344),
    # dimensionless
    "-": ("dimensionless", 1.0),
    "": ("dimensionless", 1.0),
    "1": ("dimensionless", 1.0),
}


def normalize_unit(unit: str) -> str:
    """Lookup key of a unit string: lower case, no spaces, ``·``/``.`` -> ``*``."""
    u = str(unit).strip().lower().replace(" ", "").replace("·", "*").replace("⋅", "*")
    u = u.replace("[", "").replace("]", "")
    if u not in _UNITS:
        u = u.replace(".", "*")
    return u


def unit_info(unit: str) -> tuple[str, float]:
    """(dimension, factor to the canonical unit) of ``unit``; DataError if unknown."""
    key = normalize_unit(unit)
    if key not in _UNITS:
        raise DataError(
            f"unknown unit `{unit}`{suggest(key, _UNITS)}; known units: "
            + ", ".join(sorted(k for k in _UNITS if k))
        )
    return _UNITS[key]


def dimension(unit: str) -> str:
    """Physical dimension of ``unit``: speed, torque, pressure, time, velocity, ..."""
    return unit_info(unit)[0]


def canonical_unit(unit: str) -> str:
    """The canonical unit of ``unit``'s dimension (e.g. ``rad/s`` -> ``rpm``)."""
    return CANONICAL_UNITS[dimension(unit)]


def known_units() -> list[str]:
    """The unit strings :func:`convert` understands (normalized spelling)."""
    return sorted(k for k in _UNITS if k)


def is_known(unit: str) -> bool:
    return normalize_unit(unit) in _UNITS


def convert(values, from_unit: str, to_unit: str, reference: float | None = None) -> np.ndarray:
    """Convert ``values`` from ``from_unit`` to ``to_unit`` (float64 array).

    ``reference`` is the reference torque [N*m] of a ``%`` torque; it is required when
    either unit is ``%``.  Converting between different dimensions raises DataError.
    """
    x = np.asarray(values, dtype=float)
    dim_a, fa = unit_info(from_unit)
    dim_b, fb = unit_info(to_unit)
    if dim_a != dim_b:
        raise DataError(
            f"cannot convert `{from_unit}` ({dim_a}) to `{to_unit}` ({dim_b}); "
            "check the channel's unit"
        )
    if math.isnan(fa) or math.isnan(fb):
        if reference is None or not np.isfinite(reference) or reference <= 0:
            raise DataError(
                f"converting `{from_unit}` to `{to_unit}` needs the reference torque: pass "
                "`reference=` (the ECU's reference torque in N*m, e.g. the engine's maximum)"
            )
        if math.isnan(fa):
            fa = float(reference) / 100.0
        if math.isnan(fb):
            fb = float(reference) / 100.0
    if fa == fb:
        return x.copy()
    return x * (fa / fb)


def to_canonical(values, unit: str, reference: float | None = None) -> tuple[np.ndarray, str]:
    """(values in the canonical unit of ``unit``'s dimension, that canonical unit)."""
    cu = canonical_unit(unit)
    return convert(values, unit, cu, reference=reference), cu
