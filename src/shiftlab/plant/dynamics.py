"""Equations of motion and the hybrid fixed-step integrator (numba).

Model (plant.md, "Clutch-to-clutch dynamics", eqs. 1-8); torques referred to the turbine
shaft, clutch i between the turbine shaft and the output with ratio R_i:

* engine        J_e dw_e = T_e - T_i,  T_e = T_eb (1 - r),  tau_e dT_eb = g_e T_req - T_eb,
                reduction r: delay d_r then lag tau_r on the commanded fraction
* converter     tau_tc dT_i = T_i,ss(w_e, w_t) - T_i,  T_t = TR(SR) T_i   (K-factor tables)
* gearbox       J_t dw_t = T_t - T_c1 - T_c2,  J_o dw_o = R1 T_c1 + R2 T_c2 - T_s
* propshaft     T_s = k_s th + c_s (w_o - i_fd w_w),  dth = w_o - i_fd w_w
* vehicle       m r_w^2 dw_w = i_fd T_s - r_w (F0 + F2 v|v| + m g sin(gamma))
* off-going     tau_off dp1 = g_1 u1 - p1
* on-coming     fill state x: dx = u2(t - d_on) / V_fill until x = 1 (no torque: pressure
                input limited to p_rs*x), then p2'' = wn^2 (u2(t - d_on) - p2) - 2 zeta wn p2'
* clutch        slipping: T_ci = m_i k_i mu0_i (1 + a tanh(|s_i|/s0)) max(p_i - p_rs,i, 0),
                m_i = sign of slip s_i = w_t - R_i w_o; locked: exact stick constraint
                w_t = R_i w_o, T_ci from the constraint, unlock when |T_ci| > capacity.

Stick/slip is handled as a hybrid system: each clutch has a mode (-1, 0 = locked, +1);
the right-hand side is smooth within a mode.  Classical RK4 with a fixed step, steps cut
at command breakpoints, and events (slip zero crossing -> lock, capacity exceeded ->
unlock, fill complete, pressure crossing the return spring, shift-speed trigger) located
by Illinois regula falsi on the RK4 step length.  Dissipated energies are integrated as
extra states, so the energy balance can be checked to integration accuracy.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# --- state indices -----------------------------------------------------------------------
WE, WT, WO, WW, TH, TI, TEB, RD, P1, P2, DP2, XF = range(12)
E_C1, E_C2, E_TC, E_ENG, E_DAMP, E_ROAD = range(12, 18)
NY = 18
STATE_NAMES = ("w_e", "w_t", "w_o", "w_w", "theta", "T_i", "T_eb", "r", "p1", "p2", "dp2",
               "x_fill", "E_c1", "E_c2", "E_tc", "E_eng", "E_damp", "E_road")

# --- auxiliary outputs -----------------------------------------------------------------
(A_TE, A_TI, A_TT, A_TC1, A_TC2, A_S1, A_S2, A_TS, A_DWW, A_SR, A_TREQ, A_P1C, A_P2C,
 A_REDC, A_CAP1, A_CAP2, A_TISS, A_TMAP) = range(18)
NAUX = 18

# --- parameter vector indices ----------------------------------------------------------
(R1, R2, IFD, JE, JT, JO, MASS, RW, F0, F2, SGRADE, KS, CS, TAU_E, GAIN_E, RED_DELAY,
 RED_LAG, RED_DEPTH, TAU_TC, LINE, TAU_OFF, WN, ZETA, D_ON, VFILL, SG1, SG2, PRS1, PRS2,
 K1, K2, MU1, MU2, MUG, MUS, VSHIFT) = range(36)
NP = 36

# --- events ------------------------------------------------------------------------------
EV_TRIGGER, EV_CL1, EV_CL2, EV_FILL, EV_P1, EV_P2 = range(6)
NEV = 6
# event log codes
LOG_LOCK1, LOG_LOCK2, LOG_UNLOCK1, LOG_UNLOCK2, LOG_FILL, LOG_TRIGGER = 1, 2, 3, 4, 5, 6
LOG_P1_CROSS, LOG_P2_CROSS = 7, 8

# --- status codes ------------------------------------------------------------------------
OK, ERR_BOTH_LOCKED, ERR_NONFINITE, ERR_ZENO, ERR_NO_TRIGGER, ERR_LOG_FULL = range(6)

G = 9.80665
RPM = 30.0 / math.pi
C_FTLB = 1.3558179483314004
K_EXT = 244.5
SR_FORMULA = 0.99


@numba.njit(cache=True, inline="always")
def hermite(x, nodes):
    """PCHIP evaluation with nodes = (x, y, dy/dx) rows; held constant beyond the ends."""
    xs = nodes[0]
    n = xs.size
    if x <= xs[0]:
        return nodes[1, 0]
    if x >= xs[n - 1]:
        return nodes[1, n - 1]
    i = np.searchsorted(xs, x) - 1
    h = xs[i + 1] - xs[i]
    t = (x - xs[i]) / h
    t2 = t * t
    t3 = t2 * t
    return ((2 * t3 - 3 * t2 + 1) * nodes[1, i] + (t3 - 2 * t2 + t) * h * nodes[2, i]
            + (-2 * t3 + 3 * t2) * nodes[1, i + 1] + (t3 - t2) * h * nodes[2, i + 1])


@numba.njit(cache=True, inline="always")
def interp(tau, tc, v):
    """Linear interpolation, held at the ends."""
    n = tc.size
    if tau <= tc[0]:
        return v[0]
    if tau >= tc[n - 1]:
        return v[n - 1]
    i = np.searchsorted(tc, tau) - 1
    return v[i] + (v[i + 1] - v[i]) * (tau - tc[i]) / (tc[i + 1] - tc[i])


@numba.njit(cache=True)
def k_factor(sr, knodes):
    """K-factor [rpm/sqrt(ft*lb)] at speed ratio 0 <= sr < 1."""
    if sr <= SR_FORMULA:
        return hermite(sr, knodes)
    return K_EXT * math.sqrt(0.06 / max(1.0 - sr, 1e-12))


@numba.njit(cache=True)
def converter_ss(we, wt, knodes, trnodes):
    """Steady converter: (impeller torque T_i,ss [N*m], torque ratio, speed ratio).

    For turbine overrun (SR > 1) the roles swap: T_i = -(N_t/K(1/SR))^2, TR = 1.
    """
    we_ = max(we, 1.0)
    wt_ = max(wt, 0.0)
    sr = wt_ / we_
    if sr < 1.0:
        kf = k_factor(sr, knodes)
        n = we_ * RPM / kf
        return C_FTLB * n * n, hermite(sr, trnodes), sr
    kf = k_factor(we_ / wt_, knodes)
    n = wt_ * RPM / kf
    return -C_FTLB * n * n, 1.0, sr


@numba.njit(cache=True)
def rhs(t, y, m1, m2, filled, tcmd, P, knodes, trnodes, enodes, tc, coff, con, creq, cred,
        has_req, dy, aux):
    """dy/dt and auxiliary outputs for modes (m1, m2); returns a status code."""
    we = y[WE]
    wt = y[WT]
    wo = y[WO]
    ww = y[WW]
    tau = t - tcmd
    # engine
    tmap = hermite(we * RPM, enodes)
    treq = interp(tau, tc, creq) if has_req else tmap
    if treq != treq:  # a NaN request sample: the engine map there
        treq = tmap
    redc = interp(tau - P[RED_DELAY], tc, cred) * P[RED_DEPTH]
    redc = min(max(redc, 0.0), 1.0)
    te = y[TEB] * (1.0 - y[RD])
    dy[TEB] = (P[GAIN_E] * treq - y[TEB]) / P[TAU_E]
    dy[RD] = (redc - y[RD]) / P[RED_LAG]
    # converter
    tiss, tr, sr = converter_ss(we, wt, knodes, trnodes)
    ti = y[TI]
    tt = tr * ti
    dy[TI] = (tiss - ti) / P[TAU_TC]
    # hydraulics
    line = P[LINE]
    p1c = interp(tau, tc, coff)
    u1 = min(max(P[SG1] * p1c, 0.0), line)
    dy[P1] = (u1 - y[P1]) / P[TAU_OFF]
    p2c = interp(tau - P[D_ON], tc, con)
    u2 = min(max(P[SG2] * p2c, 0.0), line)
    if filled:
        dy[XF] = 0.0
    else:
        dy[XF] = u2 / P[VFILL]
        u2 = min(u2, P[PRS2] * y[XF])
    dy[P2] = y[DP2]
    dy[DP2] = P[WN] * P[WN] * (u2 - y[P2]) - 2.0 * P[ZETA] * P[WN] * y[DP2]
    # clutches
    cap1 = P[K1] * P[MU1] * max(y[P1] - P[PRS1], 0.0)
    cap2 = P[K2] * P[MU2] * max(y[P2] - P[PRS2], 0.0)
    s1 = wt - P[R1] * wo
    s2 = wt - P[R2] * wo
    dth = wo - P[IFD] * ww
    ts = P[KS] * y[TH] + P[CS] * dth
    tc1 = m1 * cap1 * (1.0 + P[MUG] * math.tanh(abs(s1) / P[MUS]))
    tc2 = m2 * cap2 * (1.0 + P[MUG] * math.tanh(abs(s2) / P[MUS]))
    status = OK
    if m1 == 0 and m2 == 0:
        status = ERR_BOTH_LOCKED
        dwt = 0.0
        dwo = 0.0
    elif m1 == 0:
        dwo = (P[R1] * (tt - tc2) + P[R2] * tc2 - ts) / (P[JO] + P[JT] * P[R1] * P[R1])
        dwt = P[R1] * dwo
        tc1 = tt - tc2 - P[JT] * dwt
        s1 = 0.0
    elif m2 == 0:
        dwo = (P[R2] * (tt - tc1) + P[R1] * tc1 - ts) / (P[JO] + P[JT] * P[R2] * P[R2])
        dwt = P[R2] * dwo
        tc2 = tt - tc1 - P[JT] * dwt
        s2 = 0.0
    else:
        dwt = (tt - tc1 - tc2) / P[JT]
        dwo = (P[R1] * tc1 + P[R2] * tc2 - ts) / P[JO]
    v = ww * P[RW]
    froad = P[F0] + P[F2] * v * abs(v) + P[MASS] * G * P[SGRADE]
    dww = (P[IFD] * ts - P[RW] * froad) / (P[MASS] * P[RW] * P[RW])
    dy[WE] = (te - ti) / P[JE]
    dy[WT] = dwt
    dy[WO] = dwo
    dy[WW] = dww
    dy[TH] = dth
    # energy bookkeeping [J]
    dy[E_C1] = abs(tc1 * s1)
    dy[E_C2] = abs(tc2 * s2)
    dy[E_TC] = ti * we - tt * wt
    dy[E_ENG] = te * we
    dy[E_DAMP] = P[CS] * dth * dth
    dy[E_ROAD] = P[RW] * froad * ww
    aux[A_TE] = te
    aux[A_TI] = ti
    aux[A_TT] = tt
    aux[A_TC1] = tc1
    aux[A_TC2] = tc2
    aux[A_S1] = s1
    aux[A_S2] = s2
    aux[A_TS] = ts
    aux[A_DWW] = dww
    aux[A_SR] = sr
    aux[A_TREQ] = treq
    aux[A_P1C] = p1c
    aux[A_P2C] = interp(tau, tc, con)
    aux[A_REDC] = interp(tau, tc, cred)
    aux[A_CAP1] = cap1
    aux[A_CAP2] = cap2
    aux[A_TISS] = tiss
    aux[A_TMAP] = tmap
    return status


@numba.njit(cache=True)
def rk4(t, y, h, m1, m2, filled, tcmd, P, tabs, cmds, has_req, out, aux, k1, k2, k3, k4, yt):
    """One classical RK4 step of length h from (t, y) into ``out``; aux at the end point."""
    knodes, trnodes, enodes = tabs
    tc, coff, con, creq, cred = cmds
    n = y.size
    st = rhs(t, y, m1, m2, filled, tcmd, P, knodes, trnodes, enodes, tc, coff, con, creq,
             cred, has_req, k1, aux)
    for i in range(n):
        yt[i] = y[i] + 0.5 * h * k1[i]
    rhs(t + 0.5 * h, yt, m1, m2, filled, tcmd, P, knodes, trnodes, enodes, tc, coff, con,
        creq, cred, has_req, k2, aux)
    for i in range(n):
        yt[i] = y[i] + 0.5 * h * k2[i]
    rhs(t + 0.5 * h, yt, m1, m2, filled, tcmd, P, knodes, trnodes, enodes, tc, coff, con,
        creq, cred, has_req, k3, aux)
    for i in range(n):
        yt[i] = y[i] + h * k3[i]
    rhs(t + h, yt, m1, m2, filled, tcmd, P, knodes, trnodes, enodes, tc, coff, con, creq,
        cred, has_req, k4, aux)
    for i in range(n):
        out[i] = y[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    # aux (and status) at the end point
    st = rhs(t + h, out, m1, m2, filled, tcmd, P, knodes, trnodes, enodes, tc, coff, con,
             creq, cred, has_req, k4, aux)
    return st


@numba.njit(cache=True)
def event_values(y, aux, m1, m2, filled, triggered, P, g):
    """Event functions; an event fires when its g goes from > 0 to <= 0 (EV_P*: any sign)."""
    g[EV_TRIGGER] = 1.0 if triggered else P[VSHIFT] - y[WW] * P[RW] * 3.6
    g[EV_CL1] = m1 * aux[A_S1] if m1 != 0 else aux[A_CAP1] - abs(aux[A_TC1])
    g[EV_CL2] = m2 * aux[A_S2] if m2 != 0 else aux[A_CAP2] - abs(aux[A_TC2])
    g[EV_FILL] = 1.0 if filled else 1.0 - y[XF]
    g[EV_P1] = y[P1] - P[PRS1]
    g[EV_P2] = y[P2] - P[PRS2]


@numba.njit(cache=True, inline="always")
def fired(e, g0, g1):
    if e >= EV_P1:
        return (g0 > 0.0 and g1 <= 0.0) or (g0 < 0.0 and g1 >= 0.0)
    return g0 > 0.0 and g1 <= 0.0


@numba.njit(cache=True)
def integrate(y0, m1_0, m2_0, t0, t_end, dt, tgrid, tcmd, rec_k0, n_rec, stop_on_trigger,
              breakpoints, P, tabs, cmds, has_req):
    """Integrate from (t0, y0) to t_end on the grid tgrid + k*dt (steps also cut at
    ``breakpoints``), recording grid points k >= rec_k0 (at most n_rec of them).

    Returns (status, t_final, rec_t, rec_y, rec_aux, rec_modes, log_t, log_code, n_log,
    y_final).  With ``stop_on_trigger`` it stops at the shift-speed event.
    """
    y = y0.copy()
    m1 = m1_0
    m2 = m2_0
    filled = y[XF] >= 1.0
    triggered = not stop_on_trigger
    rec_t = np.empty(n_rec)
    rec_y = np.empty((n_rec, NY))
    rec_aux = np.empty((n_rec, NAUX))
    rec_modes = np.empty((n_rec, 3), dtype=np.int64)
    max_log = 256
    log_t = np.empty(max_log)
    log_code = np.empty(max_log, dtype=np.int64)
    n_log = 0
    ynew = np.empty(NY)
    ytry = np.empty(NY)
    aux = np.empty(NAUX)
    auxtry = np.empty(NAUX)
    k1 = np.empty(NY)
    k2 = np.empty(NY)
    k3 = np.empty(NY)
    k4 = np.empty(NY)
    yt = np.empty(NY)
    g0 = np.empty(NEV)
    g1 = np.empty(NEV)
    gt = np.empty(NEV)
    dummy = np.empty(NY)
    t = t0
    knodes, trnodes, enodes = tabs
    tc, coff, con, creq, cred = cmds
    st = rhs(t, y, m1, m2, filled, tcmd, P, knodes, trnodes, enodes, tc, coff, con, creq,
             cred, has_req, dummy, aux)
    if st != OK:
        return st, t, rec_t, rec_y, rec_aux, rec_modes, log_t, log_code, n_log, y
    event_values(y, aux, m1, m2, filled, triggered, P, g0)
    i_rec = 0
    k = int(math.floor((t - tgrid) / dt + 1e-9))
    if abs(tgrid + k * dt - t) < 1e-12 and k >= rec_k0 and i_rec < n_rec:
        rec_t[i_rec] = t
        rec_y[i_rec] = y
        rec_aux[i_rec] = aux
        rec_modes[i_rec, 0] = m1
        rec_modes[i_rec, 1] = m2
        rec_modes[i_rec, 2] = 1 if filled else 0
        i_rec += 1
    ib = np.searchsorted(breakpoints, t + 1e-12)
    n_tiny = 0
    while t < t_end - 1e-12:
        t_grid = tgrid + (k + 1) * dt
        while ib < breakpoints.size and breakpoints[ib] <= t + 1e-12:
            ib += 1
        t_next = t_grid
        on_grid = True
        if ib < breakpoints.size and breakpoints[ib] < t_grid - 1e-12:
            t_next = breakpoints[ib]
            on_grid = False
        if t_next > t_end:
            t_next = t_end
            on_grid = abs(t_end - t_grid) < 1e-12
        h = t_next - t
        st = rk4(t, y, h, m1, m2, filled, tcmd, P, tabs, cmds, has_req, ynew, aux, k1, k2,
                 k3, k4, yt)
        if st != OK:
            return st, t, rec_t, rec_y, rec_aux, rec_modes, log_t, log_code, n_log, y
        event_values(ynew, aux, m1, m2, filled, triggered, P, g1)
        # --- event location -------------------------------------------------------------
        ev = -1
        while True:
            best = -1
            best_frac = 2.0
            for e in range(NEV):
                if fired(e, g0[e], g1[e]):
                    d = g0[e] - g1[e]
                    frac = g0[e] / d if d != 0.0 else 1.0
                    if frac < best_frac:
                        best_frac = frac
                        best = e
            if best < 0:
                break
            # is `best` the only one fired?  (then locate it and stop)
            lo = 0.0
            glo = g0[best]
            hi = h
            ghi = g1[best]
            side = 0
            for _it in range(100):
                if hi - lo <= 1e-13 * max(1.0, abs(t)) + 1e-14:
                    break
                hm = lo + (hi - lo) * glo / (glo - ghi) if glo != ghi else 0.5 * (lo + hi)
                if not (lo < hm < hi):
                    hm = 0.5 * (lo + hi)
                rk4(t, y, hm, m1, m2, filled, tcmd, P, tabs, cmds, has_req, ytry, auxtry,
                    k1, k2, k3, k4, yt)
                event_values(ytry, auxtry, m1, m2, filled, triggered, P, gt)
                if fired(best, g0[best], gt[best]):
                    hi = hm
                    ghi = gt[best]
                    if side == 1:
                        glo *= 0.5
                    side = 1
                else:
                    lo = hm
                    glo = gt[best]
                    if side == -1:
                        ghi *= 0.5
                    side = -1
                if gt[best] == 0.0:
                    break
            # step to hi (event has happened there)
            h = hi
            on_grid = False
            rk4(t, y, h, m1, m2, filled, tcmd, P, tabs, cmds, has_req, ynew, aux, k1, k2, k3,
                k4, yt)
            event_values(ynew, aux, m1, m2, filled, triggered, P, g1)
            others = False
            for e in range(NEV):
                if e != best and fired(e, g0[e], g1[e]):
                    others = True
            if not others:
                ev = best
                break
        # --- accept the step ---------------------------------------------------------
        if on_grid:
            k += 1
            t = tgrid + k * dt
        else:
            t = t + h
            if abs(t - (tgrid + (k + 1) * dt)) < 1e-12:
                k += 1
                t = tgrid + k * dt
                on_grid = True
        for i in range(NY):
            y[i] = ynew[i]
        if not np.isfinite(y[WE] + y[WT] + y[WO] + y[WW] + y[TH] + y[P2]):
            return ERR_NONFINITE, t, rec_t, rec_y, rec_aux, rec_modes, log_t, log_code, n_log, y
        if h < 1e-10:
            n_tiny += 1
            if n_tiny > 50:
                return ERR_ZENO, t, rec_t, rec_y, rec_aux, rec_modes, log_t, log_code, n_log, y
        else:
            n_tiny = 0
        # --- handle the event ----------------------------------------------------------
        if ev >= 0:
            code = 0
            if ev == EV_TRIGGER:
                code = LOG_TRIGGER
                triggered = True
            elif ev == EV_FILL:
                code = LOG_FILL
                filled = True
                y[XF] = 1.0
            elif ev == EV_P1:
                code = LOG_P1_CROSS
            elif ev == EV_P2:
                code = LOG_P2_CROSS
            else:
                ri = P[R1] if ev == EV_CL1 else P[R2]
                mi = m1 if ev == EV_CL1 else m2
                if mi != 0:
                    # slip reached zero: lock if the capacity holds the constraint torque
                    if (m2 if ev == EV_CL1 else m1) == 0:
                        return (ERR_BOTH_LOCKED, t, rec_t, rec_y, rec_aux, rec_modes, log_t,
                                log_code, n_log, y)
                    mom = P[JT] * ri * y[WT] + P[JO] * y[WO]
                    y[WO] = mom / (P[JT] * ri * ri + P[JO])
                    y[WT] = ri * y[WO]
                    if ev == EV_CL1:
                        rhs(t, y, 0, m2, filled, tcmd, P, knodes, trnodes, enodes, tc, coff,
                            con, creq, cred, has_req, dummy, aux)
                        if abs(aux[A_TC1]) <= aux[A_CAP1]:
                            m1 = 0
                            code = LOG_LOCK1
                        else:
                            m1 = -m1
                    else:
                        rhs(t, y, m1, 0, filled, tcmd, P, knodes, trnodes, enodes, tc, coff,
                            con, creq, cred, has_req, dummy, aux)
                        if abs(aux[A_TC2]) <= aux[A_CAP2]:
                            m2 = 0
                            code = LOG_LOCK2
                        else:
                            m2 = -m2
                else:
                    # capacity exceeded: slip in the direction of the constraint torque
                    if ev == EV_CL1:
                        m1 = 1 if aux[A_TC1] >= 0.0 else -1
                        code = LOG_UNLOCK1
                    else:
                        m2 = 1 if aux[A_TC2] >= 0.0 else -1
                        code = LOG_UNLOCK2
            if code != 0:
                if n_log >= max_log:
                    return (ERR_LOG_FULL, t, rec_t, rec_y, rec_aux, rec_modes, log_t, log_code,
                            n_log, y)
                log_t[n_log] = t
                log_code[n_log] = code
                n_log += 1
            if ev == EV_TRIGGER and stop_on_trigger:
                return OK, t, rec_t, rec_y, rec_aux, rec_modes, log_t, log_code, n_log, y
        st = rhs(t, y, m1, m2, filled, tcmd, P, knodes, trnodes, enodes, tc, coff, con, creq,
                 cred, has_req, dummy, aux)
        event_values(y, aux, m1, m2, filled, triggered, P, g0)
        if on_grid and k >= rec_k0 and i_rec < n_rec:
            rec_t[i_rec] = t
            rec_y[i_rec] = y
            rec_aux[i_rec] = aux
            rec_modes[i_rec, 0] = m1
            rec_modes[i_rec, 1] = m2
            rec_modes[i_rec, 2] = 1 if filled else 0
            i_rec += 1
    if stop_on_trigger:
        return ERR_NO_TRIGGER, t, rec_t, rec_y, rec_aux, rec_modes, log_t, log_code, n_log, y
    return OK, t, rec_t[:i_rec], rec_y[:i_rec], rec_aux[:i_rec], rec_modes[:i_rec], log_t, \
        log_code, n_log, y
