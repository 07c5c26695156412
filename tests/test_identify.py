"""Identification: recovery, optimizers, equation-error start, results, metrics, CLI."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

import shiftlab
from helpers import initial_states, lowered_programs, shift_inputs
from shiftlab.data import Experiment, Scales
from shiftlab.data.experiment import SIGNAL_SOURCES
from shiftlab.device import _fast_options
from shiftlab.identify import (
    LBFGSB,
    FitResult,
    GaussNewton,
    IdentificationProblem,
    NonlinearCG,
    SteepestDescent,
    brent_line_search,
    equation_error,
    fit,
    nrmse_fit,
    rmse_physical,
)
from shiftlab.models import TorqueConverter

K, DT = 201, 0.01
SC = Scales()


def model_experiments(model, theta, E=3, noise=0.0, seed=0, t=None):
    """Experiments whose measured channels are ``model`` simulated at ``theta``."""
    t = np.arange(K) * DT if t is None else t
    u = shift_inputs(model, t, E, seed)
    q0 = initial_states(model, E, seed)
    st = shiftlab.simulate(model, theta, q0, t, u).raise_if_invalid().states
    rng = np.random.default_rng(seed + 7)
    exps = []
    for e in range(E):
        ch = {}
        for j, n in enumerate(model.input_names):
            ch[SIGNAL_SOURCES[n][0]] = Experiment.denormalize(n, u[e, :, j], SC)
        for j, n in enumerate(model.state_names):
            if n in SIGNAL_SOURCES:
                y = st[e, :, j] + noise * rng.standard_normal(t.size)
                ch[SIGNAL_SOURCES[n][0]] = Experiment.denormalize(n, y, SC)
        exps.append(Experiment(t, ch, name=f"syn_{e}"))
    return exps, q0


@pytest.fixture(scope="module")
def tc_clean():
    m = TorqueConverter()
    th = m.nominal_theta()
    exps, q0 = model_experiments(m, th, E=3)
    return m, th, exps, q0


def perturbed(theta, seed=1, rel=0.2):
    rng = np.random.default_rng(seed)
    return theta * (1 + rel * rng.choice([-1.0, 1.0], theta.size))


def test_equation_error_close_to_truth_noise_free(tc_clean):
    """The equation-error start on noise-free data simulates the shifts and matches the
    state derivatives it was fitted on."""
    m, th, exps, q0 = tc_clean
    prob = IdentificationProblem(m, exps, estimate_q0="all")
    th0, info = equation_error(prob)
    assert info["stage_a_rows"] == ["engine_speed", "turbine_speed"]
    # the rows' regressors (N, N², NfNt, ...) are nearly collinear over a shift, so
    # individual θ can be off while the model is right: judge by its simulation
    st = prob.predict(th0, prob.initial_states(th0))
    fits = [nrmse_fit(prob.y[e, :, c], st[e, :, c]) for e in range(3) for c in range(2)]
    assert min(fits) > 95.0, fits
    # and the derivatives it was fitted on are matched to a small fraction: the model's
    # right-hand side at θ0 along the true trajectory (measured 0.5 % and 2.5 % RMS)
    import jax

    st_true = shiftlab.simulate(m, th, q0, prob.t, prob.u).states
    rhs = jax.vmap(jax.vmap(m.rhs, (0, None, 0)), (0, None, 0))
    d_true = np.asarray(rhs(st_true, th, prob.u))
    d_ee = np.asarray(rhs(st_true, th0, prob.u))
    rms = np.sqrt(np.mean((d_ee - d_true) ** 2, axis=(0, 1)) / np.mean(d_true**2, axis=(0, 1)))
    assert np.all(rms < 0.1), rms
    # individual θ: the four best-determined within 10 %, none off by more than 20x
    rel = np.abs(th0 - th) / np.abs(th)
    assert np.all(np.isfinite(rel)) and rel.max() < 20.0, rel
    assert np.sort(rel)[3] < 0.1, rel  # measured 0.007, 0.013, 0.021, 0.031


def test_recovery_noise_free_tight(tc_clean):
    m, th, exps, q0 = tc_clean
    prob = IdentificationProblem(m, exps, estimate_q0="all", Q=1e4)
    r = fit(prob, theta0=perturbed(th), optimizer=GaussNewton(max_iter=60, gtol=1e-13),
            covariance=False)
    rel = np.abs(r.theta_vector() - th) / np.abs(th)
    assert rel.max() < 1e-4, dict(zip(m.param_names, rel, strict=True))
    # states and the default per-shift engine-torque gain (truth: 1) are recovered
    assert np.abs(r.q0_array[:, :2] - q0).max() < 1e-6
    assert np.abs(r.q0_array[:, 2] - 1.0).max() < 1e-6


def test_recovery_noisy_ci_coverage():
    """Linearized 95 % CIs of a noisy converter fit over three noise seeds: θ* inside for
    ≥ 90 % of the finite ones, z-scores (θ̂ − θ*)/σ̂ of unit size (a CI 10x too wide or
    too narrow fails), the four unidentifiable entries' CIs infinite, and the noise std
    estimated from the residuals."""
    m = TorqueConverter()
    th = m.nominal_theta()
    inside, z2 = [], []
    for seed in (3, 4, 5):
        exps, _ = model_experiments(m, th, E=3, noise=2e-4, seed=seed)
        prob = IdentificationProblem(m, exps, estimate_q0="all")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = fit(prob, theta0=perturbed(th, 2), optimizer=GaussNewton(max_iter=60))
        infinite = [k for k in m.param_names if not np.all(np.isfinite(r.ci[k]))]
        # θ8, θ9, θ17, θ18 are not determined by these shifts (measured: the same 4 at
        # every seed); counting their (-inf, inf) as "inside" would inflate the coverage
        assert infinite == ["theta8", "theta9", "theta17", "theta18"], infinite
        for k, v in zip(m.param_names, th, strict=True):
            if k in infinite:
                continue
            lo, hi = r.ci[k]
            inside.append(lo <= v <= hi)
            z2.append(((r.theta[k] - v) / ((hi - lo) / 3.92)) ** 2)
        # noise std estimated from the residuals (2e-4 normalized = 1 rpm)
        for c in ("engine_speed", "turbine_speed"):
            assert 1.5e-4 < r.noise_std[c] < 2.7e-4
        assert r.correlation.shape == (18, 18)
    assert len(inside) == 3 * 14
    assert np.mean(inside) >= 0.9, np.mean(inside)
    assert 0.5 < np.sqrt(np.mean(z2)) < 1.6, np.sqrt(np.mean(z2))  # measured 0.77


@pytest.mark.parametrize("opt", [SteepestDescent(max_iter=15), NonlinearCG(max_iter=15),
                                 LBFGSB(max_iter=30), GaussNewton(max_iter=5)],
                         ids=lambda o: o.name)
def test_optimizer_reduces_cost_and_returns_valid_point(tc_clean, opt):
    m, th, exps, _ = tc_clean
    prob = IdentificationProblem(m, exps)
    r = fit(prob, theta0=perturbed(th, 4), optimizer=opt, covariance=False)
    assert np.isfinite(r.cost) and r.cost < r.cost_start
    assert np.all(np.isfinite(r.theta_vector())) and np.all(np.isfinite(r.q0_array))
    # the returned point is a valid one and its cost is what is reported
    assert prob.objective(r.theta_vector(), r.q0_array) == pytest.approx(r.cost, rel=1e-9)
    assert np.all(np.diff(r.cost_history) <= 1e-12 * r.cost_start)


def test_line_search_backtracks_from_invalid_points():
    def phi(a):  # minimum at 0.8; "simulation blows up" beyond 1
        return np.inf if a > 1.0 else (a - 0.8) ** 2

    a, fa = brent_line_search(phi, phi(0.0), alpha0=50.0)
    assert 0.75 < a < 0.85 and np.isfinite(fa)
    a, fa = brent_line_search(lambda s: np.inf, 1.0, 1.0)
    assert a == 0.0 and fa == 1.0


def test_bounds_respected(tc_clean):
    m, th, exps, _ = tc_clean
    prob = IdentificationProblem(m, exps, bounds={"theta1": (-4.5, -4.2)})
    r = fit(prob, theta0=perturbed(th, 5), optimizer=LBFGSB(max_iter=20), covariance=False)
    assert -4.5 - 1e-12 <= r.theta["theta1"] <= -4.2 + 1e-12


def test_shifts_with_one_name_are_refused(tc_clean):
    """fit() keys its metrics by Experiment name within a split: a second shift of the
    same name would silently overwrite the first's numbers."""
    from shiftlab.errors import ConfigError

    m, th, exps, _ = tc_clean
    with pytest.raises(ConfigError, match="two validation shifts are named `syn_2`"):
        fit(IdentificationProblem(m, exps[:2]), theta0=th, validate=[exps[2], exps[2]],
            covariance=False)
    with pytest.raises(ConfigError, match="two training shifts are named `syn_0`"):
        fit(IdentificationProblem(m, [exps[0], exps[0]]), theta0=th, covariance=False)


def test_fitresult_json_roundtrip(tc_clean, tmp_path):
    m, th, exps, _ = tc_clean
    prob = IdentificationProblem(m, exps)  # same shapes as the other tests: no recompile
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(prob, theta0=perturbed(th, 6), optimizer=GaussNewton(max_iter=3),
                validate=exps)
    path = r.save(tmp_path / "res")
    d = json.loads(path.read_text())
    for k in ("model", "theta", "fit", "cost", "iterations", "status", "scales", "ci"):
        assert k in d
    r2 = FitResult.load(tmp_path / "res")
    assert r2.theta == r.theta and r2.fit == json.loads(json.dumps(r.fit))
    np.testing.assert_array_equal(r2.cost_history, r.cost_history)
    np.testing.assert_array_equal(r2.train_states, r.train_states)
    assert set(r2.fit["validate"]) == {"syn_0", "syn_1", "syn_2"}


def _nonfinite_result():
    """A FitResult with inf, -inf and NaN where fits put them (a flat direction, a
    diverged validation shift, a failed fit), and nulls that are no numbers."""
    inf, nan = float("inf"), float("nan")
    return FitResult(
        model="torque-converter", param_names=["theta1", "theta8"],
        theta={"theta1": 1.5, "theta8": -2.9}, free=["theta1", "theta8"],
        state_names=["engine_speed"], measured=["engine_speed"],
        q0={"s": {"engine_speed": 0.4}}, cost=inf, cost_start=2.0, grad_norm=nan,
        iterations=3, nfev=4, status="failed", message="diverged", optimizer="gauss-newton",
        scales={"speed_rpm": 5000.0}, fit={"validate": {"s": {"engine_speed": -inf}}},
        metrics={"validate": {"s": {"engine_speed": {"fit": -inf, "rmse": inf, "unit": "rpm",
                                                     "acf1": nan}}}},
        ci={"theta1": [1.0, 2.0], "theta8": [-inf, inf]}, std={"theta1": 0.25, "theta8": inf},
        noise_std={"engine_speed": nan}, init={"stage_b": None}, options={"measured": None},
        cost_history=np.array([2.0, inf]))


def _same(a, b, where="result"):
    """Equal, NaN equal to NaN, a float never loaded as None or int."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{i}]")
    elif isinstance(a, float):
        assert type(b) is float, f"{where}: {b!r}"
        assert (np.isnan(a) and np.isnan(b)) or a == b, f"{where}: {a!r} != {b!r}"
    else:
        assert a == b, where


def test_fitresult_round_trip_keeps_inf_and_nan(tmp_path):
    """result.json holds inf / NaN as null (JSON has neither); load() gives them back
    from the .npz, exactly: a std stays inf, a CI [-inf, inf], a fit % -inf."""
    from dataclasses import fields

    from shiftlab.identify.result import ARRAY_FIELDS

    r = _nonfinite_result()
    path = r.save(tmp_path / "res")
    d = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert d["std"]["theta8"] is None and d["ci"]["theta8"] == [None, None]
    assert d["fit"]["validate"]["s"]["engine_speed"] is None and d["cost"] is None
    r2 = FitResult.load(path)
    for f in fields(FitResult):
        if f.name not in ARRAY_FIELDS:
            _same(getattr(r, f.name), getattr(r2, f.name), f.name)
    np.testing.assert_array_equal(r2.cost_history, r.cost_history)
    assert f"{r2.std['theta8']:.3g}" == "inf"
    assert r2.to_frame().equals(r.to_frame())
    r3 = FitResult.load(r2.save(tmp_path / "again"))  # and again: nothing drifts
    _same(r2.metrics, r3.metrics)
    _same(r2.ci, r3.ci)


def test_fitresult_without_the_record_restores_nulls_from_context(tmp_path):
    """A result.json from before the .npz record (or copied alone): its nulls become the
    floats they stand for, never None; nulls that are no numbers stay None."""
    path = _nonfinite_result().save(tmp_path / "res")
    path.with_suffix(".npz").unlink()
    r = FitResult.load(path)
    assert r.std["theta8"] == np.inf and r.ci["theta8"] == [-np.inf, np.inf]
    assert r.fit["validate"]["s"]["engine_speed"] == -np.inf
    m = r.metrics["validate"]["s"]["engine_speed"]
    assert m["fit"] == -np.inf and m["rmse"] == np.inf and np.isnan(m["acf1"])
    assert np.isnan(r.noise_std["engine_speed"]) and np.isnan(r.cost)
    assert r.options["measured"] is None and r.init["stage_b"] is None
    assert r.std["theta1"] == 0.25 and r.ci["theta1"] == [1.0, 2.0]


def test_metrics_on_known_inputs():
    y = np.sin(np.linspace(0, 6, 200))
    assert nrmse_fit(y, y) == pytest.approx(100.0)
    assert nrmse_fit(y, np.full_like(y, y.mean())) == pytest.approx(0.0)
    assert nrmse_fit(y, y + 0.1 * (y - y.mean())) == pytest.approx(90.0)
    assert nrmse_fit(y, np.full_like(y, np.nan)) == -np.inf
    assert rmse_physical(np.zeros(10), np.full(10, 1e-3), "engine_speed", SC) == pytest.approx(5.0)
    assert rmse_physical(np.zeros(10), np.full(10, 1e-2), "propshaft_torque", SC) == \
        pytest.approx(5.0)


# --- CLI -----------------------------------------------------------------------------


def _run(args):
    from typer.testing import CliRunner

    from shiftlab.cli import app, expand_multi_value

    return CliRunner().invoke(app, expand_multi_value(args))


@pytest.fixture(scope="module")
def plant_files(tmp_path_factory):
    from shiftlab.data import write_experiment
    from shiftlab.plant import ensemble

    d = tmp_path_factory.mktemp("shifts")
    return [str(write_experiment(e, d / f"{e.name}.csv")) for e in ensemble(3, seed=0)]


def test_cli_end_to_end(plant_files, tmp_path):
    out = tmp_path / "out"
    r = _run(["identify", "--model", "torque-converter", "--train", *plant_files[:2],
              "--validate", plant_files[2], "--out", str(out), "--max-iter", "5",
              "--optimizer", "lbfgsb"])
    assert r.exit_code == 0, r.output
    d = json.loads((out / "result.json").read_text())
    for k in ("model", "theta", "fit", "cost", "iterations", "status", "scales"):
        assert k in d
    assert d["model"] == "torque-converter" and len(d["theta"]) == 18
    assert set(d["fit"]["train"]) == {"shift_000.csv", "shift_001.csv"}
    assert set(d["fit"]["validate"]["shift_002.csv"]) == {"engine_speed", "turbine_speed"}
    assert (out / "result.npz").exists()
    # refuses to overwrite without --force
    r = _run(["identify", "--train", plant_files[0], "--out", str(out), "--max-iter", "1"])
    assert r.exit_code != 0 and "--force" in r.output


@pytest.mark.parametrize("args", [
    ["--model", "torque-converter", "--train", "missing.csv"],
    ["--model", "gearbox", "--train", "missing.csv"],
])
def test_cli_bad_input_one_line(args, tmp_path):
    r = _run(["identify", *args, "--out", str(tmp_path / "o")])
    assert r.exit_code != 0
    lines = [x for x in r.output.strip().splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), r.output
    assert "Traceback" not in r.output


def test_options_from_toml(tmp_path):
    from shiftlab.config import load_section
    from shiftlab.errors import ConfigError
    from shiftlab.identify import IdentifyOptions

    p = tmp_path / "run.toml"
    p.write_text('[identify]\nmodel = "combined"\noptimizer = "cg"\nmax_iter = 7\n'
                 'bounds = { theta1 = [-10, 0] }\n')
    o = load_section(p, "identify", IdentifyOptions)
    assert (o.model, o.optimizer, o.max_iter, o.bounds) == ("combined", "cg", 7,
                                                            {"theta1": [-10, 0]})
    p.write_text('[identify]\noptimiser = "cg"\n')
    with pytest.raises(ConfigError, match="optimizer"):
        load_section(p, "identify", IdentifyOptions)


# --- per-shift nuisance gains (ECU engine-torque bias) -------------------------------


def gain_experiments(model, theta, gains, seed=0, t0=-0.5):
    """Shifts whose *recorded* engine torque is the applied one divided by ``gains``."""
    from shiftlab.identify import InputGainModel

    E = len(gains)
    t = np.arange(K) * DT + t0
    u = shift_inputs(model, t - t0, E, seed)
    q0 = np.hstack([initial_states(model, E, seed), np.asarray(gains, float)[:, None]])
    st = shiftlab.simulate(InputGainModel(model), theta, q0, t, u).raise_if_invalid().states
    exps = []
    for e in range(E):
        ch = {SIGNAL_SOURCES[n][0]: Experiment.denormalize(n, u[e, :, j], SC)
              for j, n in enumerate(model.input_names)}
        for j, n in enumerate(model.state_names):
            ch[SIGNAL_SOURCES[n][0]] = Experiment.denormalize(n, st[e, :, j], SC)
        exps.append(Experiment(t, ch, name=f"gain_{e}"))
    return exps


def test_nuisance_default_and_pre_window_calibration_uses_no_future():
    from shiftlab.identify import validation

    m = TorqueConverter()
    th = m.nominal_theta()
    exps = gain_experiments(m, th, [1.0, 1.0, 1.08])
    prob = IdentificationProblem(m, exps[:2])
    assert prob.nuisance == ("engine_torque",) and prob.model.state_names[-1] == \
        "engine_torque_gain"
    assert IdentificationProblem(m, exps[:1]).nuisance == ()  # one shift: pure θ scale
    v = validation(prob, th, exps[2:])
    g = v["gains"][0, 0]
    assert 1.05 < g < 1.09, g  # from t < 0 only, at the true θ (prior shrinks it a bit)
    assert v["metrics"]["gain_2"]["engine_speed"]["fit"] > \
        v["metrics_plain"]["gain_2"]["engine_speed"]["fit"]
    # corrupt everything at t >= 0: the calibrated gain must not move
    e = exps[2]
    ch = {k: np.where(e.time >= 0, 0.5 * x, x) for k, x in e.channels.items()}
    v2 = validation(prob, th, [Experiment(e.time, ch, name="gain_2")])
    assert v2["gains"][0, 0] == pytest.approx(g, rel=1e-9)


@pytest.mark.slow
def test_nuisance_training_gains_normalized_and_tracked():
    m = TorqueConverter()
    th = m.nominal_theta()
    gains = np.array([1.06, 0.95, 1.0, 0.99])
    exps = gain_experiments(m, th, gains, seed=2)
    prob = IdentificationProblem(m, exps, nuisance_weight=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(prob, theta0=th, optimizer=GaussNewton(max_iter=40), covariance=False)
    g = r.q0_array[:, 2]
    assert abs(np.sum(np.log(g))) < 1e-4  # Σ log g = 0 (the prior's symmetric point)
    ratio = gains / np.exp(np.mean(np.log(gains)))  # truth, normalized the same way
    np.testing.assert_allclose(g, ratio, rtol=2e-3)
    assert set(r.nuisance["train"]) == {e.name for e in exps}


def test_residual_form_is_the_cost_and_its_gradient():
    """Gauss-Newton takes J and its gradient as ½‖r‖² and Jᵀr of the weighted residuals
    (no adjoint program): they equal the cost and adjoint gradient (data, per-shift gain
    prior, stability penalty, R0 and R̄ terms) to rounding."""
    from shiftlab import plant
    from shiftlab.identify.fit import Variables
    from shiftlab.models import Combined

    shifts = plant.ensemble(3, seed=0)
    tc = TorqueConverter()
    cases = [(Combined(), {}), (tc, {}), (tc, {"Q": np.array([[1.0, 0.5], [0.5, 1.0]])}),
             (tc, {"estimate_q0": "all"})]
    for model, kw in cases:
        prob = IdentificationProblem(model, shifts, R0=0.5, **kw)
        th0 = model.nominal_theta()
        q0 = prob.initial_states(th0)
        Rbar = np.diag(1e-2 / np.maximum(np.abs(th0), 1e-3) ** 2)
        v = Variables(prob, th0, q0, prob.cost(theta_ref=1.1 * th0, Rbar=Rbar))
        assert v.stability is not None or model.name != "combined"
        z = v.pack(th0, q0) + 0.01 * np.random.default_rng(0).standard_normal(v.size)
        f, g = v.fun_grad(z)
        f2, g2 = v.residual_fun_grad(z)
        r, _ = v.residuals(z)
        assert abs(f2 - f) <= 1e-13 * abs(f) and abs(0.5 * r @ r - f) <= 1e-13 * abs(f)
        assert abs(v.residual_fun(z) - v.fun(z)) <= 1e-13 * abs(f)
        if v._gpos.size:  # a per-shift gain ≤ 0 is outside the model, for both forms
            th_z, q_z = v.unpack(z)
            q_z[0, prob.gain_idx] = -0.5
            zg = v.pack(th_z, q_z)
            assert v.residual_fun(zg) == np.inf == v.fun(zg)
        np.testing.assert_allclose(g2, g, rtol=0, atol=1e-12 * np.abs(g).max())
    # outside the valid region (turbine speed < 0 at the start): refused as the cost is
    prob = IdentificationProblem(tc, shifts, estimate_q0="none", nuisance=())
    q0 = prob.initial_states(tc.nominal_theta())
    q0[:, 1] = -0.05
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(prob, theta0=tc.nominal_theta(), q0=q0, covariance=False)
    assert r.status == "invalid_start" and not np.isfinite(r.cost)
    v = Variables(prob, tc.nominal_theta(), q0, prob.cost())
    z = v.pack(tc.nominal_theta(), q0)
    assert v.residual_fun(z) == np.inf == v.fun(z)


def test_sensitivity_program_is_jacfwd_of_the_simulation():
    """The forward-sensitivity scan (one program for Gauss-Newton's cost, Jacobian and
    trajectories) gives predict()'s states and jax.jacfwd's derivatives of them, in
    float64 to 1e-12, and flags an invalid shift with its states NaN from there on."""
    import jax

    from shiftlab import plant
    from shiftlab.identify.problem import sensitivities
    from shiftlab.integrate import forward_states, make_step
    from shiftlab.models import Combined

    shifts = plant.ensemble(2, seed=3)
    for model in (TorqueConverter(), Combined()):
        prob = IdentificationProblem(model, shifts, nuisance=())
        th = model.nominal_theta() * (1 + 0.05 * np.random.default_rng(1).standard_normal(
            model.n_params))
        q0 = prob.initial_states(th)
        qs, ok, jt, jq = sensitivities(prob, th, q0)
        assert ok.all()
        np.testing.assert_allclose(qs, prob.predict(th, q0), rtol=1e-13, atol=1e-15)
        step, meas = make_step(model.rhs), list(prob.meas_idx)
        h = np.diff(prob.t)

        def y(theta, q, step=step, u=prob.u, h=h, meas=meas):
            return forward_states(step, theta, q, u, h)[..., meas]

        ref_t, ref_q = jax.jacfwd(y, argnums=(0, 1))(th, q0)  # (E,K,m,p), (E,K,m,E,n)
        ref_q = np.stack([np.asarray(ref_q)[e, :, :, e] for e in range(q0.shape[0])])
        for a, b in ((jt, ref_t), (jq, ref_q)):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())
    q0[1, 1] = -0.05  # shift 1 starts with a negative turbine speed: invalid
    qs, ok, _, _ = sensitivities(prob, th, q0)
    assert ok.tolist() == [True, False] and np.isnan(qs[1]).all() and np.isfinite(qs[0]).all()


def test_gauss_newton_fit_lowers_few_programs_and_none_on_new_values():
    """A default (Gauss-Newton) fit of shapes not seen before lowers the equation-error
    regressors, the sensitivity scan (cost, Jacobian and trajectories in one) and the
    stability report's point Jacobians: no per-shape staging programs, no separate cost
    or simulation program.  A second fit on other data of the same shapes lowers none."""
    m = TorqueConverter()
    t = np.arange(177) * 0.013  # a grid no other test uses: every program is new

    def experiments(seed):  # simulated before listening: data making lowers its own
        return model_experiments(m, m.nominal_theta(), E=2, seed=seed, t=t)[0]

    data = [experiments(0), experiments(1)]
    other = model_experiments(m, m.nominal_theta(), E=2, t=np.arange(171) * 0.013)[0]
    _fast_options()  # its one-time probe of the XLA options (run alone, this test's first)
    with lowered_programs() as lowered, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit(IdentificationProblem(m, data[0], nuisance=()), covariance=False)
        first = list(lowered)
        lowered.clear()
        prob = IdentificationProblem(m, data[1], nuisance=())
        r = fit(prob, covariance=False)
        again = list(lowered)
        # a line-search fit uses the adjoint: it compiles no sensitivity scan
        fit(IdentificationProblem(m, other, nuisance=()), covariance=False,
            optimizer=LBFGSB(max_iter=3))
    assert "jit(sensitivity_scan)" not in lowered[len(again):]
    lowered = again
    # the training states are the last residual evaluation's: those of predict()
    np.testing.assert_allclose(r.train_states, prob.predict(r.theta_array, r.q0_array),
                               rtol=1e-13, atol=1e-15)
    # the scan and the regressors are new for this grid; the point Jacobians' shape
    # (stability points) may have been compiled by an earlier test
    assert {"jit(_phi)", "jit(sensitivity_scan)"} <= set(first) <= {
        "jit(_phi)", "jit(sensitivity_scan)", "jit(rhs)"} and len(first) == len(set(first))
    assert lowered == [] and np.isfinite(r.cost)


def test_torque_path_refit_shares_the_outer_fits_programs(monkeypatch):
    """The equation-error start's eq. (4) refit runs on the outer problem's model (the
    converter rows frozen): a Combined fit lowers one sensitivity scan and one stability
    Jacobian (the program caches emptied first), not a second set for a sub-model."""
    from shiftlab import plant
    from shiftlab.identify import problem as problem_mod
    from shiftlab.identify import stability as stability_mod
    from shiftlab.models import Combined

    monkeypatch.setattr(problem_mod, "_SENS_CACHE", {})
    monkeypatch.setattr(stability_mod, "_PENALTY_PROGRAMS", {})
    shift = plant.ensemble(1, seed=4)[0]
    t = shift.time[::2][:57]  # 50 Hz
    exp = Experiment(t, {k: np.interp(t, shift.time, v) for k, v in shift.channels.items()},
                     name="refit")
    with lowered_programs() as lowered, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(IdentificationProblem(Combined(), [exp]), covariance=False)
    assert "eq. (4) output-error fit" in r.init["stage_b_refine"]
    assert lowered.count("jit(sensitivity_scan)") == 1, lowered
    assert lowered.count("jit(res_and_jac)") == 1, lowered


def test_pre_window_gains_train_as_validation_calibrates_and_are_differentiated():
    """nuisance_fit="pre_window": training sets each shift's gain by the validation's
    pre-command-window calibration at every θ (a converged minimizer of the window's
    cost), chained through the rule's hidden start torques; the cost's gradient and the
    residual Jacobian include ∂g/∂θ (central differences), and a training shift
    validated scores exactly its training fit."""
    from shiftlab import plant
    from shiftlab.adjoint import central_difference, rel_error
    from shiftlab.errors import ConfigError
    from shiftlab.identify import validation
    from shiftlab.identify.fit import Variables
    from shiftlab.models import Combined

    shifts = plant.ensemble(3, seed=0)
    m = Combined()
    prob = IdentificationProblem(m, shifts, nuisance_fit="pre_window", stability="none")
    gi = prob.gain_idx
    assert prob.follow_idx == prob.rule_idx + gi and not prob.q0_mask.any()
    th = m.nominal_theta() * (1 + 0.05 * np.random.default_rng(3).standard_normal(38))
    q0 = prob.initial_states(th)
    vals, d = prob.followed_states(th, q0)
    g = vals[:, -1]
    assert np.ptp(g) > 0.01  # the gains differ between shifts
    # each gain minimizes its window's cost: ½‖√(hQ)(ŷ − y)‖² over t < 0 + the prior
    K = int(np.sum(prob.t < 0))
    sw = np.sqrt(np.diag(prob.Q) * np.median(np.diff(prob.t)))
    c = prob.nuisance_weight / 3 / prob.nuisance_sigma ** 2
    q = q0.copy()
    q[:, prob.rule_idx] = vals[:, :2]

    def window_cost(e, eta):
        qq = q.copy()
        qq[e, gi] = np.exp(eta)
        yh = prob.predict(th, qq)[e, :K][:, prob.meas_idx]
        return 0.5 * np.sum(((yh - prob.y[e, :K]) * sw) ** 2) + 0.5 * c * eta ** 2

    for e in range(3):
        eta = np.log(g[e])
        f0, fp, fm = (window_cost(e, eta + s) for s in (0.0, 1e-4, -1e-4))
        assert f0 <= min(fp, fm) and abs(fp - fm) / 2e-4 <= 1e-6 * (fp + fm - 2 * f0) / 1e-8

    def followed(t):
        return prob.followed_states(t, q0)[0]

    for k in (8, 20, 30):  # θ9 (engine torque), θ21, θ31 (torque path, via the rule)
        e = np.eye(38)[k] * 1e-6 * abs(th[k])
        fd = (followed(th + e) - followed(th - e)) / (2 * e[k])
        np.testing.assert_allclose(d[:, :, k], fd, rtol=1e-5, atol=1e-9)
    v = Variables(prob, th, q0, prob.cost())
    assert v.size == int(prob.free.sum())  # neither gains nor start torques are variables
    z = v.pack(th, q0)
    f, grad = v.fun_grad(z)
    idx = [8, 20, 30]
    fd = central_difference(lambda dz: v.fun(z + np.eye(z.size)[idx].T @ dz),
                            np.zeros(len(idx)), rel_step=1e-6)
    assert rel_error(grad[idx], fd) <= 1e-6
    r0, Jr = v.residuals(z)
    assert rel_error(Jr.T @ r0, grad) <= 1e-8
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = fit(prob, theta0=th, optimizer=GaussNewton(max_iter=3), covariance=False)
    th_hat = res.theta_vector()
    val = validation(prob, th_hat, shifts)
    np.testing.assert_allclose(val["q0"], res.q0_array, rtol=1e-12, atol=1e-14)
    for e in shifts:
        for ch, mtr in val["metrics"][e.name].items():
            assert mtr["fit"] == pytest.approx(res.fit["train"][e.name][ch], abs=1e-9)
    with pytest.raises(ConfigError, match=r"needs `estimate_q0 = \"rule\"` \(got \"none\"\)"):
        IdentificationProblem(m, shifts, nuisance_fit="pre_window", estimate_q0="none")
    with pytest.raises(ConfigError, match=r"\"auto\" resolves to \"unmeasured\" for one"):
        IdentificationProblem(m, shifts[:1], nuisance="engine_torque",
                              nuisance_fit="pre_window")
    with pytest.raises(ConfigError, match="`nuisance_fit` must be one of joint, pre_window"):
        IdentificationProblem(m, shifts, nuisance_fit="window")
    late = [Experiment(e.time + 1.0, e.channels, e.metadata, e.name) for e in shifts]
    with pytest.raises(ConfigError, match=r"these shifts have 0 \(they start 0\.7 s from the"):
        fit(IdentificationProblem(m, late, nuisance_fit="pre_window"), covariance=False,
            optimizer=GaussNewton(max_iter=1))
    vl = validation(prob, th_hat, late[:1])  # a held-out shift without a window: g = 1
    assert vl["gains"][0, 0] == 1.0 and "too short" in vl["calibration"][0]["note"]
    with pytest.warns(UserWarning, match="no per-shift gains"):
        IdentificationProblem(m, shifts[:1], nuisance_fit="pre_window")


def test_pre_window_gradient_of_the_converter_fit_from_its_start():
    """The converter's knife-edge fit (Fig. 2): the calibration converges there too, so
    the gradient through it matches central differences of the cost at the
    equation-error start."""
    from shiftlab import plant
    from shiftlab.adjoint import central_difference, rel_error
    from shiftlab.identify import start_point
    from shiftlab.identify.fit import Variables

    prob = IdentificationProblem(TorqueConverter(), plant.ensemble(4, seed=0),
                                 nuisance_fit="pre_window")
    th, _ = start_point(prob, via_residuals=True)
    q0 = prob.initial_states(th)
    v = Variables(prob, th, q0, prob.cost())
    z = v.pack(th, q0)
    _, grad = v.fun_grad(z)
    fd = central_difference(v.fun, z, rel_step=1e-6)
    assert rel_error(grad, fd) <= 1e-6


def test_identify_files_names_both_files_of_one_name(tmp_path):
    from shiftlab import plant
    from shiftlab.data import write_experiment
    from shiftlab.errors import ConfigError
    from shiftlab.identify.api import identify_files

    e = plant.ensemble(1, seed=2)[0]
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    fa = write_experiment(e, tmp_path / "a" / "s.csv")
    fb = write_experiment(e, tmp_path / "b" / "s.csv")
    with pytest.raises(ConfigError, match=r"a/s.csv and .*b/s.csv share the file name `s.csv`"):
        identify_files([fa, fb])


def test_rule_start_trains_as_validation_starts_and_is_differentiated():
    """estimate_q0="rule" (the default for >= 2 shifts): the unmeasured q0 are the
    first-sample rule's at every θ (what validation uses), and the cost's gradient and
    the residual Jacobian include ∂q_u/∂θ (checked against central differences)."""
    from shiftlab import plant
    from shiftlab.adjoint import central_difference, rel_error
    from shiftlab.identify.fit import Variables
    from shiftlab.models import Combined

    shifts = plant.ensemble(3, seed=0)
    m = Combined()
    assert IdentificationProblem(m, shifts).estimate_q0 == "rule"
    assert IdentificationProblem(m, shifts[:1]).estimate_q0 == "unmeasured"
    prob = IdentificationProblem(m, shifts, nuisance=(), stability="none")
    th = m.nominal_theta() * (1 + 0.05 * np.random.default_rng(3).standard_normal(38))
    qu, dq = prob.rule_states(th)
    ri = prob.rule_idx
    assert ri == [3, 4]
    np.testing.assert_allclose(qu, prob.initial_states(th)[:, ri], rtol=1e-12, atol=1e-14)
    for k in (20, 25, 35):  # θ21, θ26, θ36: the torque rows the rule solves
        e = np.eye(38)[k] * 1e-6 * abs(th[k])
        fd = (prob.initial_states(th + e)[:, ri] - prob.initial_states(th - e)[:, ri]) / (
            2 * e[k])
        np.testing.assert_allclose(dq[:, :, k], fd, rtol=1e-6, atol=1e-9)
    v = Variables(prob, th, prob.initial_states(th), prob.cost())
    assert v.size == int(prob.free.sum())  # no q0 among the variables
    z = v.pack(th, prob.initial_states(th))
    f, g = v.fun_grad(z)
    idx = [20, 25, 30, 35]
    fd = central_difference(lambda d: v.fun(z + np.eye(z.size)[idx].T @ d),
                            np.zeros(len(idx)), rel_step=1e-6)
    assert rel_error(g[idx], fd) <= 1e-6
    r0, Jr = v.residuals(z)
    h = 1e-6
    for k in idx:
        dz = np.eye(z.size)[k] * h
        fdr = (v.residuals(z + dz)[0] - v.residuals(z - dz)[0]) / (2 * h)
        assert rel_error(Jr[:, k], fdr) <= 1e-6
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = fit(prob, theta0=th, optimizer=GaussNewton(max_iter=5), covariance=False)
    th_hat = res.theta_vector()
    np.testing.assert_allclose(res.q0_array, prob.initial_states(th_hat), rtol=1e-12,
                               atol=1e-14)
    np.testing.assert_allclose(res.train_states,
                               prob.predict(th_hat, prob.initial_states(th_hat)),
                               rtol=1e-10, atol=1e-12)


def test_cli_nuisance_fit_pre_window(tmp_path):
    """``shiftlab identify --nuisance-fit pre_window``: result.json says how the gains
    were set; a bad value is a clear error; the default leaves identify checkpoints'
    fingerprint as it was before the option."""
    import dataclasses

    from shiftlab import plant
    from shiftlab.data import write_experiment
    from shiftlab.errors import ConfigError
    from shiftlab.identify.api import LATER_OPTIONS
    from shiftlab.identify.options import IdentifyOptions
    from test_cli_e2e import run

    files = [write_experiment(e, tmp_path / f"{e.name}.csv")
             for e in plant.ensemble(3, seed=4)]
    out = tmp_path / "fit"
    run("identify", "--train", *files[:2], "--validate", files[2], "--out", out,
        "--nuisance-fit", "pre_window", "--max-iter", 5, "--json")
    res = json.loads((out / "result.json").read_text())
    assert res["nuisance"]["fit"] == "pre_window"
    assert res["nuisance"]["protocol"].startswith("training and validation alike")
    assert set(res["fit"]["train"]) == {"shift_000.csv", "shift_001.csv"}
    bad = run("identify", "--train", *files[:2], "--out", tmp_path / "bad",
              "--nuisance-fit", "window", ok=False)
    assert bad.exit_code != 0 and "Traceback" not in bad.output
    assert "nuisance_fit" in bad.output and "pre_window" in bad.output
    one = run("identify", "--train", files[0], "--out", tmp_path / "one",
              "--nuisance-fit", "pre_window", ok=False)  # one shift: no gains to calibrate
    assert one.exit_code != 0 and "Traceback" not in one.output
    assert "has none (1 training shift(s)" in one.output
    with pytest.raises(ConfigError, match="nuisance_fit"):
        IdentifyOptions(nuisance_fit="both")
    assert dataclasses.asdict(IdentifyOptions())["nuisance_fit"] == LATER_OPTIONS[
        "nuisance_fit"]


def test_training_shifts_are_validated_as_held_out_ones():
    """With per-shift estimates (the joint gains), result.fit has "train_validated": the
    training shifts scored as a new shift would be; a large gap to "train" is warned."""
    from shiftlab import plant
    from shiftlab.identify.fit import _warn_train_validated

    shifts = plant.ensemble(3, seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(IdentificationProblem(TorqueConverter(), shifts),
                optimizer=GaussNewton(max_iter=5), covariance=False)
        rp = fit(IdentificationProblem(TorqueConverter(), shifts, nuisance_fit="pre_window"),
                 optimizer=GaussNewton(max_iter=2), covariance=False)
    assert set(r.fit["train_validated"]) == set(r.fit["train"])
    assert "train_validated" not in rp.fit  # nothing estimated per shift: train is it
    prob = IdentificationProblem(TorqueConverter(), shifts)
    ch = prob.measured[0]
    m = {"train": {"a": {ch: {"fit": 90.0}}, "b": {ch: {"fit": 88.0}}},
         "train_validated": {"a": {ch: {"fit": 70.0}}, "b": {ch: {"fit": -50.0}}}}
    for c in prob.measured[1:]:  # the other channel generalizes
        for split in m:
            m[split]["a"][c] = m[split]["b"][c] = {"fit": 80.0}
    warn = []
    _warn_train_validated(m, prob, warn)
    assert len(warn) == 1 and f"{ch} 10.0 % (median) against 89.0 %" in warn[0]
    assert "estimated gains" in warn[0] and 'nuisance_fit = "pre_window"' in warn[0]
    assert "estimate_q0" not in warn[0]  # its start values are not estimated
    m["train_validated"]["a"][ch] = m["train_validated"]["b"][ch] = {"fit": -np.inf}
    warn = []
    _warn_train_validated(m, prob, warn)  # diverged: said so, not "-inf %"
    assert f"{ch} diverged (median) against 89.0 %" in warn[0] and "inf" not in warn[0]
    m["train_validated"] = m["train"]
    warn = []
    _warn_train_validated(m, prob, warn)
    assert warn == []


def test_cli_geodesic_switch(tmp_path):
    """``--no-geodesic`` runs plain Levenberg-Marquardt (the same fit as
    ``GaussNewton(geodesic=False)`` in Python) and result.json records the choice; a
    non-boolean TOML value is a clear error; checkpoints of the plain steps (all before the
    option) keep their fingerprint under --no-geodesic only."""

    from shiftlab import plant
    from shiftlab.config import load_section
    from shiftlab.data import load_shift_file, write_experiment
    from shiftlab.errors import ConfigError
    from shiftlab.identify.api import LATER_OPTIONS
    from shiftlab.identify.options import IdentifyOptions
    from test_cli_e2e import run

    files = [write_experiment(e, tmp_path / f"{e.name}.csv")
             for e in plant.ensemble(2, seed=4)]
    costs = {}
    for flag in ("--geodesic", "--no-geodesic", None):
        out = tmp_path / str(flag)
        run("identify", "--train", *files, "--out", out, "--max-iter", 4,
            *([flag] if flag else []), "--json")
        res = json.loads((out / "result.json").read_text())
        assert res["options"]["geodesic"] is (flag == "--geodesic")  # auto: plain for 2
        costs[flag] = res["cost"]
    assert costs["--geodesic"] != costs["--no-geodesic"] == costs[None]
    out = tmp_path / "one"  # auto on one training file: the geodesic steps
    run("identify", "--train", files[0], "--out", out, "--max-iter", 2, "--json")
    assert json.loads((out / "result.json").read_text())["options"]["geodesic"] is True
    prob = IdentificationProblem(TorqueConverter(), [load_shift_file(f) for f in files])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = fit(prob, optimizer=GaussNewton(max_iter=4, geodesic=False),
                    covariance=False)
    assert plain.cost == pytest.approx(costs["--no-geodesic"], rel=1e-9)
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[identify]\ngeodesic = "yes"\n')
    with pytest.raises(ConfigError, match="geodesic"):
        load_section(cfg, "identify", IdentifyOptions)
    # "auto" resolves to the steps taken before the option existed (plain) for an
    # ensemble: its older checkpoints resume under the default; a one-shift one needs
    # --no-geodesic
    assert IdentifyOptions().geodesic == "auto" and LATER_OPTIONS["geodesic"] is False


def test_geodesic_auto_resolves_by_the_number_of_shifts():
    """``geodesic = "auto"``: geodesic steps on one shift, plain LM on an ensemble; fit()'s
    default optimizer follows the same rule; anything else is a clear error."""
    from shiftlab.errors import ConfigError
    from shiftlab.identify.optimizers import resolve_geodesic
    from shiftlab.identify.options import IdentifyOptions

    assert resolve_geodesic("auto", 1) is True
    assert resolve_geodesic("auto", 10) is False
    assert resolve_geodesic(True, 10) is True and resolve_geodesic(False, 1) is False
    with pytest.raises(ConfigError, match="geodesic"):
        resolve_geodesic("yes", 3)
    with pytest.raises(ConfigError, match="geodesic"):
        IdentifyOptions(geodesic=1)
    from shiftlab import plant

    two = plant.ensemble(2, seed=4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for shifts, geo in ((two, False), (two[:1], True)):  # fit()'s default optimizer
            r = fit(IdentificationProblem(TorqueConverter(), shifts), covariance=False,
                    train_validated=False)
            assert r.options["geodesic"] is geo


def test_cli_identify_expands_a_quoted_glob(tmp_path):
    """`--train "dir/*.csv"` (quoted: the shell left the pattern alone) is expanded, as
    `import` does; a pattern that matches nothing is named."""
    from shiftlab import plant
    from shiftlab.data import write_experiment
    from test_cli_e2e import run

    d = tmp_path / "shifts"
    d.mkdir()
    for e in plant.ensemble(2, seed=4):
        write_experiment(e, d / f"{e.name}.csv")
    run("identify", "--train", str(d / "*.csv"), "--out", tmp_path / "fit", "--max-iter", 2,
        "--json")
    res = json.loads((tmp_path / "fit" / "result.json").read_text())
    assert sorted(res["fit"]["train"]) == ["shift_000.csv", "shift_001.csv"]
    bad = run("identify", "--train", str(d / "*.parquet"), "--out", tmp_path / "no",
              ok=False)
    assert bad.exit_code == 1 and "*.parquet: pattern matches no files" in bad.output


def test_figures_name_the_model_and_what_the_numbers_are(tc_clean):
    """The convergence figure says which model and how many shifts (a run writes one per
    model, side by side in the report), states its outcome once, and labels both axes;
    Fig. 3's legend says its % is an NRMSE fit."""
    import matplotlib.pyplot as plt

    from shiftlab.identify import plots

    m, th, exps, _ = tc_clean
    r = fit(IdentificationProblem(m, exps, estimate_q0="all"), theta0=perturbed(th),
            optimizer=GaussNewton(max_iter=3), covariance=False)
    fig = plots.convergence(r)
    title = fig._suptitle.get_text()
    assert title.startswith(f"{r.model} model, 18 parameters, 3 training shifts")
    assert title.count(r.status) == 1
    assert all(a.get_xlabel() == "iteration" and a.get_ylabel() for a in fig.axes)
    plt.close(fig)
    fig = plots.fig3(r, exps[0])
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert labels[0] == "measured" and labels[1].startswith("model (NRMSE fit ")
    assert fig.axes[-1].get_xlabel() == "time since shift command [s]"
    plt.close(fig)


def test_identification_gradient_with_substeps_matches_central_differences(tc_clean):
    """IdentificationProblem(..., substeps=2): the gradient of its cost in the packed
    variables (θ and the estimated q0) equals central differences."""
    from shiftlab.adjoint import central_difference, rel_error
    from shiftlab.identify.fit import Variables

    m, th, exps, _ = tc_clean
    prob = IdentificationProblem(m, exps, estimate_q0="all", substeps=2)
    assert prob.substeps == 2
    th1 = perturbed(th, 5, rel=0.02)
    q0 = prob.initial_states(th1)
    v = Variables(prob, th1, q0, prob.cost())
    z = v.pack(th1, q0)
    _, grad = v.fun_grad(z)
    fd = central_difference(v.fun, z, rel_step=1e-6)
    assert rel_error(grad, fd) <= 1e-6, rel_error(grad, fd)


def test_a_fit_validated_later_scores_as_identify_validate_does(tmp_path):
    """`validate_files` on a result.json gives a held-out shift exactly the score
    `identify --validate` gave it (first-sample start, the engine-torque gain calibrated
    on its pre-command window with the fit's channel weights and prior; also for a
    pre_window fit, whose q0 rule "auto" resolved by the fit's shift count), names a
    training shift given as held-out, refuses a hand-edited θ by name, and says when an
    older result.json lacks its `setup`."""
    import json

    from shiftlab import plant
    from shiftlab.data import write_experiment
    from shiftlab.errors import DataError, ShiftlabError
    from shiftlab.identify.api import identify_files
    from shiftlab.identify.heldout import validate_files
    from shiftlab.identify.options import IdentifyOptions

    files = [write_experiment(e, tmp_path / f"s{i}.csv")
             for i, e in enumerate(plant.ensemble(4, seed=1))]
    for nf in ("joint", "pre_window"):
        fit = tmp_path / f"fit_{nf}"
        res = identify_files(files[:3], files[3:], out=fit, options=IdentifyOptions(
            max_iter=2 if nf == "joint" else 1, nuisance_fit=nf))
        assert res.nuisance["inputs"] == ["engine_torque"]  # the calibration is exercised
        v = validate_files(fit, [files[3], files[0]], out=tmp_path / f"val_{nf}")
        for c, f in res.fit["validate"]["s3.csv"].items():
            assert v["validate"]["s3.csv"][c] == pytest.approx(f, abs=1e-9), (nf, c)
        assert v["gains"]["s3.csv"]["engine_torque"] == pytest.approx(
            res.nuisance["validate"]["s3.csv"]["engine_torque"], rel=1e-12)
    assert any("s0.csv has the same data as the fit's training shift" in w
               for w in v["warnings"])
    saved = json.loads((tmp_path / "val_pre_window" / "validation.json").read_text())
    assert saved["validate"]["s3.csv"] == pytest.approx(v["validate"]["s3.csv"])
    assert (tmp_path / "val_pre_window" / "validation_s3.csv.png").stat().st_size > 10_000
    with pytest.raises(ShiftlabError, match="validation.json already exists; pass --force"):
        validate_files(fit, [files[3]], out=tmp_path / "val_pre_window")
    validate_files(fit, [files[2]], out=tmp_path / "val_pre_window", force=True)
    assert sorted(f.name for f in (tmp_path / "val_pre_window").glob("*.png")) == [
        "validation_s2.csv.png"]  # the earlier run's figures are not taken for this one's
    with pytest.raises(DataError, match="holds a validation .validation.json., not a fit"):
        validate_files(tmp_path / "val_pre_window", [files[3]])
    d = json.loads((fit / "result.json").read_text())
    shaky = json.loads(json.dumps(d))
    shaky["stability"] = {"blocks": [{"states": ["engine_speed"], "max_real_eig_1_s": 6.5}]}
    (fit / "result.json").write_text(json.dumps(shaky))
    said = validate_files(fit, [files[3]])
    assert any("unstable at its training states (max Re λ = +6.5 1/s)" in w
               for w in said["warnings"]) and said["notes"] == []
    bad = json.loads(json.dumps(d))
    bad["theta"]["theta5"] = "x"
    (fit / "result.json").write_text(json.dumps(bad))
    with pytest.raises(DataError, match="θ `theta5` is 'x', not a finite number"):
        validate_files(fit, [files[3]])
    del d["setup"]  # as written before the record
    (fit / "result.json").write_text(json.dumps(d))
    old = validate_files(fit, [files[3]])
    assert any("predates its `setup` record" in w for w in old["warnings"])
    d["options"]["from_the_future"] = 1
    (fit / "result.json").write_text(json.dumps(d))
    with pytest.raises(DataError, match="options from_the_future are not ones this"):
        validate_files(fit, [files[3]])


def test_a_long_record_is_said_to_be_fitted_whole(tmp_path):
    """A shift file holding seconds of steady driving around its shift is fitted whole;
    identify and validate say so (and how to cut the window), a shift-sized one is not."""
    from shiftlab import plant
    from shiftlab.data import write_experiment
    from shiftlab.identify.api import load_shifts

    long_, short = (plant.ensemble(1, seed=0, t_before=0.5, t_after=a)[0] for a in (3.0, 0.9))
    _, said = load_shifts([write_experiment(long_, tmp_path / "long.csv"),
                           write_experiment(short, tmp_path / "short.csv")])
    assert len(said) == 1 and "long.csv: its record runs -0.5 to 3 s" in said[0]
    assert "import --segment" in said[0]
