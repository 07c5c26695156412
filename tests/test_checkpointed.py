"""The checkpointed adjoint equals the discrete adjoint (same operations, other storage)."""

import numpy as np
import pytest

import shiftlab
from helpers import initial_states, shift_inputs
from shiftlab.adjoint import DiscreteAdjoint, OutputErrorCost, TrajectoryCost, rel_error
from shiftlab.adjoint.checkpointed import CheckpointedAdjoint
from shiftlab.models import Combined, ShiftControl

MEASURED = ["engine_speed", "turbine_speed", "propshaft_speed", "propshaft_torque"]


def _identification(E=2, K=201, substeps=1, seed=0):
    m = Combined()
    t = np.arange(K) * 0.01
    u = shift_inputs(m, t, E, seed)
    q0 = initial_states(m, E, seed)
    th = m.nominal_theta()
    y = shiftlab.simulate(m, th, q0, t, u).states[..., m.state_index(MEASURED)]
    y = y + 0.01 * np.random.default_rng(seed).standard_normal(y.shape)
    cost = OutputErrorCost(m, t, u, y, MEASURED, R0=10.0, Rbar=0.01, theta_ref=th,
                           substeps=substeps)
    th1 = th * (1 + 0.03 * np.random.default_rng(seed + 1).standard_normal(th.size))
    return cost, th1, q0 * 1.01


@pytest.mark.parametrize("segment", [1, 37])
def test_equals_discrete_adjoint(segment):
    cost, th, q0 = _identification()
    ref = cost.value_and_grad_all(th, q0)
    got = cost.with_adjoint(CheckpointedAdjoint(segment)).value_and_grad_all(th, q0)
    assert got[0] == pytest.approx(ref[0], rel=1e-12)
    for a, b in zip(got[1:], ref[1:], strict=True):
        assert rel_error(a, b) <= 1e-12


def test_substeps_and_control_cost():
    model = ShiftControl()
    t = np.arange(151) * 0.01
    u = shift_inputs(model, t, 2, 3)
    q0 = initial_states(model, 2, 3)
    s = np.asarray(model.outputs(shiftlab.simulate(model, model.theta, q0, t, u).states))
    cost = TrajectoryCost(model, t, u, s * 1.02, model.outputs, substeps=2)
    ref = cost.with_adjoint(DiscreteAdjoint()).value_and_grad_inputs(model.theta, q0)
    got = cost.with_adjoint(CheckpointedAdjoint(64)).value_and_grad_inputs(model.theta, q0)
    assert got[0] == pytest.approx(ref[0], rel=1e-12)
    assert rel_error(got[1], ref[1]) <= 1e-12
    assert rel_error(got[2], ref[2]) <= 1e-12


def test_invalid_simulation_is_inf():
    cost, th, q0 = _identification(E=1, K=101)
    bad = th.copy()
    bad[9:14] *= 50.0  # a turbine row that blows up
    J_ref = cost.value(bad, q0)
    J = cost.with_adjoint(CheckpointedAdjoint(16)).value_and_grad(bad, q0)[0]
    assert (J == np.inf) == (J_ref == np.inf)
