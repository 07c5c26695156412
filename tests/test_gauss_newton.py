"""Gauss-Newton/LM's geodesic acceleration (Transtrum & Sethna 2012) on small problems."""

import numpy as np
import pytest

from shiftlab.identify.arrow import DenseNormal, normal_matrix
from shiftlab.identify.optimizers import GaussNewton, Status


def quadratic_residuals(seed=0, m=7, n=3):
    """r(x) = c + A x + ½ [xᵀ B_i x]_i: its second directional derivative is [vᵀ B_i v]_i."""
    rng = np.random.default_rng(seed)
    c, A = rng.normal(size=m), rng.normal(size=(m, n))
    B = rng.normal(size=(m, n, n))
    B = B + B.transpose(0, 2, 1)

    def res(x):
        return (c + A @ x + 0.5 * np.einsum("i,kij,j->k", x, B, x),
                A + np.einsum("kij,j->ki", B, x))

    return res, B


def _rosenbrock():
    def res(x):
        return (np.array([10 * (x[1] - x[0] ** 2), 1 - x[0]]),
                np.array([[-20 * x[0], 10.0], [-1.0, 0.0]]))

    def f(x):
        r = res(x)[0]
        return 0.5 * float(r @ r)

    def fg(x):
        r, J = res(x)
        return 0.5 * float(r @ r), J.T @ r

    return res, f, fg


def test_acceleration_is_the_second_order_geodesic_correction():
    res, B = quadratic_residuals()
    x = np.array([0.3, -0.2, 0.5])
    r, J = res(x)
    N = DenseNormal(J)
    dH = N.diag()
    A = N.H + 1e-2 * np.diag(dH)
    v = -np.linalg.solve(A, J.T @ r) * 1e-2  # a short step: the correction is trusted
    a = GaussNewton(geodesic_alpha=1e9)._acceleration(lambda z: res(z)[0], x, r, J, N,
                                                      1e-2, dH, v)
    assert a is not None
    rvv = np.einsum("i,kij,j->k", v, B, v)
    np.testing.assert_allclose(a, -np.linalg.solve(A, J.T @ rvv), rtol=1e-6, atol=1e-14)


def test_untrusted_or_invalid_acceleration_falls_back_to_the_plain_step():
    res, _ = quadratic_residuals()
    x = np.zeros(3)
    r, J = res(x)
    N = DenseNormal(J)
    dH = N.diag()
    A = N.H + 1e-3 * np.diag(dH)
    v = -np.linalg.solve(A, J.T @ r) * 100  # a long step: ‖a‖ ≫ ‖v‖
    assert GaussNewton()._acceleration(lambda z: res(z)[0], x, r, J, N, 1e-3, dH, v) is None

    def invalid(z):
        return np.full(r.size, np.nan)

    assert GaussNewton()._acceleration(invalid, x, r, J, N, 1e-3, dH, v * 1e-4) is None


@pytest.mark.parametrize("geodesic", [True, False])
def test_rosenbrock_converges_and_counts_the_extra_evaluations(geodesic):
    res, f, fg = _rosenbrock()
    calls = []

    def counted(x):
        calls.append(1)
        return res(x)

    out = GaussNewton(max_iter=200, gtol=1e-10, geodesic=geodesic).minimize(
        f, fg, np.array([-1.2, 1.0]), residuals=counted)
    assert out.status == Status.CONVERGED
    np.testing.assert_allclose(out.x, [1.0, 1.0], atol=1e-8)
    # one Jacobian per iteration, and with the acceleration one residual per trial step,
    # counted in nfev (nfev - ngev: the trial steps' costs, plus as many residuals)
    extra = len(calls) - out.nit
    assert extra == ((out.nfev - out.ngev) // 2 if geodesic else 0)
    assert extra > 0 or not geodesic


@pytest.mark.parametrize("case", ["converter_gains", "converter_pre_window",
                                  "combined_priors"])
def test_residual_vector_equals_the_residuals_rows(case):
    """The geodesic probe's forward-only residuals are the Jacobian program's rows: data,
    gain prior (estimated or following θ), stability penalty, θ̄ and q0 priors, in the
    same order; a non-positive gain is invalid there as in the cost."""
    import warnings

    from shiftlab import plant
    from shiftlab.identify import IdentificationProblem, start_point
    from shiftlab.identify.fit import Variables
    from shiftlab.models import Combined, TorqueConverter

    ex = plant.ensemble(2, seed=3)
    if case == "converter_gains":
        prob = IdentificationProblem(TorqueConverter(), ex)
    elif case == "converter_pre_window":
        prob = IdentificationProblem(TorqueConverter(), ex, nuisance_fit="pre_window")
    else:
        prob = IdentificationProblem(Combined(), ex[:1], R0=1e-2, Rbar=1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        th, _ = start_point(prob)  # equation-error: the combined model's is unstable
    q0 = prob.initial_states(th)
    v = Variables(prob, th, q0, prob.cost(theta_ref=th * 1.01, Rbar=prob.Rbar * np.eye(th.size)
                                          if np.ndim(prob.Rbar) == 0 else prob.Rbar))
    rng = np.random.default_rng(0)
    z = v.pack(th, q0) + 0.01 * rng.standard_normal(v.size)
    if v.stability is not None:  # a θ where the penalty is active (the start is stable)
        for _ in range(50):
            zs = v.pack(th * (1 + 0.5 * rng.standard_normal(th.size)), q0)
            if v.stability.value(v.unpack(zs)[0]) > 0:
                z = zs
                break
    r_full = v.residuals(z)[0]
    np.testing.assert_allclose(v.residual_vector(z), r_full, rtol=1e-10, atol=1e-12)
    extra = r_full[prob.y.size:]
    assert extra.size and np.any(extra != 0)  # prior rows (gains; stability, θ̄, q0)
    if case == "combined_priors":
        assert np.any(v.stability.residual_rows(v.unpack(z)[0]) != 0)
    if case == "converter_gains":  # a gain pushed to ≤ 0: invalid, as residual_fun says
        bad = z.copy()
        bad[v.fi.size + v._gpos[0]] = -1e3
        assert not np.isfinite(v.residual_fun(bad))
        assert np.all(np.isnan(v.residual_vector(bad)))


class _Keep:
    """A checkpoint that keeps its saves in memory."""

    def __init__(self):
        self.saves = []

    def save(self, it, x, state):
        self.saves.append({"iteration": it, "x": np.array(x), "state": dict(state)})


@pytest.mark.parametrize("geodesic", [True, False])
def test_resume_takes_the_same_steps_and_refuses_the_other_kind(geodesic):
    from shiftlab.errors import ConfigError

    res, f, fg = _rosenbrock()
    x0 = np.array([-1.2, 1.0])
    whole = GaussNewton(max_iter=12, geodesic=geodesic).minimize(f, fg, x0, residuals=res)
    keep = _Keep()
    GaussNewton(max_iter=4, geodesic=geodesic, checkpoint=keep).minimize(
        f, fg, x0, residuals=res)
    assert keep.saves[-1]["state"]["geodesic"] is geodesic
    resumed = GaussNewton(max_iter=12, geodesic=geodesic, resume=keep.saves[-1]).minimize(
        f, fg, x0, residuals=res)
    np.testing.assert_array_equal(resumed.x, whole.x)
    with pytest.raises(ConfigError, match="geodesic"):
        GaussNewton(max_iter=12, geodesic=not geodesic, resume=keep.saves[-1]).minimize(
            f, fg, x0, residuals=res)


def test_trust_test_is_twice_as_strict_as_the_papers():
    """2‖a‖ ≤ α‖v‖ (D-scaled): for a quadratic residual ‖a‖ grows as ‖v‖², so the step
    scale where it flips is known; just below it the correction is used, just above not."""
    res, _ = quadratic_residuals(seed=2)
    x = np.array([0.1, 0.2, -0.3])
    r, J = res(x)
    N = DenseNormal(J)
    dH = N.diag()
    A = N.H + 1e-2 * np.diag(dH)
    v0 = -np.linalg.solve(A, J.T @ r) * 1e-3
    probe = lambda z: res(z)[0]  # noqa: E731
    gn = GaussNewton(geodesic_alpha=0.75)
    d = np.sqrt(dH)
    a0 = GaussNewton(geodesic_alpha=1e9)._acceleration(probe, x, r, J, N, 1e-2, dH, v0)
    ratio0 = 2 * np.linalg.norm(d * a0) / np.linalg.norm(d * v0)  # ∝ step scale
    s_flip = 0.75 / ratio0
    assert gn._acceleration(probe, x, r, J, N, 1e-2, dH, 0.99 * s_flip * v0) is not None
    assert gn._acceleration(probe, x, r, J, N, 1e-2, dH, 1.01 * s_flip * v0) is None


def _variables(case, arrow, monkeypatch):
    """Variables of a small problem of ``case``, with the Jacobian dense or an arrow."""
    import importlib
    import warnings

    from shiftlab import plant
    from shiftlab.identify import IdentificationProblem, start_point
    from shiftlab.models import Combined, TorqueConverter

    F = importlib.import_module("shiftlab.identify.fit")
    ex = plant.ensemble(3, seed=3)
    if case == "converter_gains":
        prob = IdentificationProblem(TorqueConverter(), ex)
    elif case == "combined_all_q0":  # every state of every shift free, and its gain
        prob = IdentificationProblem(Combined(), ex, estimate_q0="all", Rbar=1e-3)
    else:  # every prior: gains, stability, θ̄, q0
        prob = IdentificationProblem(Combined(), ex, R0=1e-2, Rbar=1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        th, _ = start_point(prob)
    q0 = prob.initial_states(th)
    monkeypatch.setattr(F, "ARROW_MIN_SHIFTS", 1 if arrow else 10 ** 9)
    v = F.Variables(prob, th, q0, prob.cost(theta_ref=th * 1.01))
    assert v.arrow == arrow
    return v, v.pack(th, q0) + 0.01 * np.random.default_rng(0).standard_normal(v.size)


@pytest.mark.parametrize("case", ["converter_gains", "combined_all_q0", "combined_priors"])
def test_the_arrow_jacobian_is_the_dense_one(case, monkeypatch):
    """Per-shift blocks + θ-only rows: the same matrix, products and damped LM solve as
    the dense Jacobian (the normal matrix never formed over every shift's columns)."""
    vd, z = _variables(case, False, monkeypatch)
    va, _ = _variables(case, True, monkeypatch)
    (r, J), (ra, Ja) = vd.residuals(z), va.residuals(z)
    np.testing.assert_array_equal(ra, r)
    Jd = Ja.toarray()
    np.testing.assert_array_equal(np.asarray(Ja), Jd)  # what a dense consumer sees
    np.testing.assert_allclose(Jd, J, rtol=0, atol=1e-14 * np.abs(J).max())
    assert np.count_nonzero(J[vd.problem.y.size:]) and Ja.shape == J.shape
    x = np.random.default_rng(1).standard_normal(J.shape[1])
    np.testing.assert_allclose(Ja @ x, J @ x, rtol=1e-12, atol=1e-12 * np.abs(J @ x).max())
    np.testing.assert_allclose(Ja.T @ r, J.T @ r, rtol=1e-12,
                               atol=1e-12 * np.abs(J.T @ r).max())
    Nd, Na = normal_matrix(J), normal_matrix(Ja)
    np.testing.assert_allclose(Na.diag(), Nd.diag(), rtol=1e-12)
    d = np.maximum(Nd.diag(), 1e-12 * Nd.diag().max())
    for mu in (1e-4, 1.0):
        xd = Nd.solve(mu, d, J.T @ r)
        np.testing.assert_allclose(Na.solve(mu, d, J.T @ r), xd, rtol=0,
                                   atol=1e-9 * np.abs(xd).max())


def test_gauss_newton_on_the_arrow_takes_the_dense_steps(monkeypatch):
    """The whole fit: the same iterates (to rounding) with either Jacobian."""
    import warnings

    from shiftlab.identify import fit

    out = []
    for arrow in (False, True):
        v, _ = _variables("combined_priors", arrow, monkeypatch)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out.append(fit(v.problem, optimizer=GaussNewton(max_iter=8), covariance=False,
                           train_validated=False))
    dense, arrow = out
    assert arrow.iterations == dense.iterations
    np.testing.assert_allclose(arrow.cost_history, dense.cost_history, rtol=1e-9)
    np.testing.assert_allclose(list(arrow.theta.values()), list(dense.theta.values()),
                               rtol=1e-7)
