"""Gradient check: adjoint vs central differences vs reverse- and forward-mode AD."""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from shiftlab._jax import jax
from shiftlab.adjoint import discrete


@partial(jax.jit, static_argnums=(0,))
def _jvp_all(spec, theta, q0, d):
    """Forward-mode DJ/Dθ (one JVP per parameter, vectorized)."""
    f = lambda th: discrete.value(spec, th, q0, d)  # noqa: E731
    return jax.jacfwd(f)(theta)


def central_difference(fun, x, rel_step=1e-5, richardson=True) -> np.ndarray:
    """Central differences of scalar ``fun`` at ``x``; Richardson-extrapolated (O(h⁴))."""
    x = np.asarray(x, dtype=float)
    g = np.zeros_like(x)
    for i in range(x.size):
        hi = rel_step * max(1.0, abs(x[i]))

        def d(h, i=i):
            e = np.zeros_like(x)
            e[i] = h
            return (fun(x + e) - fun(x - e)) / (2 * h)

        g[i] = (4 * d(hi / 2) - d(hi)) / 3 if richardson else d(hi)
    return g


def rel_error(a, b) -> float:
    """‖a − b‖∞ / ‖b‖∞ (the norm-wise relative error used in the tests)."""
    a, b = np.ravel(a), np.ravel(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@dataclass
class GradientCheck:
    """Per-parameter table plus the norm-wise relative errors."""

    names: list[str]
    adjoint: np.ndarray
    finite_difference: np.ndarray
    jax_grad: np.ndarray
    jax_jvp: np.ndarray

    @property
    def rel_err_fd(self) -> float:
        return rel_error(self.adjoint, self.finite_difference)

    @property
    def rel_err_grad(self) -> float:
        return rel_error(self.adjoint, self.jax_grad)

    @property
    def rel_err_jvp(self) -> float:
        return rel_error(self.adjoint, self.jax_jvp)

    @property
    def table(self):
        import pandas as pd

        scale = max(np.max(np.abs(self.finite_difference)), 1e-300)
        return pd.DataFrame({
            "parameter": self.names, "adjoint": self.adjoint,
            "central_diff": self.finite_difference, "jax_grad": self.jax_grad,
            "jax_jvp": self.jax_jvp,
            "err_fd": np.abs(self.adjoint - self.finite_difference) / scale,
            "err_jax_grad": np.abs(self.adjoint - self.jax_grad) / scale,
        })

    def __str__(self) -> str:
        return (self.table.to_string(index=False, float_format=lambda v: f"{v: .6e}")
                + f"\nmax rel. error vs central diff {self.rel_err_fd:.2e}, vs jax.grad "
                  f"{self.rel_err_grad:.2e}, vs forward mode {self.rel_err_jvp:.2e}")


def check_gradient(cost, theta, q0, rel_step: float = 1e-5) -> GradientCheck:
    """Compare ``cost``'s adjoint DJ/Dθ with central differences, ``jax.grad`` and ``jvp``."""
    from shiftlab.adjoint.cost import AutoDiff

    theta = np.asarray(theta, dtype=float)
    _, g_adj, _ = cost.value_and_grad(theta, q0)
    g_fd = central_difference(lambda th: cost.value(th, q0), theta, rel_step)
    _, g_ad, _ = cost.with_adjoint(AutoDiff()).value_and_grad(theta, q0)
    th, q0_, d = cost._args(theta, q0, None)
    g_fw = np.asarray(_jvp_all(cost.spec, th, q0_, d))
    return GradientCheck(list(cost.model.param_names), g_adj, g_fd, g_ad, g_fw)
