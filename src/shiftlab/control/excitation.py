"""Identification shifts that excite what the feedforward optimization will move.

Why.  Shifts logged with one calibration all carry the same engine-torque and on-coming
clutch shapes, so an identified model learns how the outputs respond to *those* shapes
and extrapolates for any other: the eq. (12) optimum on such a model raised the plant's
torque dip (+13 %, docs/control_results.md).  Identified on shifts whose calibrations
vary, the model sees the responses the optimizer uses, and its optimum transfers to the
plant for the torque dip (measured there; the peak jerk does not transfer reliably).

Design.  Shift 0 keeps the baseline calibration; every other shift gets its own
phase-structured calibration (:class:`~shiftlab.control.plant_tune.FeedforwardParams`:
torque fill-in boost and its timing, overlap, on-coming pressures, torque reduction,
lock ramp), drawn by a scrambled Latin hypercube (scipy.stats.qmc) on the box
``baseline ± spread · (distance to the bound)`` per parameter.  ``spread`` = 0 is the
baseline everywhere, 1 the whole range of :func:`plant_tune.bounds`.  On a vehicle the
same designs are the calibrations to flash for the test drives.
"""

from __future__ import annotations

import numpy as np

from shiftlab.errors import ConfigError

from .plant_tune import FeedforwardParams, bounds, commands


def excitation_designs(n: int, seed: int = 0, spread: float = 0.5) -> list[FeedforwardParams]:
    """``n`` calibrations: the baseline, then ``n - 1`` Latin-hypercube draws (see module)."""
    from scipy.stats import qmc

    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigError(f"excitation: n must be a positive integer, got {n!r}")
    if not 0.0 <= spread <= 1.0:
        raise ConfigError(f"excitation: `spread` must lie in [0, 1], got {spread}")
    lo, hi = bounds()
    base = FeedforwardParams().vector()
    out = [FeedforwardParams()]
    if n > 1:
        z = 2.0 * qmc.LatinHypercube(d=base.size, seed=np.random.default_rng(seed)).random(
            n - 1) - 1.0  # (n-1, d) in [-1, 1]
        x = np.where(z > 0, base + z * spread * (hi - base), base + z * spread * (base - lo))
        out += [FeedforwardParams.from_vector(v) for v in x]
    return out


def excited_ensemble(n: int, seed: int = 0, spread: float = 0.5, rate: float = 100,
                     sensors=None, **sim_kw) -> list:
    """``n`` measured plant shifts (as :func:`shiftlab.plant.ensemble`, same variability),
    shift ``i`` run with calibration ``excitation_designs(n, seed, spread)[i]`` (its
    parameters in ``metadata["excitation"]``; the exact commands in
    ``metadata["commands"]``)."""
    from shiftlab.plant import ensemble

    designs = excitation_designs(n, seed, spread)

    def cmds(params, i):
        return commands(designs[i], params.throttle_pct, params)

    exps = ensemble(n, seed=seed, rate=rate, commands=cmds, sensors=sensors, **sim_kw)
    for e, d in zip(exps, designs, strict=True):
        e.metadata["excitation"] = {"spread": float(spread), **d.to_dict()}
    return exps
