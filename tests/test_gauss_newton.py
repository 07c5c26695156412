"""Gauss-Newton/LM's geodesic acceleration (Transtrum & Sethna 2012) on small problems."""

import numpy as np
import pytest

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


def test_acceleration_is_the_second_order_geodesic_correction():
    res, B = quadratic_residuals()
    x = np.array([0.3, -0.2, 0.5])
    r, J = res(x)
    H = J.T @ J
    dH = np.diag(H)
    A = H + 1e-2 * np.diag(dH)
    v = -np.linalg.solve(A, J.T @ r) * 1e-2  # a short step: the correction is trusted
    a = GaussNewton(geodesic_alpha=1e9)._acceleration(lambda z: res(z)[0], x, r, J, A,
                                                      dH, v)
    rvv = np.einsum("i,kij,j->k", v, B, v)
    np.testing.assert_allclose(a, -np.linalg.solve(A, J.T @ rvv), rtol=1e-6, atol=1e-14)


def test_untrusted_or_invalid_acceleration_falls_back_to_the_plain_step():
    res, _ = quadratic_residuals()
    x = np.zeros(3)
    r, J = res(x)
    H = J.T @ J
    dH = np.diag(H)
    A = H + 1e-3 * np.diag(dH)
    v = -np.linalg.solve(A, J.T @ r) * 100  # a long step: ‖a‖ ≫ ‖v‖
    assert not np.any(GaussNewton()._acceleration(lambda z: res(z)[0], x, r, J, A, dH, v))

    def invalid(z):
        return np.full(r.size, np.nan)

    assert not np.any(GaussNewton()._acceleration(invalid, x, r, J, A, dH, v * 1e-4))


@pytest.mark.parametrize("geodesic", [True, False])
def test_rosenbrock_converges_and_counts_the_extra_evaluations(geodesic):
    def res(x):
        return (np.array([10 * (x[1] - x[0] ** 2), 1 - x[0]]),
                np.array([[-20 * x[0], 10.0], [-1.0, 0.0]]))

    def f(x):
        r = res(x)[0]
        return 0.5 * float(r @ r)

    def fg(x):
        r, J = res(x)
        return 0.5 * float(r @ r), J.T @ r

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


@pytest.mark.parametrize("case", ["converter_gains", "combined_priors"])
def test_residual_vector_equals_the_residuals_rows(case):
    """The geodesic probe's forward-only residuals are the Jacobian program's rows: data,
    gain prior, stability penalty, θ̄ and q0 priors, in the same order."""
    import warnings

    from shiftlab import plant
    from shiftlab.identify import IdentificationProblem, start_point
    from shiftlab.identify.fit import Variables
    from shiftlab.models import Combined, TorqueConverter

    ex = plant.ensemble(2, seed=3)
    if case == "converter_gains":
        prob = IdentificationProblem(TorqueConverter(), ex)
    else:
        prob = IdentificationProblem(Combined(), ex[:1], R0=1e-2, Rbar=1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        th, _ = start_point(prob, "nominal")
    q0 = prob.initial_states(th)
    v = Variables(prob, th, q0, prob.cost(theta_ref=th * 1.01, Rbar=prob.Rbar * np.eye(th.size)
                                          if np.ndim(prob.Rbar) == 0 else prob.Rbar))
    z = v.pack(th, q0) + 0.01 * np.random.default_rng(0).standard_normal(v.size)
    r_full = v.residuals(z)[0]
    np.testing.assert_allclose(v.residual_vector(z), r_full, rtol=1e-10, atol=1e-12)
    assert r_full.size > prob.y.size  # the prior rows are there
