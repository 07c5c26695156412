"""Checkpointed discrete adjoint for long horizons: memory O(segment), not O(K).

The forward pass keeps only the states at segment boundaries (every ``segment`` steps).
The backward pass walks the segments last to first: it re-simulates one segment from
its boundary state (keeping that segment's RK4 stage points), runs the discrete adjoint
sweep of :mod:`shiftlab.adjoint.discrete` over it and hands λ at the segment start to
the previous segment.  Every operation is the discrete adjoint's, on the same states, so
the gradient equals :class:`~shiftlab.adjoint.DiscreteAdjoint`'s to round-off; the price
is one extra forward simulation (compute < 2× storing everything).

The grid is padded to a whole number of segments with zero-length steps (an exact
identity: the state, λ and every gradient pass through unchanged) and zero weights.

>>> cost = OutputErrorCost(model, t, u, y, measured, adjoint=CheckpointedAdjoint(2000))
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

from shiftlab._jax import jax, jnp
from shiftlab.adjoint.discrete import adjoint_sweep, input_grad, stage_inputs, stage_vjp
from shiftlab.adjoint.terms import (
    CostData,
    CostSpec,
    data_term,
    guard,
    ic_term,
    prior_term,
)
from shiftlab.integrate import batched_step, forward_stages, make_stage_step, make_step


def _segments(d: CostData, S: int):
    """Pad the grid to nseg·S steps; -> per-segment u (nseg,E,S+1,ni), y, w, h, and the end."""
    K = d.h.shape[0] + 1
    nseg = -(-(K - 1) // S)
    pad = nseg * S + 1 - K
    u = jnp.concatenate([d.u, jnp.repeat(d.u[:, -1:], pad, axis=1)], axis=1)
    y = jnp.concatenate([d.y, jnp.repeat(d.y[:, -1:], pad, axis=1)], axis=1)
    w = jnp.concatenate([d.w, jnp.zeros(pad, d.w.dtype)])
    h = jnp.concatenate([d.h, jnp.zeros(pad, d.h.dtype)])
    idx = jnp.arange(nseg)[:, None] * S + jnp.arange(S + 1)[None]  # (nseg, S+1)
    u_seg = jnp.moveaxis(u[:, idx], 1, 0)  # (nseg, E, S+1, ni)
    y_seg = jnp.moveaxis(y[:, idx[:, :-1]], 1, 0)  # (nseg, E, S, m)
    return u_seg, y_seg, w[idx[:, :-1]], h.reshape(nseg, S), (y[:, -1:], w[-1:])


def value_and_grad(spec: CostSpec, theta, q0, d: CostData, wrt=("theta", "u"),
                   segment: int = 1000):
    """(J, DJ/Dθ, DJ/Dq0, DJ/Du) by the discrete adjoint with segment checkpoints."""
    rhs, m = spec.model.rhs, spec.substeps
    K = d.h.shape[0] + 1
    S = max(1, min(int(segment), K - 1))
    u_seg, y_seg, w_seg, h_seg, (y_end, w_end) = _segments(d, S)
    bstep = batched_step(make_step(rhs, m))

    # forward: boundary states only
    def fwd_segment(q, xs):
        us, hs = xs  # (E, S+1, ni), (S,)
        ut = jnp.swapaxes(us, 0, 1)

        def body(qq, x):
            return bstep(qq, theta, x[0], x[1], x[2]), None

        qn, _ = jax.lax.scan(body, q, (ut[:-1], ut[1:], hs))
        return qn, q

    q_end, q_starts = jax.lax.scan(fwd_segment, q0, (u_seg, h_seg))
    d_end = d._replace(y=y_end, w=w_end)
    J_end, g_end = jax.value_and_grad(data_term, argnums=1)(spec, q_end[:, None], d_end)
    ok_end = jnp.all(spec.model.valid(q_end))

    # backward: re-simulate one segment with its stage points, sweep it, hand λ back
    stage_step = make_stage_step(rhs, m)

    def bwd_segment(carry, xs):
        lam, g_th, J, ok = carry
        qa, us, ys, ws, hs = xs
        _, X = forward_stages(stage_step, theta, qa, us, hs)  # X (S, E, 4m, n)
        qs = jnp.swapaxes(X[:, :, 0], 0, 1)  # (E, S, n) grid points of the segment
        Js, g = jax.value_and_grad(data_term, argnums=1)(spec, qs, d._replace(y=ys, w=ws))
        U = stage_inputs(us, m)
        lam, kap = adjoint_sweep(rhs, theta, X, U, jnp.swapaxes(g, 0, 1), lam, hs, m)
        gt, g_us = stage_vjp(rhs, theta, X, U, kap, wrt)
        gu = jnp.zeros((0,)) if g_us is None else input_grad(g_us, m)  # (E, S+1, ni)
        ok = ok & jnp.all(spec.model.valid(qs))
        return (lam, g_th + gt, J + Js, ok), gu

    init = (g_end[:, 0], jnp.zeros_like(theta), J_end, ok_end)
    (lam0, g_th, J_data, ok), gu = jax.lax.scan(
        bwd_segment, init, (q_starts, u_seg, y_seg, w_seg, h_seg), reverse=True)

    g_u = jnp.zeros_like(d.u)
    if "u" in wrt:  # overlapping (S+1)-sample pieces -> one grid
        E, ni = d.u.shape[0], d.u.shape[2]
        nseg = gu.shape[0]
        head = jnp.moveaxis(gu[:, :, :-1], 0, 1).reshape(E, nseg * S, ni)
        tail = jnp.moveaxis(gu[:, :, -1], 0, 1)  # (E, nseg, ni) onto each segment end
        g_pad = jnp.concatenate([head, jnp.zeros((E, 1, ni))], axis=1)
        g_pad = g_pad.at[:, S::S].add(tail)
        g_u = g_pad[:, :K]  # padded steps have zero length: nothing of theirs reaches u
    J_ic, g_ic = jax.value_and_grad(ic_term, argnums=1)(spec, q0, d)
    J_pr, g_pr = jax.value_and_grad(prior_term)(theta, d)
    J = guard(J_data + J_ic + J_pr, ok)
    return J, g_th + g_pr, lam0 + g_ic, g_u


@dataclass(frozen=True)
class CheckpointedAdjoint:
    """Discrete adjoint with checkpoints every ``segment`` steps (long logs, bounded memory).

    Same gradient as :class:`~shiftlab.adjoint.DiscreteAdjoint` to round-off; memory
    O(K/segment + segment) states instead of O(K) stage points; about one extra
    forward simulation of compute.
    """

    segment: int = 1000
    name = "checkpointed"

    @property
    def kernel(self):
        return partial(value_and_grad, segment=self.segment)
