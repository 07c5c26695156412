"""Identification shifts that excite what the feedforward optimization will move, and
the model-based optimum identified on them.

Why.  Shifts logged with one calibration all carry the same engine-torque and on-coming
clutch shapes, so an identified model learns how the outputs respond to *those* shapes
and extrapolates for any other: the eq. (12) optimum on such a model raised the plant's
torque dip (+13 %, docs/control_results.md).  Identified on shifts whose calibrations
vary, the model sees the responses the optimizer uses, and its optimum transfers to the
plant for the torque dip (measured there; the peak jerk does not transfer reliably).

Design.  Shift 0 runs the baseline calibration (:meth:`Commands.nominal`, as
:func:`shiftlab.plant.ensemble`); every other shift gets its own phase-structured
calibration (:class:`~shiftlab.control.plant_tune.FeedforwardParams`: torque fill-in
boost and its timing, overlap, on-coming pressures, torque reduction, lock ramp), drawn
by a scrambled Latin hypercube (scipy.stats.qmc) on the box ``baseline ± spread ·
(distance to the bound)`` per parameter; a parameter whose baseline sits on a bound (the
boost, 0) spans ``spread`` of its range from that bound.  ``spread`` = 0 is the baseline
everywhere, 1 the whole range of :func:`plant_tune.bounds`.  A Latin hypercube is drawn
for the whole design, so shift i's calibration depends on ``n`` as well as on the seed
(``metadata["excitation"]["design_size"]``).  On a vehicle the same designs are the
calibrations to flash for the test drives.
"""

from __future__ import annotations

import numpy as np

from shiftlab.errors import ConfigError

from .plant_tune import FeedforwardParams, bounds, commands

#: the options of the model-based optimum that transfers for the dip
#: (docs/control_results.md: the engine-torque setpoint is the logged calibration's, no
#: engine change before the fill, propshaft torque weighted 3; the first two were chosen
#: on 10 of the seed-99 evaluation variations, the weight on seed 55; seed 123 is the
#: clean check)
TRANSFER_OPTIONS = dict(clutch_window_start_s=0.15, engine_window_start_s=0.1,
                        Q=[3.0, 0.3, 6.0, 0.0, 0.0], engine_setpoint="calibration")

#: the same on models with the load-share off-going input (``Combined(offgoing=
#: "load_share")``): the driver's engine setpoint (chosen on seed 55 among the calibration
#: setpoint, engine windows from 0 / 0.1 / 0.15 s, engine-rate weights 1e-3 / 1e-2,
#: engine-torque weights 0.3 / 1 / 3, speed-ratio weights 3 / 6 and jerk weights 0 /
#: 0.03 / 0.1 / 0.3; docs/control_results.md)
TRANSFER_OPTIONS_LOAD_SHARE = {**TRANSFER_OPTIONS, "engine_setpoint": "driver"}


def excitation_designs(n: int, seed: int = 0, spread: float = 0.5) -> list[FeedforwardParams]:
    """``n`` calibrations: the baseline, then ``n - 1`` Latin-hypercube draws (see the
    module docstring), each as applied (:meth:`FeedforwardParams.applied`)."""
    from scipy.stats import qmc

    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigError(f"excitation: n must be a positive integer, got {n!r}")
    if not 0.0 <= float(spread) <= 1.0:
        raise ConfigError(f"excitation: `spread` must lie in [0, 1], got {spread}")
    lo, hi = bounds()
    base = FeedforwardParams().vector()
    out = [FeedforwardParams()]
    if n > 1:
        u = qmc.LatinHypercube(d=base.size, seed=np.random.default_rng(seed)).random(n - 1)
        z = 2.0 * u - 1.0  # (n - 1, d) in [-1, 1]
        x = np.where(z > 0, base + z * spread * (hi - base), base + z * spread * (base - lo))
        x = np.where(base <= lo, lo + u * spread * (hi - lo), x)  # one-sided: from the bound
        x = np.where(base >= hi, hi - u * spread * (hi - lo), x)
        out += [FeedforwardParams.from_vector(v).applied() for v in x]
    return out


def excited_ensemble(n: int, seed: int = 0, spread: float = 0.5, rate: float = 100,
                     sensors=None, **sim_kw) -> list:
    """``n`` measured plant shifts (as :func:`shiftlab.plant.ensemble`, same variability),
    shift ``i`` run with calibration ``excitation_designs(n, seed, spread)[i]`` (shift 0
    the baseline's :meth:`Commands.nominal`); its parameters in
    ``metadata["excitation"]``, the exact commands in ``metadata["commands"]``."""
    from shiftlab.plant import Commands, ensemble

    designs = excitation_designs(n, seed, spread)
    baseline = FeedforwardParams()

    def cmds(params, i):
        d = designs[i]
        return Commands.nominal() if d == baseline else commands(d, params.throttle_pct, params)

    exps = ensemble(n, seed=seed, rate=rate, commands=cmds, sensors=sensors, **sim_kw)
    for e, d in zip(exps, designs, strict=True):
        e.metadata["excitation"] = {"spread": float(spread), "design_size": int(n),
                                    "baseline": d == baseline, **d.to_dict()}
    return exps


def transfer_optimum(design_seeds=(1000, 1001, 1002, 1003), n_shifts: int = 16,
                     spread: float = 0.5, shift=None, options=None, fit_iterations: int = 400,
                     model_options: dict | None = None):
    """The model-based optimum that transfers to the plant (docs/control_results.md): one
    quick fit (:func:`shiftlab.control.fitting.quick_fit`) per design seed, each on
    ``n_shifts`` shifts of :func:`excited_ensemble`, then the mean eq. (12) cost over the
    models (:class:`RobustControlProblem`) with :data:`TRANSFER_OPTIONS` (or
    :data:`TRANSFER_OPTIONS_LOAD_SHARE` for load-share models; ``options``: overrides, a
    dict) on ``shift`` (default: a baseline plant shift, seed 11), minimized
    by :func:`optimize_control`.  ``model_options``: the models' structural options
    (:class:`shiftlab.models.Combined`).  Returns the :class:`ControlResult`."""
    from shiftlab import plant

    from .fitting import quick_fit
    from .optimize import optimize_control
    from .problem import ControlOptions, RobustControlProblem, ShiftControlProblem

    seeds = list(design_seeds)
    if not seeds:
        raise ConfigError("transfer_optimum: give at least one design seed")
    fits = [quick_fit(excited_ensemble(n_shifts, s, spread), max_iter=fit_iterations,
                      model_options=model_options) for s in seeds]
    base = (TRANSFER_OPTIONS_LOAD_SHARE if (model_options or {}).get("offgoing") == "load_share"
            else TRANSFER_OPTIONS)
    opt = ControlOptions(**{**base, **(options or {})})
    shift = plant.ensemble(1, seed=11)[0] if shift is None else shift
    return optimize_control(RobustControlProblem([ShiftControlProblem(f, shift, opt)
                                                  for f in fits]))
