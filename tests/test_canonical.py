"""Canonical form of eq. (4)'s torque path: same outputs, identifiable parameters."""

from __future__ import annotations

import functools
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
    # the hidden start states are not quasi-steady here: estimate them (not the rule)
    prob = IdentificationProblem(m, exps, nuisance=(), stability="none",
                                 estimate_q0="unmeasured")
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


def _noisy_combined(seed, noise=2e-4):
    m = Combined()
    t = np.arange(K) * DT
    u = shift_inputs(m, t, 3, 0)
    th, q0 = to_canonical(m, m.nominal_theta(), initial_states(m, 3, 0))
    st = shiftlab.simulate(m, th, q0, t, u).raise_if_invalid().states
    rng = np.random.default_rng(100 + seed)
    sc = Scales()
    exps = []
    for e in range(3):
        ch = {SIGNAL_SOURCES[n][0]: Experiment.denormalize(n, u[e, :, j], sc)
              for j, n in enumerate(m.input_names)}
        ch.update({SIGNAL_SOURCES[m.state_names[j]][0]: Experiment.denormalize(
            m.state_names[j], st[e, :, j] + noise * rng.standard_normal(K), sc) for j in MEAS})
        exps.append(Experiment(t, ch, name=f"syn_{e}"))
    free = np.array([k not in CANONICAL_FIXED for k in m.param_names])
    sign = np.random.default_rng(1).choice([-1.0, 1.0], th.size)
    return m, th, exps, th * (1 + 0.2 * np.where(free, sign, 0.0))


@functools.cache
def _noisy_fit(seed):
    """(model, θ*, experiments, problem, fit) of :func:`_noisy_combined` (32 free θ, every
    q0 estimated, 400 Gauss-Newton iterations), fitted once per seed for the tests below
    (none of them changes the problem or the result)."""
    m, th, exps, start = _noisy_combined(seed)
    prob = IdentificationProblem(m, exps, nuisance=(), stability="none", estimate_q0="all")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(prob, theta0=start, optimizer=GaussNewton(max_iter=400))
    return m, th, exps, prob, r


@pytest.mark.slow
def test_combined_noisy_recovery_ci_coverage():
    """Issue 4 experiment 1 with noise for Combined (32 free θ, every q0 estimated):
    θ* inside the 95 % CIs for ≥ 90 % of the parameters over four noise seeds, and the
    z-scores (θ̂ − θ*)/σ̂ of unit size.  Before the covariance came from the SVD of the
    |θ|-scaled Jacobian, the torque-path CIs were up to 40× too narrow (|z| up to 80)."""
    inside, z2 = [], []
    for seed in range(4):
        m, th, _, _, r = _noisy_fit(seed)
        for k in r.free:
            v = th[m.param_names.index(k)]
            lo, hi = r.ci[k]
            inside.append(lo <= v <= hi)
            z2.append(((r.theta[k] - v) / ((hi - lo) / 3.92)) ** 2)
    assert np.mean(inside) >= 0.9, np.mean(inside)
    assert 0.5 < np.sqrt(np.mean(z2)) < 1.6, np.sqrt(np.mean(z2))


@pytest.mark.slow
def test_linearized_ci_agrees_with_the_profile_likelihood():
    """At θ̂_k ± 2σ̂_k (σ̂ from the Gauss-Newton covariance) the profile-t statistic
    √(2(J_prof − Ĵ)/s²) of Bates & Watts: ≈ 2.2 for θ19; for the torque-path entry θ28
    1.0-1.3 (the cost is curved there: the profile CI is up to 2× wider than the
    linearized one) - before the SVD covariance it was 0.03 (65× too narrow)."""
    m, th, exps, prob, r = _noisy_fit(1)
    kw = dict(nuisance=(), stability="none", estimate_q0="all")
    J_hat = r.cost
    s2 = 2 * J_hat / (prob.y.size - len(r.free) - prob.q0_mask.sum())
    for k in ("theta28", "theta19"):
        sd = (r.ci[k][1] - r.ci[k][0]) / 3.92
        for side in (-2.0, 2.0):
            th_k = r.theta_vector().copy()
            th_k[m.param_names.index(k)] = r.theta[k] + side * sd
            pk = IdentificationProblem(m, exps, fixed=[*CANONICAL_FIXED, k],
                                       torque_path="free", **kw)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rk = fit(pk, theta0=th_k, q0=r.q0_array, covariance=False,
                         optimizer=GaussNewton(max_iter=300, gtol=1e-14))
            tau = np.sqrt(max(2 * (rk.cost - J_hat), 0.0) / s2)
            lo = 0.8 if k == "theta28" else 1.6
            assert lo < tau < 2.6, (k, side, tau)


@pytest.mark.slow
def test_profile_ci_brackets_the_profile_and_widens_where_the_cost_is_curved():
    """profile_ci: each bound's τ within 5 % of t(0.975); θ19 (nearly quadratic) within
    10 % of the linearized interval, θ28 (curved) wider on its lower side, and the truth
    inside both profile intervals."""
    from scipy import stats

    from shiftlab.identify import profile_ci

    m, th, exps, prob, r = _noisy_fit(1)
    pc = profile_ci(prob, r, names=["theta19", "theta28"])
    dof = prob.y.size - len(r.free) - int(prob.q0_mask.sum())
    t = stats.t.ppf(0.975, dof)
    for k, v in pc.items():
        assert v["converged"]
        lo, hi = v["ci"]
        taus = dict((round(x, 12), tau) for x, tau in v["points"])
        assert abs(abs(taus[round(lo, 12)]) - t) <= 0.05 * t
        assert abs(abs(taus[round(hi, 12)]) - t) <= 0.05 * t
        assert lo < th[m.param_names.index(k)] < hi
    lin = pc["theta19"]["linearized"]
    np.testing.assert_allclose(pc["theta19"]["ci"], lin, rtol=0, atol=0.1 * (lin[1] - lin[0]))
    lin = pc["theta28"]["linearized"]
    assert pc["theta28"]["ci"][0] < lin[0] - 0.2 * (lin[1] - lin[0])
    with pytest.raises(ConfigError, match="theta21"):  # fixed by the canonical form
        profile_ci(prob, r, names=["theta21"])
    from shiftlab.identify.profile import profile_names

    with pytest.raises(ConfigError, match="theta21 not free"):  # checked before a fit
        profile_names(prob, ["theta19", "theta21"])
    with pytest.raises(ConfigError, match="theta99 not parameters of"):
        profile_names(prob, ["theta99"])
