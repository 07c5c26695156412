"""Model structure: names, parameter positions as printed in the paper, outputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import shiftlab
from shiftlab.errors import ModelError
from shiftlab.models import (
    Combined,
    FunctionModel,
    ShiftControl,
    TorqueConverter,
    Transmission,
    turbine_torque,
)


def test_names_and_counts():
    tc, tr, cb = TorqueConverter(), Transmission(), Combined()
    assert tc.param_names == tuple(f"theta{i}" for i in range(1, 19))
    assert tr.param_names == tuple(f"theta{i}" for i in range(19, 39))
    assert cb.param_names == tuple(f"theta{i}" for i in range(1, 39))
    assert tc.state_names == ("engine_speed", "turbine_speed")
    assert tc.input_names == ("engine_torque", "propshaft_torque", "propshaft_speed")
    assert tr.state_names == ("propshaft_speed", "propshaft_torque_1", "propshaft_torque_2",
                              "propshaft_torque")
    assert cb.input_names == ("engine_torque", "offgoing_clutch", "oncoming_clutch")
    assert cb.n_states == 6
    sc = ShiftControl()
    assert sc.n_states == 7 and sc.control_names == ("engine_torque_rate", "oncoming_clutch")


def _jac(model, wrt):
    """∂rhs/∂(q or u) per parameter: d²rhs/dθ d(wrt), evaluated at a generic point."""
    rng = np.random.default_rng(1)
    q = jnp.asarray(rng.uniform(0.3, 0.9, model.n_states))
    u = jnp.asarray(rng.uniform(0.3, 0.9, model.n_inputs))
    th = jnp.zeros(model.n_params)
    argnum = {"q": 0, "u": 2}[wrt]
    return np.asarray(jax.jacfwd(jax.jacfwd(model.rhs, argnums=1), argnums=argnum)(q, th, u))


def test_transmission_matrix_positions_exactly_as_printed():
    # A[i, j] and B[i, j] of eq. (4) as (1-based) θ indices; 0 = structural zero
    A = [[19, 0, 0, 20], [0, 21, 22, 23], [0, 26, 27, 28], [0, 31, 32, 33]]
    B = [[0, 0, 0], [24, 25, 36], [29, 30, 37], [34, 35, 38]]
    tr = Transmission()
    dA, dB = _jac(tr, "q"), _jac(tr, "u")  # (n, p, n) and (n, p, n_in)
    for i in range(4):
        for j in range(4):
            col = dA[i, :, j]
            if A[i][j] == 0:
                assert np.all(col == 0)
            else:
                assert np.flatnonzero(col).tolist() == [A[i][j] - 19]
        for j in range(3):
            col = dB[i, :, j]
            if B[i][j] == 0:
                assert np.all(col == 0)
            else:
                assert np.flatnonzero(col).tolist() == [B[i][j] - 19]


def test_torque_converter_equation_3():
    tc = TorqueConverter()
    th = np.arange(1.0, 19.0)
    nf, nt, yf, yp, npp = 0.5, 0.4, 0.3, 0.7, 0.2
    got = np.asarray(tc.rhs(jnp.array([nf, nt]), jnp.asarray(th), jnp.array([yf, yp, npp])))
    t = {i + 1: v for i, v in enumerate(th)}
    dnf = ((t[1] + t[3] * nf + t[4] * nt) * nf + (t[2] + t[5] * nt) * nt + t[6] * npp
           + t[7] * yp + (t[8] * nf / nt + t[9]) * yf)
    dnt = ((t[10] + t[12] * nf + t[13] * nt) * nf + (t[11] + t[14] * nt) * nt + t[15] * npp
           + t[16] * yp + (t[17] * nf / nt + t[18]) * yf)
    np.testing.assert_allclose(got, [dnf, dnt], rtol=1e-14)


def test_combined_is_tc_plus_transmission():
    cb, tc, tr = Combined(), TorqueConverter(), Transmission()
    th = np.random.default_rng(0).standard_normal(38)
    q = jnp.array([0.5, 0.4, 0.2, 0.3, 0.35, 0.7])
    u = jnp.array([0.4, 0.3, 0.2])
    d = np.asarray(cb.rhs(q, jnp.asarray(th), u))
    d_tc = tc.rhs(q[:2], jnp.asarray(th[:18]), jnp.array([u[0], q[5], q[2]]))
    d_tr = tr.rhs(q[2:], jnp.asarray(th[18:]), u)
    np.testing.assert_allclose(d, np.concatenate([d_tc, d_tr]), rtol=1e-14)


def test_shift_control_outputs_and_efficiency_denominator():
    sc = ShiftControl()
    q = jnp.array([0.5, 0.4, 0.2, 0.3, 0.35, 0.7, 0.45])
    y = np.asarray(sc.outputs(q))
    nf, np_, yp, yf = 0.5, 0.2, 0.7, 0.45
    np.testing.assert_allclose(y, [yp, yf, np_ / nf, yf / yp, np_ * yp / (nf * yf)])
    dq = np.asarray(sc.rhs(q, jnp.asarray(sc.theta), jnp.array([0.9, 0.1, 0.2])))
    assert dq[6] == pytest.approx(0.9)  # engine torque state integrates its rate


def test_turbine_torque_eq2():
    assert turbine_torque((1.0, 2.0, 3.0), 0.5, 0.25, 0.1, 0.2, 0.3) == pytest.approx(
        0.1 + 0.4 + 3.0 * 2.0 * 0.3)


def test_function_model_and_name_errors():
    m = FunctionModel(lambda q, th, u: -th[0] * q + u, ["x"], ["u"], ["k"], theta0=(2.0,))
    sim = shiftlab.simulate(m, [2.0], [1.0], np.linspace(0, 1, 101), np.zeros((101, 1)))
    np.testing.assert_allclose(sim.states[-1, 0], np.exp(-2.0), rtol=1e-8)
    with pytest.raises(ModelError, match="did you mean `turbine_speed`"):
        TorqueConverter().state_index(["turbine_sped"])
    with pytest.raises(ModelError, match="theta39"):
        Combined().param_index(["theta39"])


def test_nominal_points_are_stable():
    from helpers import Q0, shift_inputs

    for m in [TorqueConverter(), Transmission(), Combined()]:
        t = np.array([0.0, 0.01])
        u = shift_inputs(m, t)[0, 0]
        A = jax.jacfwd(m.rhs)(jnp.asarray(Q0[m.name]), jnp.asarray(m.nominal_theta()), u)
        assert np.all(np.linalg.eigvals(np.asarray(A)).real < 0)
