"""Stability-constrained identification: Routh-Hurwitz conditions, penalty, fits."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from shiftlab.errors import ConfigError
from shiftlab.identify import IdentificationProblem, fit
from shiftlab.identify.optimizers import GaussNewton
from shiftlab.identify.options import IdentifyOptions
from shiftlab.identify.stability import (
    StabilityPenalty,
    char_poly,
    hurwitz_conditions,
    linear_blocks,
    model_blocks,
)
from shiftlab.models import Combined, TorqueConverter, Transmission
from test_identify import model_experiments


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_hurwitz_conditions_agree_with_eigenvalues(n):
    rng = np.random.default_rng(n)
    wrong = 0
    for _ in range(400):
        A = 2.0 * rng.standard_normal((n, n))
        stable = bool(np.all(np.linalg.eigvals(A).real < 0))
        cond = bool(np.all(np.asarray(hurwitz_conditions(jnp.asarray(A))) > 0))
        wrong += stable != cond
    assert wrong == 0


def test_char_poly_matches_numpy():
    A = np.random.default_rng(0).standard_normal((4, 4))
    np.testing.assert_allclose(np.asarray(char_poly(jnp.asarray(A))), np.poly(A)[1:],
                               rtol=1e-12, atol=1e-12)


def _points(model, n=5, seed=0):
    rng = np.random.default_rng(seed)
    q = 0.3 + 0.4 * rng.random((n, model.n_states))
    u = 0.3 + 0.4 * rng.random((n, model.n_inputs))
    return q, u


def test_blocks_of_the_built_in_models():
    m = Combined()
    assert model_blocks(m) == [[0, 1], [2], [3, 4, 5]]
    q, u = _points(m)
    assert linear_blocks(m, q, u) == [[2], [3, 4, 5]]  # eq. 4 linear, eq. 3 not
    tc = TorqueConverter()
    assert linear_blocks(tc, *_points(tc)) == []


def test_block_spectra_are_the_full_jacobians():
    """Combined's ∂f/∂q is block-triangular: the blocks' eigenvalues are all of them."""
    import jax

    m = Combined()
    th = m.nominal_theta()
    q, u = _points(m, 3)
    for k in range(3):
        A = np.asarray(jax.jacfwd(m.rhs)(jnp.asarray(q[k]), jnp.asarray(th),
                                         jnp.asarray(u[k])))
        full = np.sort_complex(np.linalg.eigvals(A))
        parts = np.sort_complex(np.concatenate(
            [np.linalg.eigvals(A[np.ix_(b, b)]) for b in model_blocks(m)]))
        np.testing.assert_allclose(full, parts, atol=1e-9)


def test_penalty_zero_when_stable_and_gradient_matches_fd():
    m = Transmission()
    th = m.nominal_theta()
    q, u = _points(m)
    pen = StabilityPenalty(m, q, u, weight=1.0)
    assert pen.value(th) == 0.0
    assert max(pen.max_real_eigs(th)) < 0
    bad = th.copy()
    bad[2] = 40.0  # θ21: Υp1 feeds itself -> unstable torque path
    assert pen.value(bad) > 0 and pen.max_real_eigs(bad)[1] > 0
    J, g = pen.value_and_grad(bad)
    rng = np.random.default_rng(3)
    for _ in range(3):
        d = rng.standard_normal(th.size)
        eps = 1e-6
        fd = (pen.value(bad + eps * d) - pen.value(bad - eps * d)) / (2 * eps)
        assert abs(fd - g @ d) <= 1e-6 * max(1.0, abs(fd))


def test_margin_moves_the_bound():
    m = Transmission()
    th = m.nominal_theta()  # slowest mode: the speed row, θ19 = -0.05 1/s
    q, u = _points(m)
    assert StabilityPenalty(m, q, u, margin=0.0).value(th) == 0.0
    assert StabilityPenalty(m, q, u, margin=0.1).value(th) > 0.0


def test_fit_from_unstable_start_ends_stable_and_fits():
    """Transmission data at its stable nominal θ; start with the torque path unstable."""
    m = Transmission()
    th = m.nominal_theta()
    exps, q0 = model_experiments(m, th, E=2)
    start = th.copy()
    start[2] = 2.0  # θ21: Υp1 feeds itself, a mode at +2.6 1/s
    # the synthetic shifts start their hidden torques off quasi-steady: estimate them
    prob = IdentificationProblem(m, exps, stability="linear", estimate_q0="unmeasured")
    pen = prob.stability_penalty()
    assert pen.value(start) > 0 and pen.max_real_eigs(start)[1] > 2.0
    r = fit(prob, theta0=start, optimizer=GaussNewton(max_iter=60), covariance=False)
    eigs = [b["max_real_eig_1_s"] for b in r.stability["blocks"]]
    assert max(eigs) < 0.1, r.stability
    assert r.stability["constrained"] == [["propshaft_speed"],
                                          ["propshaft_torque_1", "propshaft_torque_2",
                                           "propshaft_torque"]]
    assert min(f["propshaft_torque"] for f in r.fit["train"].values()) > 99.0
    assert r.to_dict()["stability"]["blocks"][1]["max_real_eig_1_s"] < 0.1  # in result.json


def test_stability_options_and_defaults():
    m = Combined()
    exps, _ = model_experiments(m, m.nominal_theta(), E=1)
    assert IdentificationProblem(m, exps).stability_mode == "all"
    tc = TorqueConverter()
    e_tc, _ = model_experiments(tc, tc.nominal_theta(), E=1)
    p = IdentificationProblem(tc, e_tc)
    assert p.stability_mode == "linear" and p.stability_penalty() is None
    assert IdentificationProblem(m, exps, stability=False).stability_penalty() is None
    assert IdentificationProblem(m, exps, stability=True).stability_mode == "all"
    with pytest.raises(ConfigError, match="stability"):
        IdentificationProblem(m, exps, stability="sometimes")
    with pytest.raises(ConfigError, match="stability"):
        IdentifyOptions(stability="yes")
    with pytest.raises(ConfigError, match="stability_weight"):
        IdentifyOptions(stability_weight=-1.0)
