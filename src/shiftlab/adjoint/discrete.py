"""Discrete adjoint of the RK4 scheme: the exact gradient of the computed J.

Structure (only the two time loops are sequential; everything else is one batch):

1. forward scan q_{k+1} = Φ(q_k, θ, u_k, u_{k+1}, h_k), keeping the 4m RK4 stage points
   X_{k,i} (the grid states are X_{k,0});
2. backward scan, the exact transpose of one RK4 step: with λ_{k+1} given, the stage
   adjoints are κ4 = h/6 λ, κ3 = h/3 λ + h A4ᵀκ4, κ2 = h/3 λ + h/2 A3ᵀκ3,
   κ1 = h/6 λ + h/2 A2ᵀκ2 (A_i = ∂f/∂q at stage i, applied as a JAX vector-Jacobian
   product of ``rhs`` at the stored point — no Jacobian is formed, no model writes one),
   and λ_k = g_k + λ_{k+1} + Σ_i A_iᵀ κ_i, g_k = ∂J_data/∂q_k;
3. DJ/Dθ = Σ_{k,i} (∂f/∂θ)ᵀ κ_{k,i} + R̄(θ − θ̄) and DJ/Du from the same rhs-level VJP over
   every stage point at once; DJ/Dq0 = λ_0 + C0ᵀR0(C0 q0 − y0).

Measured on the standard problem this beats forming the step Jacobians M_k = ∂Φ/∂q_k
and a step-level VJP (see docs/benchmarks.md): the stage VJPs in the loop are cheap,
and the θ-contraction at fixed stage points needs no re-simulation.
"""

from __future__ import annotations

from shiftlab._jax import jax, jnp
from shiftlab.adjoint.terms import (
    CostData,
    CostSpec,
    all_valid,
    data_term,
    guard,
    ic_term,
    prior_term,
)
from shiftlab.integrate import (
    forward_stages,
    forward_states,
    make_stage_step,
    make_step,
    stage_fractions,
)


def stage_inputs(u, substeps: int):
    """Inputs at every stage point: u (E, K, n_in) -> (K-1, E, 4m, n_in)."""
    a = jnp.asarray(stage_fractions(substeps))
    u0, u1 = jnp.swapaxes(u[:, :-1], 0, 1), jnp.swapaxes(u[:, 1:], 0, 1)  # (K-1, E, n_in)
    return u0[:, :, None] + a[:, None] * (u1 - u0)[:, :, None]


def adjoint_sweep(rhs, theta, X, U, g, lam_end, h, substeps: int):
    """Backward scan over steps: λ at the first grid point and every stage adjoint κ.

    X, U (K-1, E, 4m, ·) stage points and inputs; g (K-1, E, n) data-term gradients at
    grid points 0..K-2; ``lam_end`` (E, n) the adjoint at the last grid point (g_{K-1},
    or what a later segment handed back); h (K-1,).  -> (λ_0 (E, n), κ (K-1, E, 4m, n)).
    """
    m = int(substeps)
    f = jax.vmap(rhs, in_axes=(0, None, 0))

    def AT(x, u, c):  # A(x)ᵀ c for every experiment
        return jax.vjp(lambda x_: f(x_, theta, u), x)[1](c)[0]

    def body(lam, xs):
        Xk, Uk, gk, hk = xs
        hs = hk / m
        kap = [None] * (4 * m)
        for j in reversed(range(m)):
            b = 4 * j
            k4 = (hs / 6.0) * lam
            s4 = AT(Xk[:, b + 3], Uk[:, b + 3], k4)
            k3 = (hs / 3.0) * lam + hs * s4
            s3 = AT(Xk[:, b + 2], Uk[:, b + 2], k3)
            k2 = (hs / 3.0) * lam + (0.5 * hs) * s3
            s2 = AT(Xk[:, b + 1], Uk[:, b + 1], k2)
            k1 = (hs / 6.0) * lam + (0.5 * hs) * s2
            s1 = AT(Xk[:, b], Uk[:, b], k1)
            lam = lam + s1 + s2 + s3 + s4
            kap[b:b + 4] = [k1, k2, k3, k4]
        return gk + lam, jnp.stack(kap, axis=1)

    return jax.lax.scan(body, lam_end, (X, U, g, h), reverse=True)


def stage_vjp(rhs, theta, X, U, kap, wrt):
    """Σ (∂f/∂θ)ᵀκ over every stage point, and (∂f/∂u)ᵀκ per stage point (or None)."""
    n, ni = X.shape[-1], U.shape[-1]
    Xf, Uf, Kf = X.reshape(-1, n), U.reshape(-1, ni), kap.reshape(-1, n)
    f = jax.vmap(rhs, in_axes=(0, None, 0))
    g_th, g_us = jnp.zeros_like(theta), None
    if "u" in wrt:
        g_th, g_us = jax.vjp(lambda th, u: f(Xf, th, u), theta, Uf)[1](Kf)
        g_us = g_us.reshape(U.shape)
    elif "theta" in wrt:
        g_th = jax.vjp(lambda th: f(Xf, th, Uf), theta)[1](Kf)[0]
    return g_th, g_us


def input_grad(g_us, substeps: int):
    """Stage-input cotangents (K-1, E, 4m, n_in) -> DJ/Du on the grid (E, K, n_in)."""
    a = jnp.asarray(stage_fractions(substeps))[:, None]
    g0 = jnp.swapaxes(jnp.sum((1.0 - a) * g_us, axis=2), 0, 1)  # onto u_k
    g1 = jnp.swapaxes(jnp.sum(a * g_us, axis=2), 0, 1)  # onto u_{k+1}
    zero = jnp.zeros_like(g0[:, :1])
    return jnp.concatenate([g0, zero], axis=1) + jnp.concatenate([zero, g1], axis=1)


def value_and_grad(spec: CostSpec, theta, q0, d: CostData, wrt=("theta", "u")):
    """(J, DJ/Dθ, DJ/Dq0, DJ/Du) by the discrete adjoint.

    ``wrt`` (static) names the gradients wanted besides DJ/Dq0; the others come back as
    zeros and cost nothing (identification needs no DJ/Du, control no DJ/Dθ).
    """
    rhs, m = spec.model.rhs, spec.substeps
    qK, X = forward_stages(make_stage_step(rhs, m), theta, q0, d.u, d.h)
    qs = jnp.concatenate([jnp.swapaxes(X[:, :, 0], 0, 1), qK[:, None]], axis=1)  # (E,K,n)
    J_data, g = jax.value_and_grad(data_term, argnums=1)(spec, qs, d)
    J_ic, g_ic = jax.value_and_grad(ic_term, argnums=1)(spec, q0, d)
    J_pr, g_pr = jax.value_and_grad(prior_term)(theta, d)

    U = stage_inputs(d.u, m)
    gt = jnp.swapaxes(g, 0, 1)  # (K, E, n)
    lam0, kap = adjoint_sweep(rhs, theta, X, U, gt[:-1], gt[-1], d.h, m)
    g_th, g_us = stage_vjp(rhs, theta, X, U, kap, wrt)
    g_u = jnp.zeros_like(d.u) if g_us is None else input_grad(g_us, m)
    J = guard(J_data + J_ic + J_pr, all_valid(spec, qs))
    return J, g_th + g_pr, lam0 + g_ic, g_u


def value(spec: CostSpec, theta, q0, d: CostData):
    """J alone (one forward scan)."""
    qs = forward_states(make_step(spec.model.rhs, spec.substeps), theta, q0, d.u, d.h)
    J = data_term(spec, qs, d) + ic_term(spec, q0, d) + prior_term(theta, d)
    return guard(J, all_valid(spec, qs))
