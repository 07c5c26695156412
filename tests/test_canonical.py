"""Canonical form of eq. (4)'s torque path: same outputs, identifiable parameters."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import shiftlab
from helpers import initial_states, shift_inputs
from shiftlab.data import Experiment, Scales
from shiftlab.data.experiment import SIGNAL_SOURCES
from shiftlab.errors import ConfigError, ModelError
from shiftlab.identify import GaussNewton, IdentificationProblem, fit
from shiftlab.identify.canonical import CANONICAL_FIXED, to_canonical, torque_path
from shiftlab.models import Combined, TorqueConverter, Transmission

K, DT = 201, 0.01
MEAS = [0, 1, 2, 5]  # engine, turbine, propshaft speed, propshaft torque


@pytest.mark.parametrize("model", [Combined(), Transmission()], ids=lambda m: m.name)
def test_canonical_form_keeps_every_output(model):
    t = np.arange(K) * DT
    u = shift_inputs(model, t, 3, 0)
    q0 = initial_states(model, 3, 0)
    th = model.nominal_theta()
    th2, q02 = to_canonical(model, th, q0)
    A, _ = torque_path(model, th2)
    for k, v in CANONICAL_FIXED.items():
        assert th2[model.param_names.index(k)] == v
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(A)),
                               np.sort_complex(np.linalg.eigvals(torque_path(model, th)[0])),
                               rtol=1e-10)
    s1 = shiftlab.simulate(model, th, q0, t, u).states
    s2 = shiftlab.simulate(model, th2, q02, t, u).states
    out = [model.state_names.index(s) for s in ("propshaft_speed", "propshaft_torque")]
    np.testing.assert_allclose(s2[..., out], s1[..., out], rtol=0, atol=1e-12)
    # idempotent: already canonical
    np.testing.assert_allclose(to_canonical(model, th2), th2, atol=1e-10)


def test_unobservable_torque_path_is_refused():
    m = Combined()
    th = m.nominal_theta().copy()
    for k in ("theta31", "theta32"):  # Υp does not see the hidden states
        th[m.param_names.index(k)] = 0.0
    with pytest.raises(ModelError, match="not observable"):
        to_canonical(m, th)


def test_torque_path_option():
    tc = TorqueConverter()
    t = np.arange(40) * DT
    ex = Experiment(t, {"engine_speed_rpm": 2000 + t, "turbine_speed_rpm": 1800 + t,
                        "engine_torque_Nm": 150 + t, "propshaft_torque_Nm": 300 + t,
                        "propshaft_speed_rpm": 800 + t}, name="x")
    assert IdentificationProblem(tc, [ex]).torque_path == "free"
    with pytest.raises(ConfigError, match="torque path"):
        IdentificationProblem(tc, [ex], torque_path="canonical")
    with pytest.raises(ConfigError, match="torque_path"):
        IdentificationProblem(tc, [ex], torque_path="diagonal")


def test_combined_recovery_noise_free_canonical():
    """Issue 4 experiment 1 for Combined: with the 6 similarity directions fixed by the
    canonical form, every free θ (32) comes back within 1e-4 (free form: 23 of 38)."""
    m = Combined()
    t = np.arange(K) * DT
    u = shift_inputs(m, t, 3, 0)
    th, q0 = to_canonical(m, m.nominal_theta(), initial_states(m, 3, 0))
    st = shiftlab.simulate(m, th, q0, t, u).raise_if_invalid().states
    sc = Scales()
    exps = []
    for e in range(3):
        ch = {SIGNAL_SOURCES[n][0]: Experiment.denormalize(n, u[e, :, j], sc)
              for j, n in enumerate(m.input_names)}
        ch.update({SIGNAL_SOURCES[m.state_names[j]][0]:
                   Experiment.denormalize(m.state_names[j], st[e, :, j], sc) for j in MEAS})
        exps.append(Experiment(t, ch, name=f"syn_{e}"))
    free = np.array([k not in CANONICAL_FIXED for k in m.param_names])
    sign = np.random.default_rng(1).choice([-1.0, 1.0], th.size)
    start = th * (1 + 0.2 * np.where(free, sign, 0.0))
    q_start = q0.copy()
    q_start[:, 3:5] *= 1.1  # hidden start states estimated from a wrong start
    prob = IdentificationProblem(m, exps, nuisance=(), stability="none")
    assert prob.torque_path == "canonical"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(prob, theta0=start, q0=q_start, covariance=False,
                optimizer=GaussNewton(max_iter=400, gtol=1e-14))
    assert len(r.free) == 32
    rel = np.abs(r.theta_vector() - th) / np.abs(np.where(th == 0, 1.0, th))
    assert rel[free].max() < 1e-4, rel[free].max()


def test_auto_keeps_the_papers_coordinates_when_the_user_pins_torque_path_entries():
    m = Combined()
    t = np.arange(60) * DT
    ch = {"engine_speed_rpm": 2000 + t, "turbine_speed_rpm": 1800 + t,
          "propshaft_speed_rpm": 800 + t, "propshaft_torque_Nm": 300 + t,
          "engine_torque_Nm": 150 + t, "offgoing_pressure_bar": 5 - t,
          "oncoming_pressure_bar": 1 + t}
    ex = [Experiment(t, ch, name="x")]
    assert IdentificationProblem(m, ex, fixed=["theta2"]).torque_path == "canonical"
    assert IdentificationProblem(m, ex, fixed=["theta27"]).torque_path == "free"
    assert IdentificationProblem(m, ex, bounds={"theta33": (None, 0.0)}).torque_path == "free"
    assert IdentificationProblem(m, ex, theta_ref=m.nominal_theta()).torque_path == "free"
    with pytest.raises(ConfigError, match="theta27"):
        IdentificationProblem(m, ex, fixed=["theta27"], torque_path="canonical")
