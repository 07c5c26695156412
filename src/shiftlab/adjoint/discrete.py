"""Discrete adjoint of the RK4 scheme: the exact gradient of the computed J.

Structure (everything that is not sequential runs as one vectorized batch):

1. forward scan q_{k+1} = Φ(q_k, θ, u_k, u_{k+1}, h_k) storing the grid states;
2. the step Jacobians M_k = ∂Φ/∂q_k at every (experiment, step) in one batch (JAX
   forward mode through one step — no model writes a Jacobian);
3. the only sequential part: λ_{K-1} = g_{K-1},  λ_k = g_k + M_kᵀ λ_{k+1}, with
   g_k = ∂J_data/∂q_k (one small mat-vec per step and experiment);
4. DJ/Dθ = Σ_k (∂Φ/∂θ)ᵀ λ_{k+1} + R̄(θ − θ̄) and DJ/Du_k from the same batched
   vector-Jacobian product; DJ/Dq0 = λ_0 + C0ᵀR0(C0 q0 − y0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from shiftlab.adjoint.terms import (
    CostData,
    CostSpec,
    all_valid,
    data_term,
    guard,
    ic_term,
    prior_term,
)
from shiftlab.integrate import forward_states, make_step


def backward_recurrence(M, g):
    """λ from λ_{K-1} = g_{K-1}, λ_k = g_k + M_kᵀ λ_{k+1}.  M (E,K-1,n,n), g (E,K,n)."""
    Mt = jnp.swapaxes(M, 0, 1)  # (K-1, E, n, n)
    gt = jnp.swapaxes(g, 0, 1)  # (K, E, n)

    def body(lam_next, xs):
        Mk, gk = xs
        lam = gk + jnp.einsum("eij,ei->ej", Mk, lam_next)
        return lam, lam

    _, lams = jax.lax.scan(body, gt[-1], (Mt, gt[:-1]), reverse=True, unroll=1)
    return jnp.swapaxes(jnp.concatenate([lams, gt[-1:]], axis=0), 0, 1)


def value_and_grad(spec: CostSpec, theta, q0, d: CostData, wrt=("theta", "u")):
    """(J, DJ/Dθ, DJ/Dq0, DJ/Du) by the discrete adjoint.

    ``wrt`` (static) names the gradients wanted besides DJ/Dq0; the others come back as
    zeros and cost nothing (identification needs no DJ/Du, control no DJ/Dθ).
    """
    step = make_step(spec.model.rhs, spec.substeps)
    qs = forward_states(step, theta, q0, d.u, d.h)
    E, K, n = qs.shape
    J_data, g = jax.value_and_grad(data_term, argnums=1)(spec, qs, d)
    J_ic, g_ic = jax.value_and_grad(ic_term, argnums=1)(spec, q0, d)
    J_pr, g_pr = jax.value_and_grad(prior_term)(theta, d)

    # batched over every (experiment, step): flatten to one axis
    qf = qs[:, :-1].reshape(-1, n)
    u0 = d.u[:, :-1].reshape(E * (K - 1), -1)
    u1 = d.u[:, 1:].reshape(E * (K - 1), -1)
    hf = jnp.tile(d.h, E)
    M = jax.vmap(jax.jacfwd(step), in_axes=(0, None, 0, 0, 0))(qf, theta, u0, u1, hf)
    lam = backward_recurrence(M.reshape(E, K - 1, n, n), g)

    bstep = jax.vmap(step, in_axes=(0, None, 0, 0, 0))
    cot = lam[:, 1:].reshape(-1, n)
    g_th, g_u = jnp.zeros_like(theta), jnp.zeros_like(d.u)
    if "theta" in wrt:
        g_th = jax.vjp(lambda th: bstep(qf, th, u0, u1, hf), theta)[1](cot)[0]
    if "u" in wrt:
        g_u0, g_u1 = jax.vjp(lambda a, b: bstep(qf, theta, a, b, hf), u0, u1)[1](cot)
        g_u = g_u.at[:, :-1].add(g_u0.reshape(E, K - 1, -1))
        g_u = g_u.at[:, 1:].add(g_u1.reshape(E, K - 1, -1))
    J = guard(J_data + J_ic + J_pr, all_valid(spec, qs))
    return J, g_th + g_pr, lam[:, 0] + g_ic, g_u


def value(spec: CostSpec, theta, q0, d: CostData):
    """J alone (one forward scan)."""
    qs = forward_states(make_step(spec.model.rhs, spec.substeps), theta, q0, d.u, d.h)
    J = data_term(spec, qs, d) + ic_term(spec, q0, d) + prior_term(theta, d)
    return guard(J, all_valid(spec, qs))
