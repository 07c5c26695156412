"""Peers on the standard problem (issue 7): one process, interleaved, as ratios.

Every peer computes the same J (trapezoid data term on the 4 measured states, R0 and R̄
terms) and its gradient w.r.t. θ on the standard problem (``Combined``, 10 shifts × 301
samples, Δt = 10 ms, float64).  Rows are medians over interleaved repetitions, as
multiples of shiftlab's jit forward cost *measured in the same loop*; the machine is a
shared 2-core CPU, so only the ratios mean much.

    python benchmarks/bench_peers.py [--reps 50] [--no-scipy]

Peers: shiftlab's discrete adjoint; ``jax.grad`` through the ``lax.scan`` RK4
(``AutoDiff``); diffrax with classic RK4 as an explicit Butcher tableau, stepping exactly
on the data grid (``StepTo``), inputs by ``LinearInterpolation``, ``SaveAt(ts=t)``, both
``RecursiveCheckpointAdjoint`` and ``BacksolveAdjoint``; CasADi (RK4 step as an SX
Function, ``mapaccum`` over time, reverse-mode gradient; SX virtual machine and gcc-compiled
C code via ``casadi.external``); central finite differences over
``scipy.integrate.solve_ivp`` (RK45, rtol 1e-8; one full gradient = 2p+1 = 77 cost
evaluations of 10 solves each, timed once in full); and a hand-written Numba discrete
adjoint of the RK4 step for ``Combined`` with hand-derived Jacobians.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_core import standard_problem  # noqa: E402
from shiftlab.adjoint import AutoDiff, DiscreteAdjoint  # noqa: E402
from shiftlab.adjoint import cost as cost_mod  # noqa: E402
from shiftlab.models.base import TURBINE_SPEED_EPS  # noqa: E402


def problem_arrays(cost):
    d = cost.data
    return dict(t=cost.t, u=np.asarray(d.u), y=np.asarray(d.y), y0=np.asarray(d.y0),
                w=np.asarray(d.w), Q=np.asarray(d.Q), R0=np.asarray(d.R0),
                Rbar=np.asarray(d.Rbar), th_ref=np.asarray(d.theta_ref),
                idx=list(cost.spec.output.idx))


# --- diffrax ------------------------------------------------------------------------------

def diffrax_peer(cost, adjoint_name):
    import diffrax

    class RK4(diffrax.AbstractERK):
        tableau = diffrax.ButcherTableau(
            c=np.array([0.5, 0.5, 1.0]),
            b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
            b_error=np.zeros(4),
            a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
        )
        interpolation_cls = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

        def order(self, terms):
            return 4

    a = problem_arrays(cost)
    rhs, t = cost.model.rhs, jnp.asarray(a["t"])
    idx = a["idx"]
    adj = (diffrax.RecursiveCheckpointAdjoint() if adjoint_name == "recursive"
           else diffrax.BacksolveAdjoint(solver=RK4(),  # one backward step per sample interval
                                         stepsize_controller=diffrax.ConstantStepSize(),
                                         dt0=-float(t[1] - t[0])))

    def solve(theta, q0, u):
        interp = diffrax.LinearInterpolation(ts=t, ys=u)
        # inputs travel in args (BacksolveAdjoint forbids closing over traced values)
        term = diffrax.ODETerm(lambda s, q, args: rhs(q, args[0], args[1].evaluate(s)))
        sol = diffrax.diffeqsolve(term, RK4(), t0=t[0], t1=t[-1], dt0=None, y0=q0,
                                  args=(theta, interp), saveat=diffrax.SaveAt(ts=t),
                                  stepsize_controller=diffrax.StepTo(ts=t),
                                  adjoint=adj, max_steps=t.size + 1)
        return sol.ys

    Q, R0, Rb, w = (jnp.asarray(a[k]) for k in ("Q", "R0", "Rbar", "w"))

    def J(theta, q0, u, y, y0, th_ref):
        qs = jax.vmap(solve, in_axes=(None, 0, 0))(theta, q0, u)
        r = qs[..., idx] - y
        Jd = 0.5 * jnp.sum(w[None] * jnp.einsum("eki,ij,ekj->ek", r, Q, r))
        r0 = q0[:, idx] - y0
        dth = theta - th_ref
        return Jd + 0.5 * jnp.sum(jnp.einsum("ei,ij,ej->e", r0, R0, r0)) + 0.5 * dth @ Rb @ dth

    vg = jax.jit(jax.value_and_grad(J))
    args = [jnp.asarray(a[k]) for k in ("u", "y", "y0", "th_ref")]
    return lambda theta, q0: vg(theta, q0, *args)


# --- CasADi -------------------------------------------------------------------------------

def casadi_peer(cost, codegen: bool):
    import casadi as ca

    a = problem_arrays(cost)
    n, ni, p = 6, 3, 38
    E, K = a["u"].shape[:2]
    idx, Q = a["idx"], a["Q"]
    q = ca.SX.sym("q", n)
    th = ca.SX.sym("th", p)
    u0, u1 = ca.SX.sym("u0", ni), ca.SX.sym("u1", ni)
    yk, wk, h = ca.SX.sym("y", len(idx)), ca.SX.sym("w"), ca.SX.sym("h")

    def f(x, u):
        nf, nt, np_, yp1, yp2, yp = (x[i] for i in range(6))
        yf, yc0, yc1 = u[0], u[1], u[2]
        r = nf / ca.fmax(nt, TURBINE_SPEED_EPS)
        T = lambda k: th[k - 1]  # noqa: E731  θk
        dnf = ((T(1) + T(3) * nf + T(4) * nt) * nf + (T(2) + T(5) * nt) * nt + T(6) * np_
               + T(7) * yp + (T(8) * r + T(9)) * yf)
        dnt = ((T(10) + T(12) * nf + T(13) * nt) * nf + (T(11) + T(14) * nt) * nt
               + T(15) * np_ + T(16) * yp + (T(17) * r + T(18)) * yf)
        dnp = T(19) * np_ + T(20) * yp
        d1 = T(21) * yp1 + T(22) * yp2 + T(23) * yp + T(24) * yf + T(25) * yc0 + T(36) * yc1
        d2 = T(26) * yp1 + T(27) * yp2 + T(28) * yp + T(29) * yf + T(30) * yc0 + T(37) * yc1
        dp = T(31) * yp1 + T(32) * yp2 + T(33) * yp + T(34) * yf + T(35) * yc0 + T(38) * yc1
        return ca.vertcat(dnf, dnt, dnp, d1, d2, dp)

    ub = u0 + 0.5 * (u1 - u0)
    k1 = f(q, u0)
    k2 = f(q + 0.5 * h * k1, ub)
    k3 = f(q + 0.5 * h * k2, ub)
    k4 = f(q + h * k3, u1)
    qn = q + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    r = ca.vertcat(*[qn[i] for i in idx]) - yk
    step = ca.Function("step", [q, th, u0, u1, yk, wk, h], [qn, 0.5 * wk * ca.mtimes([r.T, Q, r])])
    acc = step.mapaccum("acc", K - 1)

    TH = ca.MX.sym("TH", p)
    Q0 = ca.MX.sym("Q0", n, E)
    U = ca.MX.sym("U", ni, K * E)
    Y = ca.MX.sym("Y", len(idx), K * E)
    W = ca.DM(a["w"]).T
    Hs = ca.DM(np.diff(a["t"])).T
    Jt = 0
    for e in range(E):
        Ue, Ye = U[:, e * K:(e + 1) * K], Y[:, e * K:(e + 1) * K]
        _, c = acc(Q0[:, e], TH, Ue[:, :-1], Ue[:, 1:], Ye[:, 1:], W[:, 1:], Hs)
        r0 = ca.vertcat(*[Q0[i, e] for i in idx]) - Ye[:, 0]
        Jt += ca.sum2(c) + 0.5 * a["w"][0] * ca.mtimes([r0.T, Q, r0])
        ric = r0  # y0 = first sample here (the standard problem's default)
        Jt += 0.5 * ca.mtimes([ric.T, a["R0"], ric])
    dth = TH - a["th_ref"]
    Jt += 0.5 * ca.mtimes([dth.T, a["Rbar"], dth])
    fun = ca.Function("vg", [TH, Q0, U, Y], [Jt, ca.gradient(Jt, TH)])
    if codegen:
        d = tempfile.mkdtemp(prefix="shiftlab_casadi_")
        c_file = fun.generate("vg.c", {"with_header": False})
        os.replace(c_file, os.path.join(d, "vg.c"))
        so = os.path.join(d, "vg.so")
        subprocess.run(["gcc", "-O3", "-march=native", "-fPIC", "-shared",
                        os.path.join(d, "vg.c"), "-o", so], check=True)
        fun = ca.external("vg", so)
    Uin = np.concatenate(list(a["u"]), axis=0).T
    Yin = np.concatenate(list(a["y"]), axis=0).T
    assert np.allclose(a["y0"], a["y"][:, 0])

    def run(theta, q0):
        Jv, g = fun(np.asarray(theta), np.asarray(q0).T, Uin, Yin)
        return float(Jv), np.asarray(g).ravel()

    return run


# --- SciPy finite differences over solve_ivp -----------------------------------------------

def scipy_peer(cost):
    from scipy.integrate import solve_ivp

    a = problem_arrays(cost)
    t, idx = a["t"], a["idx"]
    E = a["u"].shape[0]
    rhs = _numba_kernels()[0]

    def J(theta):
        out = 0.0
        q0 = scipy_peer.q0
        for e in range(E):
            ue = a["u"][e]

            def fun(s, x, ue=ue):
                k = min(int(s / (t[1] - t[0])), t.size - 2)
                lam = (s - t[k]) / (t[k + 1] - t[k])
                return np.array(rhs(x, theta, (1 - lam) * ue[k] + lam * ue[k + 1]))

            sol = solve_ivp(fun, (t[0], t[-1]), q0[e], t_eval=t, rtol=1e-8, atol=1e-10)
            r = sol.y.T[:, idx] - a["y"][e]
            out += 0.5 * np.sum(a["w"] * np.einsum("ki,ij,kj->k", r, a["Q"], r))
            r0 = q0[e, idx] - a["y0"][e]
            out += 0.5 * r0 @ a["R0"] @ r0
        dth = theta - a["th_ref"]
        return out + 0.5 * dth @ a["Rbar"] @ dth

    def grad(theta, q0):
        scipy_peer.q0 = np.asarray(q0)
        theta = np.asarray(theta, float)
        J0 = J(theta)
        g = np.empty_like(theta)
        for i in range(theta.size):
            hstep = 1e-6 * max(1.0, abs(theta[i]))
            tp, tm = theta.copy(), theta.copy()
            tp[i] += hstep
            tm[i] -= hstep
            g[i] = (J(tp) - J(tm)) / (2 * hstep)
        return J0, g

    return grad


# --- hand-written Numba discrete adjoint for Combined ---------------------------------------

_NUMBA = None


def _numba_kernels():
    global _NUMBA
    if _NUMBA is not None:
        return _NUMBA
    import numba as nb

    eps = TURBINE_SPEED_EPS
    jit = nb.njit(cache=True, fastmath=False, error_model="numpy", boundscheck=False)

    @jit
    def rhs(x, th, u):
        nf, nt, np_, y1, y2, yp = x[0], x[1], x[2], x[3], x[4], x[5]
        yf, c0, c1 = u[0], u[1], u[2]
        r = nf / (nt if nt > eps else eps)
        dnf = ((th[0] + th[2] * nf + th[3] * nt) * nf + (th[1] + th[4] * nt) * nt
               + th[5] * np_ + th[6] * yp + (th[7] * r + th[8]) * yf)
        dnt = ((th[9] + th[11] * nf + th[12] * nt) * nf + (th[10] + th[13] * nt) * nt
               + th[14] * np_ + th[15] * yp + (th[16] * r + th[17]) * yf)
        return (dnf, dnt, th[18] * np_ + th[19] * yp,
                th[20] * y1 + th[21] * y2 + th[22] * yp + th[23] * yf + th[24] * c0 + th[35] * c1,
                th[25] * y1 + th[26] * y2 + th[27] * yp + th[28] * yf + th[29] * c0 + th[36] * c1,
                th[30] * y1 + th[31] * y2 + th[32] * yp + th[33] * yf + th[34] * c0 + th[37] * c1)

    @jit
    def adj(x, th, u, c, s, g):
        """s = Aᵀc (A = ∂f/∂x at x, hand-derived) and g += (∂f/∂θ)ᵀc, in place."""
        nf, nt, np_, y1, y2, yp = x[0], x[1], x[2], x[3], x[4], x[5]
        yf, c0_, c1_ = u[0], u[1], u[2]
        ok = nt > eps
        ntc = nt if ok else eps
        r = nf / ntc
        dr_nf = 1.0 / ntc
        dr_nt = -r / ntc if ok else 0.0
        a, b = c[0], c[1]
        s[0] = (a * (th[0] + 2 * th[2] * nf + th[3] * nt + th[7] * yf * dr_nf)
                + b * (th[9] + 2 * th[11] * nf + th[12] * nt + th[16] * yf * dr_nf))
        s[1] = (a * (th[3] * nf + th[1] + 2 * th[4] * nt + th[7] * yf * dr_nt)
                + b * (th[12] * nf + th[10] + 2 * th[13] * nt + th[16] * yf * dr_nt))
        s[2] = a * th[5] + b * th[14] + c[2] * th[18]
        s[3] = c[3] * th[20] + c[4] * th[25] + c[5] * th[30]
        s[4] = c[3] * th[21] + c[4] * th[26] + c[5] * th[31]
        s[5] = (a * th[6] + b * th[15] + c[2] * th[19] + c[3] * th[22] + c[4] * th[27]
                + c[5] * th[32])
        for j in range(2):
            cj, o = c[j], 9 * j
            g[o] += cj * nf
            g[o + 1] += cj * nt
            g[o + 2] += cj * nf * nf
            g[o + 3] += cj * nt * nf
            g[o + 4] += cj * nt * nt
            g[o + 5] += cj * np_
            g[o + 6] += cj * yp
            g[o + 7] += cj * r * yf
            g[o + 8] += cj * yf
        g[18] += c[2] * np_
        g[19] += c[2] * yp
        for j in range(3):
            cj, o = c[3 + j], 20 + 5 * j
            g[o] += cj * y1
            g[o + 1] += cj * y2
            g[o + 2] += cj * yp
            g[o + 3] += cj * yf
            g[o + 4] += cj * c0_
            g[35 + j] += cj * c1_

    @jit
    def value_and_grad(th, q0, u, y, idx, w, Q, y0, R0, th_ref, Rbar, h, X, Us, g):
        """Cost and DJ/Dθ; X (E,K-1,4,6), Us (E,K-1,4,3) and g (38,) are workspaces."""
        E, K = u.shape[0], u.shape[1]
        m = idx.size
        g[:] = 0.0
        J = 0.0
        lam = np.empty(6)
        kap = np.empty(6)
        s = np.empty(6)
        acc = np.empty(6)
        res = np.empty(m)
        qs = np.empty((K, 6))
        for e in range(E):
            # forward, storing the stage points
            for i in range(6):
                qs[0, i] = q0[e, i]
            for k in range(K - 1):
                hk = h[k]
                for i in range(3):
                    Us[e, k, 0, i] = u[e, k, i]
                    Us[e, k, 1, i] = u[e, k, i] + 0.5 * (u[e, k + 1, i] - u[e, k, i])
                    Us[e, k, 2, i] = Us[e, k, 1, i]
                    Us[e, k, 3, i] = u[e, k + 1, i]
                for i in range(6):
                    X[e, k, 0, i] = qs[k, i]
                k1 = rhs(X[e, k, 0], th, Us[e, k, 0])
                for i in range(6):
                    X[e, k, 1, i] = qs[k, i] + 0.5 * hk * k1[i]
                k2 = rhs(X[e, k, 1], th, Us[e, k, 1])
                for i in range(6):
                    X[e, k, 2, i] = qs[k, i] + 0.5 * hk * k2[i]
                k3 = rhs(X[e, k, 2], th, Us[e, k, 2])
                for i in range(6):
                    X[e, k, 3, i] = qs[k, i] + hk * k3[i]
                k4 = rhs(X[e, k, 3], th, Us[e, k, 3])
                for i in range(6):
                    qs[k + 1, i] = qs[k, i] + hk / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
            # backward
            for i in range(6):
                lam[i] = 0.0
            for k in range(K - 1, -1, -1):
                if k < K - 1:  # transpose of step k: lam <- M_kᵀ lam
                    hk = h[k]
                    for i in range(6):
                        acc[i] = lam[i]
                        kap[i] = hk / 6.0 * lam[i]
                    adj(X[e, k, 3], th, Us[e, k, 3], kap, s, g)
                    for i in range(6):
                        acc[i] += s[i]
                        kap[i] = hk / 3.0 * lam[i] + hk * s[i]
                    adj(X[e, k, 2], th, Us[e, k, 2], kap, s, g)
                    for i in range(6):
                        acc[i] += s[i]
                        kap[i] = hk / 3.0 * lam[i] + 0.5 * hk * s[i]
                    adj(X[e, k, 1], th, Us[e, k, 1], kap, s, g)
                    for i in range(6):
                        acc[i] += s[i]
                        kap[i] = hk / 6.0 * lam[i] + 0.5 * hk * s[i]
                    adj(X[e, k, 0], th, Us[e, k, 0], kap, s, g)
                    for i in range(6):
                        lam[i] = acc[i] + s[i]
                # data term at grid point k: value and gradient
                for a in range(m):
                    res[a] = qs[k, idx[a]] - y[e, k, a]
                for a in range(m):
                    ra = 0.0
                    for b in range(m):
                        ra += Q[a, b] * res[b]
                    J += 0.5 * w[k] * res[a] * ra
                    lam[idx[a]] += w[k] * ra
            for a in range(m):
                res[a] = q0[e, idx[a]] - y0[e, a]
            for a in range(m):
                ra = 0.0
                for b in range(m):
                    ra += R0[a, b] * res[b]
                J += 0.5 * res[a] * ra
        for i in range(th.size):
            ri = 0.0
            for j in range(th.size):
                ri += Rbar[i, j] * (th[j] - th_ref[j])
            J += 0.5 * (th[i] - th_ref[i]) * ri
            g[i] += ri
        return J

    @jit
    def forward_cost(th, q0, u, y, idx, w, h):
        E, K = u.shape[0], u.shape[1]
        J = 0.0
        q = np.empty(6)
        x = np.empty(6)
        ua = np.empty(3)
        ub = np.empty(3)
        uc = np.empty(3)
        for e in range(E):
            for i in range(6):
                q[i] = q0[e, i]
            for k in range(K):
                if k > 0:
                    hk = h[k - 1]
                    for i in range(3):
                        ua[i] = u[e, k - 1, i]
                        ub[i] = ua[i] + 0.5 * (u[e, k, i] - ua[i])
                        uc[i] = u[e, k, i]
                    k1 = rhs(q, th, ua)
                    for i in range(6):
                        x[i] = q[i] + 0.5 * hk * k1[i]
                    k2 = rhs(x, th, ub)
                    for i in range(6):
                        x[i] = q[i] + 0.5 * hk * k2[i]
                    k3 = rhs(x, th, ub)
                    for i in range(6):
                        x[i] = q[i] + hk * k3[i]
                    k4 = rhs(x, th, uc)
                    for i in range(6):
                        q[i] += hk / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
                for a in range(idx.size):  # diagonal Q only in this forward-only peer
                    r = q[idx[a]] - y[e, k, a]
                    J += 0.5 * w[k] * r * r
        return J

    _NUMBA = (rhs, value_and_grad, forward_cost)
    return _NUMBA


def numba_peer(cost):
    _, vg, fwd = _numba_kernels()
    a = problem_arrays(cost)
    E, K = a["u"].shape[:2]
    X, Us, g = np.empty((E, K - 1, 4, 6)), np.empty((E, K - 1, 4, 3)), np.empty(38)
    args = (a["u"], a["y"], np.asarray(a["idx"], np.int64), a["w"], a["Q"], a["y0"],
            a["R0"], a["th_ref"], a["Rbar"], np.diff(a["t"]))

    def run(theta, q0):
        J = vg(np.asarray(theta), np.asarray(q0), *args[:4], *args[4:], X, Us, g)
        return J, g.copy()

    def forward(theta, q0):
        return fwd(np.asarray(theta), np.asarray(q0), a["u"], a["y"],
                   np.asarray(a["idx"], np.int64), a["w"], np.diff(a["t"]))

    return run, forward


# --- the table ------------------------------------------------------------------------------

def interleaved(fns: dict, reps: int, budget_s: float = 1.0) -> dict:
    """Median wall time per entry; each round runs every entry once (noisy machine)."""
    for f in fns.values():
        jax.block_until_ready(f())
    ts = {k: [] for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            if ts[k] and sum(ts[k]) > budget_s * reps / 10 and len(ts[k]) >= 5:
                continue  # slow peers: enough samples
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            ts[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in ts.items()}


def measure(reps=50, scipy=True, casadi=True, diffrax=True):
    cost, theta, q0 = standard_problem()
    th, q, d = cost._args(theta, q0, None)
    spec = cost.spec
    fns, grads = {}, {}
    fns["shiftlab forward cost (jit)"] = lambda: cost_mod._value(spec, th, q, d)
    fns["shiftlab discrete adjoint (cost+grad)"] = (
        lambda: cost_mod._value_and_grad(DiscreteAdjoint(), spec, th, q, d, ("theta",)))
    fns["jax.grad through lax.scan RK4"] = (
        lambda: cost_mod._value_and_grad(AutoDiff(), spec, th, q, d, ("theta",)))
    nb_run, nb_fwd = numba_peer(cost)
    fns["Numba hand-written adjoint"] = lambda: nb_run(theta, q0)
    from shiftlab.adjoint.numba_kernel import NumbaAdjoint

    na, na1 = NumbaAdjoint(), NumbaAdjoint(parallel=False)
    fns["shiftlab NumbaAdjoint (generated from the model's jaxpr, 2 cores)"] = (
        lambda: na.value_and_grad(cost, theta, q0))
    fns["shiftlab NumbaAdjoint(parallel=False) (generated, 1 core)"] = (
        lambda: na1.value_and_grad(cost, theta, q0))
    fns["Numba forward cost (reference)"] = lambda: nb_fwd(theta, q0)
    if diffrax:
        for nm in ("recursive", "backsolve"):
            f = diffrax_peer(cost, nm)
            try:
                jax.block_until_ready(f(th, q))
            except Exception as exc:  # report, keep the other peers
                print(f"diffrax {nm} failed: {str(exc).splitlines()[0]}")
                continue
            lbl = "RecursiveCheckpointAdjoint" if nm == "recursive" else "BacksolveAdjoint"
            fns[f"diffrax RK4 {lbl}"] = lambda f=f: f(th, q)
    if casadi:
        fns["CasADi SX mapaccum, VM"] = (lambda f=casadi_peer(cost, False): f(theta, q0))
        try:
            fc = casadi_peer(cost, True)
            fns["CasADi SX mapaccum, gcc -O3 codegen"] = lambda: fc(theta, q0)
        except Exception as exc:  # pragma: no cover - no compiler
            print(f"CasADi codegen skipped: {exc}")
    times = interleaved(fns, reps)
    ref = fns["shiftlab discrete adjoint (cost+grad)"]()[1]
    for k, f in fns.items():
        out = f()
        if isinstance(out, tuple) and len(out) >= 2 and np.ndim(out[1]) == 1:
            grads[k] = float(np.linalg.norm(np.asarray(out[1]) - ref) / np.linalg.norm(ref))
    if scipy:
        g = scipy_peer(cost)
        t0 = time.perf_counter()
        _, gs = g(theta, q0)
        times["SciPy central FD over solve_ivp (1 full gradient)"] = time.perf_counter() - t0
        grads["SciPy central FD over solve_ivp (1 full gradient)"] = float(
            np.linalg.norm(gs - ref) / np.linalg.norm(ref))
    return times, grads


def table(times, grads) -> str:
    f0 = times["shiftlab forward cost (jit)"]
    g0 = times["shiftlab discrete adjoint (cost+grad)"]
    lines = ["| peer | ms | × shiftlab forward | × shiftlab gradient | grad rel. err |",
             "|---|---:|---:|---:|---:|"]
    for k, t in sorted(times.items(), key=lambda kv: kv[1]):
        err = grads.get(k)
        e = "—" if err is None else f"{err:.1e}"
        lines.append(f"| {k} | {1e3 * t:.3f} | {t / f0:.2f} | {t / g0:.2f} | {e} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--no-scipy", action="store_true")
    a = ap.parse_args(argv)
    times, grads = measure(a.reps, scipy=not a.no_scipy)
    print(table(times, grads))
    return times, grads


if __name__ == "__main__":
    main()
