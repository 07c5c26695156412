"""Divergence: 100 random starts (each θ ±50 % around the equation-error θ0) on a small
TorqueConverter problem of plant data never crash, never return NaN, and always return
the best valid point found with an honest status.

The problem is built and compiled once; every start runs one of the four optimizers
(cycled) for a few iterations on the same compiled cost.  Checked per start:

* no exception; the returned x, cost and gradient are finite, unless the status is
  ``invalid_start`` (then the start itself simulates outside the valid region, which
  is what the status says);
* the returned point is never worse than the start, and its cost is what the cost
  function gives there (no stale or invented value);
* ``max_iter`` is reported when the iteration limit stopped it; a message is given,
  and it says when trial points left the valid region.
"""

from __future__ import annotations

import numpy as np
import pytest

from shiftlab.identify.optimizers import LBFGSB, GaussNewton, NonlinearCG, Status, SteepestDescent

N_STARTS = 100
MAX_ITER = 10


@pytest.fixture(scope="module")
def variables():
    from shiftlab.identify.fit import Variables, start_point
    from shiftlab.identify.problem import IdentificationProblem
    from shiftlab.models import TorqueConverter
    from shiftlab.plant import ensemble

    prob = IdentificationProblem(TorqueConverter(), ensemble(1, seed=5))
    th0, _ = start_point(prob)
    q0 = prob.initial_states(th0)
    v = Variables(prob, th0, q0, prob.cost(theta_ref=th0))
    v.fun_grad(v.pack(th0, q0))  # compile once
    return v, th0, q0


def test_random_starts_never_nan_never_crash(variables):
    v, th0, q0 = variables
    rng = np.random.default_rng(2026)
    classes = [GaussNewton, LBFGSB, NonlinearCG, SteepestDescent]
    seen = {s: 0 for s in Status}
    invalid_msgs = 0
    for i in range(N_STARTS):
        th = th0 * (1 + rng.uniform(-0.5, 0.5, th0.size))
        z0 = v.pack(th, q0)
        opt = classes[i % len(classes)](max_iter=MAX_ITER)
        res = opt.minimize(v.fun, v.fun_grad, z0, bounds=v.bounds(), residuals=v.residuals)
        seen[res.status] += 1
        assert isinstance(res.status, Status) and res.message
        f0 = v.fun(z0)
        if res.status is Status.INVALID_START:
            assert not np.isfinite(f0), f"start {i}: finite start reported invalid"
            continue
        assert np.all(np.isfinite(res.x)), f"start {i} ({opt.name}): x not finite"
        assert np.isfinite(res.fun) and np.all(np.isfinite(res.jac)), f"start {i}"
        assert res.fun <= f0 * (1 + 1e-12), f"start {i} ({opt.name}): worse than start"
        np.testing.assert_allclose(v.fun(res.x), res.fun, rtol=1e-9,
                                   err_msg=f"start {i} ({opt.name}): cost is not x's")
        assert res.nit <= MAX_ITER
        if res.nit == MAX_ITER and res.status is not Status.CONVERGED:
            assert res.status is Status.MAX_ITER, (i, opt.name, res.status, res.message)
        if "valid region" in res.message:
            invalid_msgs += 1
        th_out, _ = v.unpack(res.x)
        assert np.all(np.isfinite(th_out))
    assert sum(seen.values()) == N_STARTS
    print({s.value: n for s, n in seen.items() if n}, "invalid-region notes:", invalid_msgs)


def test_fit_end_to_end_from_perturbed_and_invalid_starts():
    """Through fit() / identify_experiments: a perturbed start gives a finite θ and
    metrics with an honest max_iter status; a start that simulates outside the valid
    region is an error that says so (nothing is returned or saved with J = inf)."""
    import warnings

    from shiftlab.errors import SimulationError
    from shiftlab.identify.api import identify_experiments
    from shiftlab.identify.fit import start_point
    from shiftlab.identify.options import IdentifyOptions
    from shiftlab.identify.problem import IdentificationProblem
    from shiftlab.models import TorqueConverter
    from shiftlab.plant import ensemble

    exps = ensemble(1, seed=5)
    th0, _ = start_point(IdentificationProblem(TorqueConverter(), exps))
    opts = IdentifyOptions(max_iter=2, covariance=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = identify_experiments(exps, options=opts, theta0=th0 * 1.4)
    th = np.array([r.theta[k] for k in r.param_names])
    assert np.all(np.isfinite(th)) and np.isfinite(r.cost) and r.cost <= r.cost_start
    assert r.status == "max_iter" and "iteration limit" in r.message
    assert all(np.isfinite(v) for d in r.fit["train"].values() for v in d.values())
    with pytest.raises(SimulationError, match="outside the model's valid region"):
        identify_experiments(exps, options=opts, theta0=th0 * -50.0)


def test_a_failed_gain_calibration_is_an_invalid_point_not_nan():
    """nuisance_fit="pre_window": where a shift's pre-command window diverges at θ its
    calibrated gain is NaN; the cost there is +inf for every objective (it was NaN for
    the line-search optimizers' one, and a fit started next to it reported a NaN start
    cost)."""
    import warnings

    from shiftlab import plant
    from shiftlab.identify import IdentificationProblem
    from shiftlab.identify.fit import Variables
    from shiftlab.models import Combined

    m = Combined()
    prob = IdentificationProblem(m, plant.ensemble(3, seed=0), nuisance_fit="pre_window")
    th = m.nominal_theta().copy()
    th[20] = -5.0  # θ21: the torque path diverges before the command
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        q0 = prob.initial_states(th)
        v = Variables(prob, th, q0, prob.cost())
        z = v.pack(th, q0)
        assert np.isnan(v.unpack(z)[1][:, prob.gain_idx]).any()  # the calibration failed
        assert v.fun(z) == np.inf and v.residual_fun(z) == np.inf
        J, g = v.fun_grad(z)
        assert J == np.inf and g.shape == z.shape
