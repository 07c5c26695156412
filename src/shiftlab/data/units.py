"""Unit conversion to the canonical units of the file format.

Canonical units: speeds ``rpm``, torques ``N*m``, pressures ``bar``, time ``s``,
vehicle speed ``km/h``, gear ``-``.  Unit strings are matched case-insensitively, with
spaces removed and ``·``/``.`` read as ``*`` (``Nm``, ``N.m``, ``N·m`` are all ``N*m``).

``%`` is a torque in percent of a reference torque (ECU style): ``convert`` needs the
``reference`` torque [N*m] for it.

An unknown unit gets the closest known one as a hint (:func:`suggest_unit`), with its
scale said: ``hPa`` must not be fixed by declaring ``Pa`` (100x too small).
"""

from __future__ import annotations

import math

import numpy as np

from shiftlab.errors import DataError, closest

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
    "hpa": ("pressure", 1e-3),  # = mbar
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


def _spelled(unit: str) -> str:
    """``unit`` without spaces and brackets, ``·``/``⋅`` as ``*``, case kept."""
    u = str(unit).strip().replace(" ", "").replace("·", "*").replace("⋅", "*")
    return u.replace("[", "").replace("]", "")


def normalize_unit(unit: str) -> str:
    """Lookup key of a unit string: lower case, no spaces, ``·``/``.`` -> ``*``."""
    u = _spelled(unit).lower()
    if u not in _UNITS:
        u = u.replace(".", "*")
    return u


#: SI prefixes as written (``m`` milli, ``M`` mega) -> factor
_PREFIXES = {"da": 10.0, "h": 1e2, "k": 1e3, "K": 1e3, "M": 1e6, "G": 1e9, "d": 0.1,
             "c": 1e-2, "m": 1e-3, "u": 1e-6, "µ": 1e-6}


def _prefix_factor(unit: str, known: str) -> tuple[str, float] | None:
    """(prefix, factor) when ``unit`` is the known unit key ``known`` with an SI prefix put
    before it or before one of its factors (``hPa`` = h * ``pa``, ``N*mm`` = ``n*m``
    with m on the metre), else None."""
    key = normalize_unit(unit)
    spelled = _spelled(unit)
    if spelled.lower() != key:
        spelled = spelled.replace(".", "*")
    if spelled.lower() != key:  # lower() changed the length: positions do not align
        spelled = key
    for i in range(len(key)):
        if i and key[i - 1] not in "*/-":
            continue
        for p, f in _PREFIXES.items():
            if spelled.startswith(p, i) and key[:i] + key[i + len(p):] == known:
                return p, f
    return None


#: the usual spelling of the units messages name (a subset of the known ones)
SPELLED_UNITS = ("rpm", "rad/s", "1/min", "rev/s", "N*m", "kN*m", "lbf*ft", "%", "bar",
                 "hPa", "mbar", "kPa", "MPa", "Pa", "psi", "s", "ms", "us", "km/h", "m/s",
                 "mph")


def unit_with_factor(dimension: str, factor: float) -> str | None:
    """The usual spelling of the known ``dimension`` unit that is ``factor`` times the
    canonical one (``("pressure", 10)`` -> ``MPa``), or None."""
    for u in SPELLED_UNITS:
        d, f = _UNITS[normalize_unit(u)]
        if d == dimension and math.isclose(f, factor, rel_tol=1e-9):
            return u
    return None


def suggest_unit(unit: str) -> str:
    """' (...)' hint for an unknown ``unit``: the closest known unit with its scale, or
    (when ``unit`` is a known unit with a prefix added) that it is *not* that unit; ''
    when nothing is close.  A hint never offers a unit of another scale unsaid."""
    key = normalize_unit(unit)
    m = None if key in _UNITS else closest(key, known_units())
    if m is None:
        return ""
    dim, f = _UNITS[m]
    pf = _prefix_factor(unit, m)
    if pf is not None:
        p, k = pf
        off = f"{k:g}x too small" if k > 1 else f"{1 / k:g}x too large"
        return (f" (not `{m}`: `{unit}` is `{m}` with the prefix `{p}`, {k:g} x `{m}`, so "
                f"declaring `{m}` would read the values {off}; convert the channel to a "
                "unit shiftlab knows)")
    canon = CANONICAL_UNITS[dim]
    if math.isnan(f):
        scale = "a torque in % of the reference torque"
    elif normalize_unit(canon) == m:
        scale = "the canonical unit"
    else:
        scale = f"1 {m} = {f:.6g} {canon}"
    return f" (did you mean `{m}`, {scale}? only if the values are at that scale)"


def unit_info(unit: str) -> tuple[str, float]:
    """(dimension, factor to the canonical unit) of ``unit``; DataError if unknown."""
    key = normalize_unit(unit)
    if key not in _UNITS:
        raise DataError(
            f"unknown unit `{unit}`{suggest_unit(unit)}; known units: "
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


def same_unit(a: str, b: str) -> bool:
    """Whether units ``a`` and ``b`` are one unit (rpm and 1/min are); one shiftlab does
    not know is the same only as spelled, and two of other dimensions never are."""
    if not (is_known(a) and is_known(b)):
        return str(a).strip() == str(b).strip()
    try:
        return abs(float(convert(1.0, a, b, reference=1.0)) - 1.0) < 1e-12
    except DataError:
        return False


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
                f"converting `{from_unit}` to `{to_unit}` needs the reference torque (the "
                "ECU's reference torque in N*m, e.g. the engine's maximum): set `[data] "
                "reference_torque_Nm` in the --config TOML (Python: reference=)"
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
