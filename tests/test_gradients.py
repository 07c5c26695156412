"""Adjoint gradients against central differences, jax.grad and forward-mode AD (float64)."""

import numpy as np
import pytest

import shiftlab
from helpers import MODELS, initial_states, model_id, shift_inputs
from shiftlab.adjoint import (
    AutoDiff,
    ContinuousAdjoint,
    OutputErrorCost,
    TrajectoryCost,
    central_difference,
    check_gradient,
    rel_error,
)
from shiftlab.models import Combined, TorqueConverter

MEASURED = {
    "torque-converter": ["engine_speed", "turbine_speed"],
    "transmission": ["propshaft_speed", "propshaft_torque"],
    "combined": ["engine_speed", "turbine_speed", "propshaft_speed", "propshaft_torque"],
}


def make_cost(model, E=3, K=151, dt=0.01, seed=0, adjoint=None, noise=0.01, substeps=1):
    """A cost on data from the model at a perturbed θ, evaluated near a stable point."""
    rng = np.random.default_rng(seed)
    t = np.arange(K) * dt
    u = shift_inputs(model, t, E, seed)
    q0 = initial_states(model, E, seed)
    th_true = model.nominal_theta()
    states = shiftlab.simulate(model, th_true, q0, t, u, substeps).raise_if_invalid().states
    if model.name == "shift-control":
        s = np.asarray(model.outputs(states)) + noise * rng.standard_normal((E, K, 5))
        cost = TrajectoryCost(model, t, u, s, model.outputs, Q=[1, 1, 0.5, 0.1, 0.5],
                              adjoint=adjoint, substeps=substeps)
    else:
        meas = MEASURED[model.name]
        y = states[..., model.state_index(meas)] + noise * rng.standard_normal(
            (E, K, len(meas)))
        cost = OutputErrorCost(model, t, u, y, meas, Q=np.linspace(1, 2, len(meas)),
                               R0=10.0, Rbar=0.01, theta_ref=th_true, adjoint=adjoint,
                               substeps=substeps)
    th = th_true * (1 + 0.03 * rng.standard_normal(th_true.size))
    q0p = q0 * (1 + 0.01 * rng.standard_normal(q0.shape))
    return cost, th, q0p


@pytest.mark.parametrize("model", MODELS, ids=model_id)
def test_discrete_adjoint_matches_fd_grad_and_jvp(model):
    cost, th, q0 = make_cost(model)
    chk = check_gradient(cost, th, q0)
    print(f"\n{model.name}: vs FD {chk.rel_err_fd:.2e}, vs jax.grad {chk.rel_err_grad:.2e}, "
          f"vs jvp {chk.rel_err_jvp:.2e}")
    assert chk.rel_err_fd <= 1e-6
    assert chk.rel_err_grad <= 1e-9
    assert chk.rel_err_jvp <= 1e-9
    assert len(chk.table) == model.n_params


def test_continuous_adjoint_converges_to_discrete():
    """Paper's eq. (9) gradient → exact gradient as Δt → 0 (order printed, ≈ 2)."""
    m = Combined()
    errs = []
    dts = [0.02, 0.01, 0.005]
    for dt in dts:
        K = int(round(1.5 / dt)) + 1
        cost, th, q0 = make_cost(m, E=2, K=K, dt=dt, noise=0.0)
        _, g_d, q_d = cost.value_and_grad(th, q0)
        _, g_c, q_c = cost.with_adjoint(ContinuousAdjoint()).value_and_grad(th, q0)
        errs.append(rel_error(g_c, g_d))
    order = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    print(f"\ncontinuous vs discrete: errors {errs}, observed order {order:.2f}")
    assert errs[-1] < errs[0] / 3
    assert order > 1.5


def test_invalid_cost_is_inf():
    m = TorqueConverter()
    cost, th, q0 = make_cost(m)
    th_bad = th.copy()
    th_bad[10] = 400.0
    assert cost.value(th_bad, q0) == np.inf
    assert cost.value_and_grad(th_bad, q0)[0] == np.inf


def test_new_values_do_not_recompile():
    from shiftlab.adjoint import cost as cost_mod

    m = Combined()
    cost, th, q0 = make_cost(m, E=2, K=61)
    cost.value_and_grad(th, q0)
    cost.value(th, q0)
    n_vg, n_v = cost_mod._value_and_grad._cache_size(), cost_mod._value._cache_size()
    for s in range(3):
        rng = np.random.default_rng(s)
        cost.value_and_grad(th * (1 + 0.01 * rng.standard_normal(38)), q0 + 0.001 * s)
        cost.value(th * 1.01, q0)
    # a second cost of the same shape shares the compilation too
    cost2, th2, q02 = make_cost(m, E=2, K=61, seed=5)
    cost2.value_and_grad(th2, q02)
    assert cost_mod._value_and_grad._cache_size() == n_vg
    assert cost_mod._value._cache_size() == n_v


def test_cost_matches_its_definition():
    m = TorqueConverter()
    cost, th, q0 = make_cost(m, E=2, K=41)
    sim = shiftlab.simulate(m, th, q0, cost.t, np.asarray(cost.data.u)).states
    r = sim - np.asarray(cost.data.y)
    w = np.full(41, 0.01)
    w[[0, -1]] = 0.005
    Q = np.diag(np.linspace(1, 2, 2))
    J = 0.5 * np.einsum("k,eki,ij,ekj->", w, r, Q, r)
    r0 = q0 - np.asarray(cost.data.y)[:, 0]
    J += 0.5 * 10.0 * np.sum(r0**2)
    J += 0.5 * 0.01 * np.sum((th - m.nominal_theta()) ** 2)
    assert cost.value(th, q0) == pytest.approx(J, rel=1e-12)


def test_large_ensembles_are_evaluated_in_blocks_with_the_same_result():
    """Blocks of experiments give the same J and gradients; the prior is counted once."""
    m = Combined()
    cost, th, q0 = make_cost(m, E=5, K=41)
    J, g, gq, gu = cost.value_and_grad_all(th, q0)
    v = cost.value(th, q0)
    cost.block_size = 2  # blocks of 2, 2, 1
    Jb, gb, gqb, gub = cost.value_and_grad_all(th, q0)
    assert Jb == pytest.approx(J, rel=1e-13) and cost.value(th, q0) == pytest.approx(v, rel=1e-13)
    np.testing.assert_allclose(gb, g, rtol=1e-12, atol=1e-15 * np.abs(g).max())
    np.testing.assert_allclose(gqb, gq, rtol=1e-12, atol=1e-15 * np.abs(gq).max())
    np.testing.assert_allclose(gub, gu, rtol=1e-12, atol=1e-15 * np.abs(gu).max())


@pytest.mark.parametrize("model", [Combined()], ids=model_id)  # (one sweep for all costs)
def test_substeps_gradients_match_fd_and_jax_grad(model):
    """With substeps = 3 (RK4 stages inside each data step) the discrete adjoint's
    DJ/Dθ, DJ/Dq0 and DJ/Du equal central differences and jax.grad: guards the reversed
    substep loop of the adjoint sweep (identical to a forward loop when substeps = 1)."""
    cost, th, q0 = make_cost(model, E=2, K=151, substeps=3)
    J, g_th, g_q0, g_u = cost.value_and_grad_all(th, q0)
    _, a_th, a_q0, a_u = cost.with_adjoint(AutoDiff()).value_and_grad_all(th, q0)
    assert rel_error(g_th, a_th) <= 1e-9
    assert rel_error(g_q0, a_q0) <= 1e-9
    assert rel_error(g_u, a_u) <= 1e-9
    d = np.random.default_rng(2).standard_normal(th.size)  # θ by one directional FD
    fd = central_difference(lambda a: cost.value(th + a[0] * d, q0), np.zeros(1))[0]
    assert g_th @ d == pytest.approx(fd, rel=1e-6)
    u = np.asarray(cost.data.u)
    for e, k, i in [(0, 105, 1), (1, 112, u.shape[2] - 1)]:  # inside the shift
        def f(v, e=e, k=k, i=i):
            uu = u.copy()
            uu[e, k, i] = v[0]
            return cost.value(th, q0, uu)
        fd = central_difference(f, np.array([u[e, k, i]]))[0]
        assert abs(g_u[e, k, i]) > 1e-3 * np.abs(g_u).max()
        assert g_u[e, k, i] == pytest.approx(fd, rel=1e-6, abs=1e-9 * np.abs(g_u).max())


@pytest.mark.parametrize("model", MODELS, ids=model_id)
def test_q0_and_input_gradients_through_the_shift(model):
    """DJ/Dq0 and DJ/Du against jax.grad and central differences, on a window (1.5 s)
    that covers the shift at 1.0 s (an earlier version of this test ended at 0.8 s, before
    the clutch handover and the load share's kinks): probed at the record's first and
    last samples (the input gradient's boundary terms) and inside the shift where DJ/Du
    is clearly nonzero."""
    cost, th, q0 = make_cost(model, E=2, K=151)
    J, g_th, g_q0, g_u = cost.value_and_grad_all(th, q0)
    _, a_th, a_q0, a_u = cost.with_adjoint(AutoDiff()).value_and_grad_all(th, q0)
    assert rel_error(g_q0, a_q0) <= 1e-9
    assert rel_error(g_u, a_u) <= 1e-9
    fd_q0 = central_difference(lambda x: cost.value(th, x.reshape(q0.shape)), q0.ravel())
    assert rel_error(g_q0.ravel(), fd_q0) <= 1e-6
    u = np.asarray(cost.data.u)
    for e, k in [(0, 0), (1, 150), (0, 104), (1, 110), (0, 118)]:
        i = int(np.argmax(np.abs(g_u[e, k])))  # an input the model uses there

        def f(v, e=e, k=k, i=i):
            uu = u.copy()
            uu[e, k, i] = v[0]
            return cost.value(th, q0, uu)
        fd = central_difference(f, np.array([u[e, k, i]]))[0]
        print(f"\n{model_id(model)} g_u[{e}, {k}, {i}] = {g_u[e, k, i]:.3e} "
              f"(max {np.abs(g_u).max():.3e})")
        if 0 < k < 150:  # inside the shift
            assert abs(g_u[e, k, i]) > 1e-3 * np.abs(g_u).max()
        assert g_u[e, k, i] == pytest.approx(fd, rel=1e-6, abs=1e-9 * np.abs(g_u).max())


NON_UNIFORM_T = np.cumsum(np.r_[0.0, np.full(60, 0.01), np.full(30, 0.02), np.full(40, 0.005)])


@pytest.mark.parametrize("model", [TorqueConverter(), Combined()], ids=model_id)
def test_non_uniform_grid_cost_and_gradient(model):
    """On a grid of 10, 20 and 5 ms steps (through the shift) the cost is its definition
    with trapezoid weights of the actual steps, and the discrete adjoint's DJ/Dθ and
    DJ/Dq0 equal central differences and jax.grad."""
    t = NON_UNIFORM_T
    u = shift_inputs(model, t, 2, 0)
    q0 = initial_states(model, 2, 0)
    th_true = model.nominal_theta()
    meas = MEASURED[model.name]
    idx = model.state_index(meas)
    y = shiftlab.simulate(model, th_true, q0, t, u).states[..., idx] + 0.01
    cost = OutputErrorCost(model, t, u, y, meas, Q=np.linspace(1, 2, len(meas)), R0=1.0,
                           Rbar=1e-3, theta_ref=th_true)
    th = th_true * (1 + 0.02 * np.random.default_rng(1).standard_normal(th_true.size))
    r = shiftlab.simulate(model, th, q0, t, u).states[..., idx] - y
    h = np.diff(t)
    w = np.r_[h, 0.0] / 2 + np.r_[0.0, h] / 2
    J = 0.5 * np.einsum("k,eki,i,eki->", w, r, np.linspace(1, 2, len(meas)), r)
    J += 0.5 * 1.0 * np.sum((q0[:, idx] - y[:, 0]) ** 2)
    J += 0.5 * 1e-3 * np.sum((th - th_true) ** 2)
    assert cost.value(th, q0) == pytest.approx(J, rel=1e-12)
    chk = check_gradient(cost, th, q0)
    assert chk.rel_err_fd <= 1e-6
    assert chk.rel_err_grad <= 1e-9
    _, g, gq = cost.value_and_grad(th, q0)
    _, _, a_q = cost.with_adjoint(AutoDiff()).value_and_grad(th, q0)
    assert rel_error(gq, a_q) <= 1e-9
    fd_q0 = central_difference(lambda x: cost.value(th, x.reshape(q0.shape)), q0.ravel())
    assert rel_error(gq.ravel(), fd_q0) <= 1e-6
