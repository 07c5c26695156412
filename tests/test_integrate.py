"""RK4 on the data grid: order, agreement with solve_ivp, batching, invalid runs."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import shiftlab
from helpers import MODELS, initial_states, model_id, shift_inputs
from shiftlab.errors import DataError, SimulationError
from shiftlab.models import Combined, TorqueConverter

T_END = 1.0


def _linear_inputs(model):
    """u(t) = a + b t: linear interpolation is exact on every grid."""
    a = np.array([0.4, 0.5, 0.2][: model.n_inputs])
    b = np.array([0.05, -0.3, 0.4][: model.n_inputs])
    if model.name == "torque-converter":
        a, b = np.array([0.4, 0.8, 0.18]), np.array([0.05, -0.2, 0.01])
    return a, b


def _reference(model, q0):
    a, b = _linear_inputs(model)
    th = jnp.asarray(model.nominal_theta())

    def f(t, q):
        return np.asarray(model.rhs(jnp.asarray(q), th, jnp.asarray(a + b * t)))

    return solve_ivp(f, (0, T_END), q0, method="DOP853", rtol=1e-12, atol=1e-14).y[:, -1]


def _rk4_end(model, q0, h, substeps=1):
    t = np.linspace(0, T_END, int(round(T_END / h)) + 1)
    a, b = _linear_inputs(model)
    u = a[None] + b[None] * t[:, None]
    return shiftlab.simulate(model, model.nominal_theta(), q0, t, u, substeps).states[-1]


@pytest.mark.parametrize("model", [TorqueConverter(), Combined()], ids=model_id)
def test_rk4_order_four(model):
    q0 = initial_states(model)[0]
    ref = _reference(model, q0)
    hs = np.array([0.02, 0.01, 0.005, 0.0025])
    err = [np.max(np.abs(_rk4_end(model, q0, h) - ref)) for h in hs]
    slope = np.polyfit(np.log(hs), np.log(err), 1)[0]
    print(f"{model.name}: errors {err}, slope {slope:.3f}")
    assert 3.8 < slope < 4.3


@pytest.mark.parametrize("model", [TorqueConverter(), Combined()], ids=model_id)
def test_agrees_with_solve_ivp(model):
    q0 = initial_states(model)[0]
    ref = _reference(model, q0)
    got = _rk4_end(model, q0, 0.01, substeps=2)
    assert np.max(np.abs(got - ref)) <= 1e-7


@pytest.mark.parametrize("model", MODELS, ids=model_id)
def test_batched_equals_loop(model):
    t = np.arange(0, 2.0, 0.01)
    u = shift_inputs(model, t, E=4)
    q0 = initial_states(model, E=4)
    th = model.nominal_theta()
    batch = shiftlab.simulate(model, th, q0, t, u).states
    for e in range(4):
        single = shiftlab.simulate(model, th, q0[e], t, u[e]).states
        np.testing.assert_array_equal(batch[e], single)


def test_invalid_simulation_is_flagged_not_nan_passed_on():
    m = TorqueConverter()
    th = m.nominal_theta()
    th[10] = 400.0  # violently unstable turbine row
    t = np.arange(0, 2.0, 0.01)
    sim = shiftlab.simulate(m, th, initial_states(m, E=2), t, shift_inputs(m, t, E=2))
    assert not sim.all_valid
    assert np.all(sim.first_invalid >= 0)
    k = sim.first_invalid[0]
    assert np.all(np.isnan(sim.states[0, k:]))  # never finite nonsense after failure
    assert np.all(np.isfinite(sim.states[0, :k]))
    assert "left the valid region" in sim.message
    with pytest.raises(SimulationError):
        sim.raise_if_invalid()


def test_turbine_speed_at_zero_is_invalid():
    m = TorqueConverter()
    t = np.arange(0, 0.5, 0.01)
    u = shift_inputs(m, t)[0]
    sim = shiftlab.simulate(m, m.nominal_theta(), [0.45, 0.0], t, u)
    assert not sim.valid and sim.first_invalid == 0


def test_non_uniform_grid_and_bad_arguments():
    m = Combined()
    t = np.cumsum(np.r_[0.0, np.full(50, 0.01), np.full(25, 0.02)])
    u = shift_inputs(m, t)[0]
    sim = shiftlab.simulate(m, m.nominal_theta(), initial_states(m)[0], t, u)
    assert sim.all_valid and sim.states.shape == (t.size, 6)
    with pytest.raises(DataError, match="strictly increasing"):
        shiftlab.simulate(m, m.nominal_theta(), initial_states(m)[0], t[::-1], u)
    with pytest.raises(DataError, match="`u` must have shape"):
        shiftlab.simulate(m, m.nominal_theta(), initial_states(m)[0], t, u[:, :2])
    with pytest.raises(DataError, match="`theta` must have 38"):
        shiftlab.simulate(m, np.ones(18), initial_states(m)[0], t, u)


@pytest.mark.parametrize("model", [TorqueConverter(), Combined()], ids=model_id)
def test_non_uniform_grid_end_state_agrees_with_solve_ivp(model):
    """Steps of 10, 20 and 5 ms in one grid: RK4 takes each step's own length (the end
    state matches solve_ivp; a grid treated as uniform is off by orders of magnitude)."""
    t = np.cumsum(np.r_[0.0, np.full(30, 0.01), np.full(20, 0.02), np.full(60, 0.005)])
    assert t[-1] == pytest.approx(T_END)
    a, b = _linear_inputs(model)
    u = a[None] + b[None] * t[:, None]
    q0 = initial_states(model)[0]
    got = shiftlab.simulate(model, model.nominal_theta(), q0, t, u).states[-1]
    err = np.max(np.abs(got - _reference(model, q0)))
    print(f"{model.name}: non-uniform grid end-state error {err:.2e}")
    assert err <= 2e-8  # measured 2.4e-9 and 5.3e-10
