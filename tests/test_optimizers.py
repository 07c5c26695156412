"""Optimizers on closed-form problems: conjugacy of the nonlinear CG."""

import numpy as np

from shiftlab.identify import NonlinearCG, SteepestDescent

A = np.diag([1.0, 3.0, 10.0, 30.0, 100.0])  # condition number 100


def _quadratic(x):
    return 0.5 * x @ A @ x


def _quadratic_and_grad(x):
    return 0.5 * x @ A @ x, A @ x


def test_nonlinear_cg_is_conjugate_on_a_quadratic():
    """Polak-Ribière CG with exact (Brent) line searches on a 5-D quadratic with κ = 100
    reaches f < 1e-20 within 8 iterations (n = 5 steps in exact arithmetic); steepest
    descent, which is what CG with β = 0 degrades to, is still at f ≈ 0.9 there."""
    x0 = np.ones(5)
    r = NonlinearCG(max_iter=8, gtol=0, ftol=0).minimize(_quadratic, _quadratic_and_grad, x0)
    assert r.nit <= 8
    assert r.fun < 1e-20, r.fun
    np.testing.assert_allclose(r.x, 0.0, atol=1e-9)
    sd = SteepestDescent(max_iter=8, gtol=0, ftol=0).minimize(_quadratic, _quadratic_and_grad,
                                                              x0)
    assert sd.fun > 0.1, sd.fun
