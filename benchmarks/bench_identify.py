"""Time to fit (wall, JIT included): shiftlab vs scipy.optimize.least_squares with
finite differences on a solve_ivp simulation of the same output-error cost.

    python benchmarks/bench_identify.py [--quick] [--budget SECONDS]

Cases (issue 4 experiment 5 / issue 7 target 3): 1. recovery of the 18 torque-converter
θ from noise-free model data (3 shifts, start θ*·(1 ± 20 %), q0 known); 2. the paper's
Fig. 2 fit, TorqueConverter on 10 plant shifts; 3. the paper's Fig. 3 fit, Combined (38 θ
+ the hidden Υp1, Υp2 start values) on one plant shift.  shiftlab runs with its defaults
(Gauss-Newton on the discrete adjoint's forward-mode Jacobian, equation-error start;
Combined stability-constrained) and the persistent compilation cache off, so its time
includes every JIT compile.  SciPy starts from the same θ0 and is stopped when its data
cost reaches shiftlab's final one ("same or better fit"), when it converges, or at the
budget; a SciPy run that never gets there gives a lower bound on the ratio (">").
"""

from __future__ import annotations

import os

os.environ.setdefault("SHIFTLAB_JAX_CACHE", "0")  # cold JIT: time-to-fit includes it

import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

# module imports are not part of a time to fit (SciPy's side imports before timing too;
# shiftlab imports scipy.signal at its first fit, not at `import shiftlab`)
import scipy.signal  # noqa: E402, F401
from scipy.integrate import solve_ivp  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

import shiftlab  # noqa: E402
from shiftlab.adjoint.terms import trapezoid_weights  # noqa: E402
from shiftlab.identify import GaussNewton, IdentificationProblem, fit  # noqa: E402
from shiftlab.identify.optimizers import resolve_geodesic  # noqa: E402
from shiftlab.models import Combined, TorqueConverter  # noqa: E402


def tc_rhs_np(q, th, u):
    """Eq. (3) in plain NumPy/Python (what a SciPy user writes)."""
    nf, nt = q[0], q[1]
    yf, yp, npp = u
    r = nf / max(nt, 1e-3)
    return [(th[0] + th[2] * nf + th[3] * nt) * nf + (th[1] + th[4] * nt) * nt
            + th[5] * npp + th[6] * yp + (th[7] * r + th[8]) * yf,
            (th[9] + th[11] * nf + th[12] * nt) * nf + (th[10] + th[13] * nt) * nt
            + th[14] * npp + th[15] * yp + (th[16] * r + th[17]) * yf]


def combined_rhs_np(q, th, u):
    """Eqs. (3) & (4) in plain NumPy/Python."""
    nf, nt, npp, y1, y2, yp = q
    yf, c0, c1 = u
    t = lambda k: th[k - 1]  # noqa: E731
    dnf, dnt = tc_rhs_np((nf, nt), th, (yf, yp, npp))
    return [dnf, dnt, t(19) * npp + t(20) * yp,
            t(21) * y1 + t(22) * y2 + t(23) * yp + t(24) * yf + t(25) * c0 + t(36) * c1,
            t(26) * y1 + t(27) * y2 + t(28) * yp + t(29) * yf + t(30) * c0 + t(37) * c1,
            t(31) * y1 + t(32) * y2 + t(33) * yp + t(34) * yf + t(35) * c0 + t(38) * c1]


class _Reached(Exception):
    pass


def scipy_fit(prob, rhs, theta0, q0, target, budget_s, free_q0=()):
    """least_squares (trf, FD Jacobian) on solve_ivp; stops at J <= target or the budget.

    free_q0: state indices whose start values are variables too (per shift).  Returns
    (wall s, best J, θ, nfev, how it stopped).
    """
    t, u, y = prob.t, prob.u, prob.y
    E, n = q0.shape
    meas = prob.meas_idx
    sw = np.sqrt(trapezoid_weights(t))[:, None] * np.sqrt(np.diag(prob.Q))[None, :]
    p = theta0.size
    fq = list(free_q0)
    best = {"J": np.inf, "x": None, "n": 0}
    t_start = time.perf_counter()

    def resid(x):
        th, qv = x[:p], q0.copy()
        if fq:
            qv[:, fq] = x[p:].reshape(E, len(fq))
        out = []
        for e in range(E):
            def f(tt, q, e=e):
                return rhs(q, th, [np.interp(tt, t, u[e, :, j]) for j in range(u.shape[2])])
            s = solve_ivp(f, (t[0], t[-1]), qv[e], t_eval=t, rtol=1e-8, atol=1e-10)
            if not s.success or s.y.shape[1] != t.size:
                return np.full(y.size, 1e3)
            out.append(((s.y.T[:, meas] - y[e]) * sw).ravel())
        r = np.concatenate(out)
        J = 0.5 * float(r @ r)
        best["n"] += 1
        if J < best["J"]:
            best.update(J=J, x=x.copy())
        if J <= target:
            raise _Reached
        if time.perf_counter() - t_start > budget_s:
            raise TimeoutError
        return r

    x0 = np.concatenate([theta0, q0[:, fq].ravel()]) if fq else theta0.copy()
    scale = np.maximum(np.abs(x0), 0.05 * np.median(np.abs(theta0)))
    how = "converged"
    try:
        least_squares(resid, x0, method="trf", x_scale=scale, max_nfev=10**6)
    except _Reached:
        how = "reached"
    except TimeoutError:
        how = "budget"
    wall = time.perf_counter() - t_start
    return wall, best["J"], best["x"][:p], best["n"], how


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


def _ours(prob, t_case, trace=None, **kw):
    """One shiftlab fit; trace (list) gets (seconds since t_case, J) per iteration."""
    def cb(it, J, g):
        if trace is not None:
            trace.append((time.perf_counter() - t_case, float(J)))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit(prob, covariance=False, callback=cb, **kw)


def _data_cost(prob, r) -> float:
    """The fitted θ's data cost, as SciPy's side computes it (after the clocks stop)."""
    return float(prob.cost().value(r.theta_vector(), r.q0_array))


def ours_cases(warm: bool = True):
    """The three cases fitted by shiftlab: per case a dict with the problem, the start,
    the wall time of the first fit in this process (problem set-up and every JIT compile
    included), of the same fit again (warm), J and the per-iteration (time, J) trace.
    warm=False: the first-fit walls only (the cache column's child processes)."""
    from shiftlab import plant
    from shiftlab.identify import start_point

    out = []
    # 1. recovery: q0 known and a tight tolerance (the recovery test's setting)
    m, th, exps, q0, th_start = case_recovery()
    t0 = time.perf_counter()
    prob = IdentificationProblem(m, exps, estimate_q0="none", Q=1e4, nuisance=())
    kw = dict(theta0=th_start, q0=q0)
    opt = lambda: GaussNewton(max_iter=60, gtol=1e-13)  # noqa: E731
    trace = []
    r = _ours(prob, t0, trace, optimizer=opt(), **kw)
    w = time.perf_counter() - t0
    if warm:
        t1 = time.perf_counter()
        _ours(prob, t1, optimizer=opt(), **kw)
        ww = time.perf_counter() - t1
        e_ours = float(np.max(np.abs(r.theta_vector() - th) / np.abs(th)))
        out.append(dict(case="1. recovery TC (3 shifts)", prob=prob, rhs=tc_rhs_np,
                        th0=th_start, q0=q0, free_q0=(), wall=w, warm=ww,
                        J=_data_cost(prob, r), trace=trace, it=r.iterations, truth=th,
                        note=f"max rel err {e_ours:.1e}"))
    else:
        out.append(dict(wall=w, trace=trace))
    # 2. Fig. 2: TorqueConverter, 10 plant shifts, plain θ (no per-shift nuisance gain:
    #    SciPy fits the same cost);  3. Fig. 3: Combined, one plant shift (stability-
    #    constrained, the default)
    shifts = plant.ensemble(11, seed=0)
    for name, model, n, rhs in (
            ("2. Fig. 2 TC (10 plant shifts)", TorqueConverter(), 10, tc_rhs_np),
            ("3. Fig. 3 Combined (1 plant shift)", Combined(), 1, combined_rhs_np)):
        tr = shifts[:n]
        t0 = time.perf_counter()
        prob = (IdentificationProblem(model, tr, nuisance=()) if n > 1
                else IdentificationProblem(model, tr))
        trace = []
        r = _ours(prob, t0, trace)
        w = time.perf_counter() - t0
        if not warm:
            out.append(dict(wall=w, trace=trace))
            continue
        t1 = time.perf_counter()
        _ours(prob, t1)
        ww = time.perf_counter() - t1
        th0, _ = start_point(prob)  # SciPy's start (not timed)
        out.append(dict(case=name, prob=prob, rhs=rhs, th0=th0, q0=prob.initial_states(th0),
                        free_q0=prob.unmeas_idx if n == 1 else (), wall=w, warm=ww,
                        J=_data_cost(prob, r), trace=trace, it=r.iterations,
                        note=f"{r.iterations} it"))
    return out


def _child_walls(env, n_runs=1):
    """[(first-fit wall, its (t, J) trace)] per case from the last of ``n_runs`` fresh
    processes run with ``env`` (None when a child fails)."""
    from bench_core import run_child

    walls = None
    for _ in range(n_runs):
        walls = run_child([__file__, "--ours-only"], env=env, timeout=1800)
        if isinstance(walls, dict) and "error" in walls:
            print(f"child failed: {walls['error']}", file=sys.stderr)
            return None
    return walls


def _cache_walls(n_runs=2):
    """First-fit walls in fresh processes sharing one persistent compilation cache: the
    last run is a user's second session (compiled programs loaded from disk)."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        return _child_walls({**os.environ, "SHIFTLAB_JAX_CACHE": "1",
                             "SHIFTLAB_JAX_CACHE_DIR": d}, n_runs)


def _precompile_walls(rounds=3):
    """Cold first fits in fresh processes, compiles started ahead (the default) and not
    (SHIFTLAB_PRECOMPILE=0), alternated ``rounds`` times: per case the medians
    (wall on, wall off, to-J on, to-J off) with J the given case's SciPy J (set later)."""
    runs = {"1": [], "0": []}
    for _ in range(rounds):
        for flag in ("1", "0"):
            w = _child_walls({**os.environ, "SHIFTLAB_JAX_CACHE": "0",
                              "SHIFTLAB_PRECOMPILE": flag})
            if w is None:
                return None
            runs[flag].append(w)
    return runs


def _median_to(runs, k, J):
    """Median over runs of case k's first-fit wall and of its time to reach J."""
    walls = [r[k]["wall"] for r in runs]
    reach = [next((t for t, Jt in r[k]["trace"] if Jt <= J), np.nan) for r in runs]
    return float(np.median(walls)), float(np.median(reach))


def main(quick=False, budget_s=None):
    budget_s = budget_s or (60.0 if quick else 600.0)
    cases = ours_cases()
    cached = _cache_walls()
    pre = _precompile_walls()
    rows = []
    for k, c in enumerate(cases, 1):
        sp = scipy_fit(c["prob"], c["rhs"], c["th0"], c["q0"], c["J"], budget_s,
                       free_q0=c["free_q0"])
        ns = (f"max rel err {np.max(np.abs(sp[2] - c['truth']) / np.abs(c['truth'])):.1e}"
              if "truth" in c else "")
        # shiftlab's time (from the case's start, JIT included) to SciPy's final cost
        reach = next((t for t, J in c["trace"] if J <= sp[1]), None)
        rows.append((c, sp, ns, reach, None if cached is None else cached[k - 1]["wall"]))
    print(f"SciPy budget {budget_s:.0f} s per case; shiftlab JIT cold (compile cache off)")
    print("shiftlab s: first fit in this process (every JIT compile included); warm: the "
          "same fit again (compiled); cache: first fit in a new process whose persistent "
          "compilation cache a previous process filled (a user's second session); to-SciPy-J:"
          " seconds until shiftlab's objective (first fit, cold; for 3. it includes the "
          "stability penalty, so an upper bound on its cost) was at or below SciPy's final cost"
          "; stopped: reached = SciPy's cost got down to shiftlab's, converged = SciPy "
          "stopped at a worse cost, budget = still worse; ratios = SciPy s / shiftlab s")
    print(f"{'case':36s} {'shiftlab s':>10s} {'warm s':>7s} {'cache s':>7s} {'J':>10s} | "
          f"{'scipy s':>8s} {'J':>10s} {'nfev':>6s} {'stopped':>9s} | {'ratio':>6s} "
          f"{'warm':>6s} {'cache':>6s} {'to-SciPy-J':>10s}  notes")
    for c, (ws, Js, _, nf, how), ns, reach, wc in rows:
        gt = ">" if how == "budget" else ""
        cs = f"{wc:7.2f}" if wc else f"{'-':>7s}"
        cr = f"{gt}{ws / wc:5.0f}x" if wc else f"{'-':>6s}"
        rr = (f"{gt}{ws / reach:5.0f}x ({reach:.2f} s)" if reach and how == "converged"
              else "-")
        print(f"{c['case']:36s} {c['wall']:10.2f} {c['warm']:7.2f} {cs} {c['J']:10.3g} | "
              f"{ws:8.1f} {Js:10.3g} {nf:6d} {how:>9s} | {gt}{ws / c['wall']:5.1f}x "
              f"{gt}{ws / c['warm']:5.0f}x {cr} {rr:>10s}  {c['note']}; {ns}")
    if pre is not None:
        print("\ncompiles started ahead on compile threads (the default) vs not "
              "(SHIFTLAB_PRECOMPILE=0): cold first fits in fresh processes, the two "
              f"alternated {len(pre['1'])} times, medians; to-SciPy-J as above")
        print(f"{'case':36s} {'on s':>6s} {'off s':>6s} {'off/on':>6s} | {'on to-J':>7s} "
              f"{'off to-J':>8s} {'off/on':>6s} | {'ratio on':>8s} {'ratio off':>9s}")
        for k, (c, (ws, Js, *_), *_r) in enumerate(rows):
            w1, r1 = _median_to(pre["1"], k, Js)
            w0, r0 = _median_to(pre["0"], k, Js)
            print(f"{c['case']:36s} {w1:6.2f} {w0:6.2f} {w0 / w1:6.2f} | {r1:7.2f} "
                  f"{r0:8.2f} {r0 / r1:6.2f} | {ws / r1:7.0f}x {ws / r0:8.0f}x")
    return rows


def experiments(out=None, max_iter=200, offgoing="capacity", only=(2, 3, 4),
                nuisance_fit="joint"):
    """Issue-4 experiments 2-4 on plant shifts (seed 0) and the figures in ``out``.

    ``offgoing``: the Combined model's off-going clutch input (capacity, the paper's; or
    load_share), for experiments 3 and 4; ``only``: which experiments to run;
    ``nuisance_fit``: how training sets the per-shift gains (joint or pre_window; the
    figures get a ``_pre_window`` suffix).

    Validation protocol: q0 from the first samples; the per-shift engine-torque gain of a
    held-out shift calibrated on its pre-command window (t < 0) only; the plain gain-1
    number is printed next to it.  Shifts 11-20 are extra held-out shifts.
    """
    import matplotlib

    matplotlib.use("Agg")
    from pathlib import Path

    from shiftlab import plant
    from shiftlab.identify import plots, validation
    from shiftlab.models import Combined, combined_options

    out = Path(__file__).resolve().parent.parent / "docs" if out is None else Path(out)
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
        for what, shifts in (("extra held-out shifts 11-20", extra),
                             ("training shifts validated as held-out ones", prob.experiments)):
            v = validation(prob, r.theta_vector(), shifts)
            for key in ("metrics", "metrics_plain"):
                if key in v:
                    f = np.array([[m["fit"] for m in d.values()] for d in v[key].values()])
                    print(f"  {what} ({key}): median "
                          f"{np.round(np.median(f, 0), 1)}, min {np.round(f.min(0), 1)}")

    og = "" if offgoing == "capacity" else f"_{offgoing}"
    nf = "" if nuisance_fit == "joint" else f"_{nuisance_fit}"  # 1 shift: no gains
    kw = dict(nuisance_fit=nuisance_fit)

    def gn(n_shifts):  # the package default's steps (geodesic = "auto") for n shifts
        return GaussNewton(max_iter=max_iter, geodesic=resolve_geodesic("auto", n_shifts))
    if 2 in only:  # Fig. 2
        prob = IdentificationProblem(TorqueConverter(), tr, **kw)
        r2 = fit(prob, validate=[va], optimizer=gn(len(tr)),
                 covariance=False)
        show("2. Fig. 2 TC 10/1", r2, prob)
        plots.fig2(r2, tr[0], va).savefig(f"{out}/fig2_torque_converter{nf}.png", dpi=110)
    if 3 in only:  # Fig. 3
        p3 = IdentificationProblem(Combined(**combined_options(offgoing)), tr[:1])
        r3 = fit(p3, validate=[va], optimizer=gn(1),
                 covariance=False)
        show(f"3. Fig. 3 Combined 1 shift (offgoing {offgoing})", r3, p3)
        plots.fig3(r3, tr[0]).savefig(f"{out}/fig3_combined_single{og}.png", dpi=110)
    if 4 in only:  # Combined 10/1
        p4 = IdentificationProblem(Combined(**combined_options(offgoing)), tr, **kw)
        r4 = fit(p4, validate=[va], optimizer=gn(len(tr)),
                 covariance=False)
        show(f"4. Combined 10/1 (offgoing {offgoing})", r4, p4)
        plots.fig3(r4, va, split="validate").savefig(
            f"{out}/identify_combined_validation{og}{nf}.png", dpi=110)


if __name__ == "__main__":
    if "--experiments" in sys.argv:
        a = sys.argv
        experiments(offgoing=a[a.index("--offgoing") + 1] if "--offgoing" in a else "capacity",
                    only=tuple(int(k) for k in a[a.index("--only") + 1].split(","))
                    if "--only" in a else (2, 3, 4),
                    out=a[a.index("--out") + 1] if "--out" in a else None,
                    nuisance_fit=a[a.index("--nuisance-fit") + 1] if "--nuisance-fit" in a
                    else "joint")
    elif "--ours-only" in sys.argv:  # child of _cache_walls
        import json

        print(json.dumps(ours_cases(warm=False)))
    else:
        b = sys.argv[sys.argv.index("--budget") + 1] if "--budget" in sys.argv else None
        main("--quick" in sys.argv, float(b) if b else None)
