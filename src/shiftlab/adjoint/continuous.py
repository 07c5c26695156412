"""Continuous adjoint, exactly the paper's eq. (9) and gradient formulas.

Optimize-then-discretize: along the stored trajectory integrate backwards

    −ṙ = A(t)ᵀ r + ∂h/∂qᵀ Q (h(q) − y),   r(T) = 0,   A = ∂G/∂q,

with RK4 on the data grid (states at interval midpoints from cubic Hermite
interpolation of the stored grid states and their derivatives; inputs and data linear
between samples), then

    DJ/Dθ  = ∫ B_θᵀ r dt + R̄(θ − θ̄)        (Simpson on each interval)
    DJ/Dq0 = C0ᵀ R0 (C0 q0 − y0) + r(0)
    DJ/Dφ(t) = B_φ(t)ᵀ r(t), projected on the linear-interpolation hat of each sample.

Its gradient is that of the continuous J, so it differs from the exact gradient of the
computed (trapezoid, RK4) J by a discretization error that vanishes as Δt → 0.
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
from shiftlab.integrate import forward_states, make_step


def value_and_grad(spec: CostSpec, theta, q0, d: CostData, wrt=("theta", "u")):
    rhs = spec.model.rhs
    qs = forward_states(make_step(rhs, spec.substeps), theta, q0, d.u, d.h)
    E, K, n = qs.shape
    J = data_term(spec, qs, d) + ic_term(spec, q0, d) + prior_term(theta, d)
    J_ic_grad = jax.grad(ic_term, argnums=1)(spec, q0, d)
    g_pr = jax.grad(prior_term)(theta, d)

    f_pt = jax.vmap(jax.vmap(rhs, in_axes=(0, None, 0)), in_axes=(0, None, 0))
    fk = f_pt(qs, theta, d.u)  # (E, K, n)
    h = d.h[None, :, None]
    q_mid = 0.5 * (qs[:, :-1] + qs[:, 1:]) + h / 8.0 * (fk[:, :-1] - fk[:, 1:])
    u_mid = 0.5 * (d.u[:, :-1] + d.u[:, 1:])
    y_mid = 0.5 * (d.y[:, :-1] + d.y[:, 1:])

    def forcing(q, y):  # ∂h/∂qᵀ Q (h(q) − y) for one state
        out, vjp = jax.vjp(spec.output, q)
        return vjp(d.Q @ (out - y))[0]

    force = jax.vmap(jax.vmap(forcing))
    e_k, e_m = force(qs, d.y), force(q_mid, y_mid)
    jac = jax.vmap(jax.vmap(jax.jacfwd(rhs), in_axes=(0, None, 0)), in_axes=(0, None, 0))
    A_k, A_m = jac(qs, theta, d.u), jac(q_mid, theta, u_mid)

    def F(r, A, e):  # dr/d(-t)
        return jnp.einsum("eij,ei->ej", A, r) + e

    sw = lambda a: jnp.swapaxes(a, 0, 1)  # noqa: E731

    def body(r1, xs):
        Ak, Ak1, Am, ek, ek1, em, hk = xs
        k1 = F(r1, Ak1, ek1)
        k2 = F(r1 + 0.5 * hk * k1, Am, em)
        k3 = F(r1 + 0.5 * hk * k2, Am, em)
        k4 = F(r1 + hk * k3, Ak, ek)
        r0 = r1 + hk / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return r0, r0

    xs = (sw(A_k[:, :-1]), sw(A_k[:, 1:]), sw(A_m), sw(e_k[:, :-1]), sw(e_k[:, 1:]), sw(e_m),
          d.h)
    rT = jnp.zeros((E, n))
    _, rs = jax.lax.scan(body, rT, xs, reverse=True, unroll=1)
    r = jnp.concatenate([sw(rs), rT[:, None]], axis=1)  # (E, K, n)
    rdot = -F(r.reshape(-1, n), A_k.reshape(-1, n, n), e_k.reshape(-1, n)).reshape(E, K, n)
    r_mid = 0.5 * (r[:, :-1] + r[:, 1:]) + h / 8.0 * (rdot[:, :-1] - rdot[:, 1:])

    # Simpson weights: grid nodes (h_{k-1} + h_k)/6, midpoints 4 h_k / 6
    wk = jnp.zeros(K).at[:-1].add(d.h / 6.0).at[1:].add(d.h / 6.0)
    wm = 4.0 * d.h / 6.0

    def contrib(th, uk, um):
        return (jnp.sum(f_pt(qs, th, uk) * (wk[None, :, None] * r))
                + jnp.sum(f_pt(q_mid, th, um) * (wm[None, :, None] * r_mid)))

    g_th, g_uk, g_um = jax.grad(contrib, argnums=(0, 1, 2))(theta, d.u, u_mid)
    g_u = g_uk.at[:, :-1].add(0.5 * g_um).at[:, 1:].add(0.5 * g_um)
    J = guard(J, all_valid(spec, qs))
    return J, g_th + g_pr, r[:, 0] + J_ic_grad, g_u
