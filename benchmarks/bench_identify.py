"""Time to fit (wall, including JIT): shiftlab (adjoint/Gauss-Newton on the RK4 grid) vs
scipy.optimize.least_squares with finite differences on a solve_ivp simulation of the
same output-error cost.  One run; prints a table with ratios.

    python benchmarks/bench_identify.py [--quick]

Cases: 1. recovery of the 18 torque-converter θ from noise-free model data (3 shifts,
start θ*·(1 ± 20 %), q0 known); 2. the paper's Fig. 2 fit (10 plant shifts).
"""

from __future__ import annotations

import sys
import time
import warnings

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import least_squares

import shiftlab
from shiftlab.identify import GaussNewton, IdentificationProblem, fit
from shiftlab.models import TorqueConverter


def tc_rhs_np(q, th, u):
    nf, nt = q
    yf, yp, npp = u
    r = nf / max(nt, 1e-3)
    return [(th[0] + th[2] * nf + th[3] * nt) * nf + (th[1] + th[4] * nt) * nt
            + th[5] * npp + th[6] * yp + (th[7] * r + th[8]) * yf,
            (th[9] + th[11] * nf + th[12] * nt) * nf + (th[10] + th[13] * nt) * nt
            + th[14] * npp + th[15] * yp + (th[16] * r + th[17]) * yf]


def scipy_fit(prob, theta0, q0, max_nfev):
    t, u, y = prob.t, prob.u, prob.y
    sq = np.sqrt(np.diag(prob.Q))

    def resid(th):
        out = []
        for e in range(u.shape[0]):
            def f(tt, q, e=e):
                ui = [np.interp(tt, t, u[e, :, j]) for j in range(u.shape[2])]
                return tc_rhs_np(q, th, ui)
            s = solve_ivp(f, (t[0], t[-1]), q0[e], t_eval=t, rtol=1e-8, atol=1e-10)
            if not s.success or s.y.shape[1] != t.size:
                return np.full(y[e].size, 1e3).tolist() + out[:0]
            out.append(((s.y.T - y[e]) * sq * np.sqrt(prob.dt)).ravel())
        return np.concatenate(out)

    t0 = time.perf_counter()
    r = least_squares(resid, theta0, method="trf", x_scale=np.abs(theta0), max_nfev=max_nfev)
    return time.perf_counter() - t0, 0.5 * float(r.fun @ r.fun), r.x, int(r.nfev)


def case_recovery():
    m = TorqueConverter()
    th = m.nominal_theta()
    t = np.arange(201) * 0.01
    rng = np.random.default_rng(0)
    E = 3
    u = np.zeros((E, t.size, 3))
    ramp = lambda a, b: np.clip((t - a) / (b - a), 0, 1)  # noqa: E731
    for e in range(E):
        a = 1 + 0.05 * rng.standard_normal(3)
        u[e, :, 0] = 0.4 * a[0] * (1 - 0.25 * ramp(1.1, 1.2) * (1 - ramp(1.5, 1.6)))
        u[e, :, 1] = a[1] * (0.8 - 0.3 * ramp(1.0, 1.15) + 0.15 * ramp(1.15, 1.6))
        u[e, :, 2] = a[2] * (0.18 + 0.01 * t)
    q0 = np.array([0.45, 0.40]) * (1 + 0.01 * rng.standard_normal((E, 2)))
    st = shiftlab.simulate(m, th, q0, t, u).raise_if_invalid().states
    from shiftlab.data import Experiment, Scales
    from shiftlab.data.experiment import SIGNAL_SOURCES
    sc = Scales()
    exps = []
    for e in range(E):
        ch = {SIGNAL_SOURCES[n][0]: Experiment.denormalize(n, u[e, :, j], sc)
              for j, n in enumerate(m.input_names)}
        ch.update({SIGNAL_SOURCES[n][0]: Experiment.denormalize(n, st[e, :, j], sc)
                   for j, n in enumerate(m.state_names)})
        exps.append(Experiment(t, ch, name=f"syn{e}"))
    th_start = th * (1 + 0.2 * np.random.default_rng(1).choice([-1.0, 1.0], th.size))
    return m, th, exps, q0, th_start


def main(quick=False):
    rows = []
    # 1. recovery
    m, th, exps, q0, th_start = case_recovery()
    t0 = time.perf_counter()
    prob = IdentificationProblem(m, exps, estimate_q0="none", Q=1e4)
    r = fit(prob, theta0=th_start, q0=q0, optimizer=GaussNewton(max_iter=60, gtol=1e-13),
            covariance=False)
    w_ours = time.perf_counter() - t0
    e_ours = np.max(np.abs(r.theta_vector() - th) / np.abs(th))
    w_sp, J_sp, x_sp, nf = scipy_fit(prob, th_start, q0, 200 if quick else 2000)
    e_sp = np.max(np.abs(x_sp - th) / np.abs(th))
    rows.append(("1. recovery TC (3 shifts)", w_ours, r.cost, e_ours, w_sp, J_sp, e_sp, nf))
    # 2. Fig. 2
    from shiftlab import plant
    tr = plant.ensemble(10, seed=0)
    t0 = time.perf_counter()
    prob = IdentificationProblem(m, tr)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(prob, optimizer=GaussNewton(max_iter=200), covariance=False)
    w_ours = time.perf_counter() - t0
    th0 = np.array(r.init.get("theta0", r.theta_vector())) if False else None
    from shiftlab.identify import start_point
    th0, _ = start_point(prob)
    w_sp, J_sp, x_sp, nf = scipy_fit(prob, th0, prob.initial_states(th0),
                                     3 if quick else 20)
    rows.append(("2. Fig. 2 TC (10 plant shifts)", w_ours, r.cost, float("nan"), w_sp, J_sp,
                 float("nan"), nf))
    print(f"{'case':34s} {'shiftlab s':>10s} {'J':>10s} {'max rel err':>11s} | "
          f"{'scipy FD s':>10s} {'J':>10s} {'max rel err':>11s} {'nfev':>5s} | {'ratio':>6s}")
    for c, wo, Jo, eo, ws, Js, es, nf in rows:
        print(f"{c:34s} {wo:10.2f} {Jo:10.3g} {eo:11.2e} | {ws:10.2f} {Js:10.3g} {es:11.2e} "
              f"{nf:5d} | {ws / wo:6.1f}x")


def experiments(out="docs", max_iter=100):
    """Issue-4 experiments 2-4 on plant shifts (seed 0) and the figures in ``out``.

    Validation protocol: q0 from the first samples; the per-shift engine-torque gain of a
    held-out shift calibrated on its pre-command window (t < 0) only; the plain gain-1
    number is printed next to it.  Shifts 11-20 are extra held-out shifts.
    """
    import matplotlib

    matplotlib.use("Agg")
    from shiftlab import plant
    from shiftlab.identify import plots, validation
    from shiftlab.models import Combined

    ex = plant.ensemble(21, seed=0)
    tr, va, extra = ex[:10], ex[10], ex[11:]
    warnings.simplefilter("ignore")

    def show(tag, r, prob):
        trf = np.array([list(d.values()) for d in r.fit["train"].values()])
        print(f"{tag}: status {r.status}, {r.iterations} it, {r.timings['total_s']:.0f} s; "
              f"train fit min/mean {np.round(trf.min(0), 1)} / {np.round(trf.mean(0), 1)} "
              f"({', '.join(r.measured)})")
        for split in ("validate", "validate_plain"):
            if split in r.fit:
                print(f"  {split} {va.name}:",
                      {k: round(v, 1) for k, v in r.fit[split][va.name].items()})
        if r.nuisance:
            print("  gain train", {k: round(v["engine_torque"], 3)
                                   for k, v in r.nuisance["train"].items()})
            print("  gain validate", r.nuisance.get("validate"), "truth 1/(1+bias)",
                  round(1 / (1 + va.metadata["engine_torque_bias"]), 3))
        v = validation(prob, r.theta_vector(), extra)
        for key in ("metrics", "metrics_plain"):
            if key in v:
                f = np.array([[m["fit"] for m in d.values()] for d in v[key].values()])
                print(f"  extra held-out shifts 11-20 ({key}): median "
                      f"{np.round(np.median(f, 0), 1)}, min {np.round(f.min(0), 1)}")

    # 2. Fig. 2
    prob = IdentificationProblem(TorqueConverter(), tr)
    r2 = fit(prob, validate=[va], optimizer=GaussNewton(max_iter=max_iter), covariance=False)
    show("2. Fig. 2 TC 10/1", r2, prob)
    plots.fig2(r2, tr[0], va).savefig(f"{out}/fig2_torque_converter.png", dpi=110)
    # 3. Fig. 3
    p3 = IdentificationProblem(Combined(), tr[:1])
    r3 = fit(p3, validate=[va], optimizer=GaussNewton(max_iter=max_iter), covariance=False)
    show("3. Fig. 3 Combined 1 shift", r3, p3)
    plots.fig3(r3, tr[0]).savefig(f"{out}/fig3_combined_single.png", dpi=110)
    # 4. Combined 10/1
    p4 = IdentificationProblem(Combined(), tr)
    r4 = fit(p4, validate=[va], optimizer=GaussNewton(max_iter=max_iter), covariance=False)
    show("4. Combined 10/1", r4, p4)
    plots.fig3(r4, va, split="validate").savefig(f"{out}/identify_combined_validation.png",
                                                 dpi=110)


if __name__ == "__main__":
    if "--experiments" in sys.argv:
        experiments()
    else:
        main("--quick" in sys.argv)
