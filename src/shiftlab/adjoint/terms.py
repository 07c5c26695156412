"""The pieces of the paper's cost J, discretized on the sample grid.

J = ½ Σ_e Σ_k w_k (h(q_ek) − y_ek)ᵀ Q (h(q_ek) − y_ek)          (data term)
  + ½ Σ_e (C0 q0_e − y0_e)ᵀ R0 (C0 q0_e − y0_e)                  (initial conditions)
  + ½ (θ − θ̄)ᵀ R̄ (θ − θ̄)                                         (prior)

with trapezoid weights w_k (Δt/2 at both ends, Δt inside) and an output map h: C q for
identification (C selects the measured states), the eq. (11) outputs for control.
A :class:`CostSpec` holds what is compiled in (model, output map, substeps); every
array lives in :class:`CostData`, so new θ, q0, inputs, data or weights never recompile.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from shiftlab._jax import jax, jnp


@dataclass(frozen=True)
class Select:
    """Output map h(q) = C q that picks states ``idx`` (hashable, so costs share jits)."""

    idx: tuple[int, ...]

    def __call__(self, q):
        return q[..., list(self.idx)]


@dataclass(frozen=True)
class CostSpec:
    """Static (compiled-in) description of a trajectory cost."""

    model: object
    output: Callable  # h(q): (..., n) -> (..., m); hashable
    ic_idx: tuple[int, ...]  # states penalized by the R0 term (C0)
    substeps: int = 1


class CostData(NamedTuple):
    """Every array of the cost (a pytree: passing new values does not recompile)."""

    u: jax.Array  # (E, K, n_inputs) inputs on the grid
    y: jax.Array  # (E, K, m) measurements or setpoints
    y0: jax.Array  # (E, len(ic_idx)) initial-condition measurements
    h: jax.Array  # (K-1,) step lengths [s]
    w: jax.Array  # (K,) trapezoid weights [s]
    Q: jax.Array  # (m, m)
    R0: jax.Array  # (len(ic_idx), len(ic_idx))
    Rbar: jax.Array  # (p, p)
    theta_ref: jax.Array  # (p,)


def trapezoid_weights(t) -> np.ndarray:
    """w_k with Σ w_k f_k the trapezoid rule on grid ``t`` (uniform or not)."""
    d = np.diff(np.asarray(t, dtype=float))
    w = np.zeros(d.size + 1)
    w[:-1] += d / 2
    w[1:] += d / 2
    return w


def as_weight(W, n: int, name: str) -> np.ndarray:
    """A weight given as scalar, 1-D diagonal or (n, n) matrix -> (n, n) float array."""
    from shiftlab.errors import ConfigError

    W = np.asarray(W, dtype=float)
    if W.ndim == 0:
        W = W * np.eye(n)
    elif W.ndim == 1:
        if W.size != n:
            raise ConfigError(f"`{name}` diagonal must have {n} values, got {W.size}")
        W = np.diag(W)
    if W.shape != (n, n):
        raise ConfigError(f"`{name}` must be {n}x{n} (or a length-{n} diagonal), got {W.shape}")
    if n == 0:
        return W
    if not np.all(np.isfinite(W)):
        raise ConfigError(f"`{name}` has non-finite entries")
    if np.any(np.linalg.eigvalsh(0.5 * (W + W.T)) < -1e-12 * max(1.0, np.abs(W).max())):
        raise ConfigError(f"`{name}` must be positive semi-definite (a weight cannot be negative)")
    return W


def data_term(spec: CostSpec, qs, d: CostData):
    """½ Σ_e Σ_k w_k rᵀ Q r with r = h(q) − y; qs (E, K, n)."""
    r = spec.output(qs) - d.y
    return 0.5 * jnp.sum(d.w[None, :] * jnp.einsum("eki,ij,ekj->ek", r, d.Q, r))


def ic_term(spec: CostSpec, q0, d: CostData):
    r = q0[:, list(spec.ic_idx)] - d.y0
    return 0.5 * jnp.sum(jnp.einsum("ei,ij,ej->e", r, d.R0, r))


def prior_term(theta, d: CostData):
    r = theta - d.theta_ref
    return 0.5 * r @ d.Rbar @ r


def all_valid(spec: CostSpec, qs):
    return jnp.all(spec.model.valid(qs))


def guard(J, ok):
    """J where the simulation stayed valid, +inf otherwise (a line search rejects it)."""
    return jnp.where(ok, J, jnp.inf)
