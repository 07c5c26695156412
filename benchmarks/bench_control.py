"""Control optimization end to end: numbers of issue 5 and the docs figures.

python benchmarks/bench_control.py [--shifts 20] [--out docs]
Prints gradient-check errors, J reduction (L-BFGS-B and line minimization), the plant
comparison over held-out variations (single model and robust mean over 4 fits).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from shiftlab import plant
from shiftlab.adjoint import central_difference, rel_error
from shiftlab.control import ControlOptions, ShiftControlProblem, plots
from shiftlab.control.fitting import quick_fit
from shiftlab.control.optimize import optimize_control
from shiftlab.control.plant_eval import EVAL_METRICS, evaluate_result
from shiftlab.control.problem import RobustControlProblem


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shifts", type=int, default=20)
    ap.add_argument("--out", default="docs")
    a = ap.parse_args()
    exps = plant.ensemble(4, seed=11)
    t0 = time.time()
    fits = [quick_fit(e, max_iter=300) for e in exps]
    print(f"4 quick fits: {time.time() - t0:.1f} s, costs {[round(f.cost, 5) for f in fits]}")
    opt = ControlOptions(clutch_window_start_s=0.15)
    P = ShiftControlProblem(fits[0], exps[0], opt)
    x = P.x_from_profiles(*P.initial_profiles())
    J, g = P.value_and_grad(x)
    n0 = P.n_knots[0]
    idx = [3, n0 // 2, n0 + 2, n0 + P.n_knots[1] // 2, x.size - 3]
    fd = central_difference(lambda v: P.value(x + np.eye(x.size)[idx].T @ v), np.zeros(len(idx)),
                            rel_step=1e-4)
    print(f"gradient check (knots {idx}): rel err vs FD {rel_error(g[idx], fd):.2e}")
    out = {}
    for name in ("lbfgsb", "linemin"):
        t0 = time.time()
        r = optimize_control(P, optimizer=name, max_iter=200 if name == "lbfgsb" else 60)
        out[name] = r
        print(f"{name}: J {r.cost_initial:.4g} -> {r.cost_final:.4g} "
              f"(ratio {r.cost_final / r.cost_initial:.3f}) in {r.iterations} it, {r.status}, "
              f"{time.time() - t0:.1f} s; breakdown {r.breakdown}")
    single = out["lbfgsb"]
    rob = optimize_control(RobustControlProblem(
        [ShiftControlProblem(f, e, opt) for f, e in zip(fits, exps, strict=True)]))
    print(f"robust (4 models): J {rob.cost_initial:.4g} -> {rob.cost_final:.4g}")
    res = {}
    for lab, r in (("single", single), ("robust", rob)):
        ev = evaluate_result(r, n_shifts=a.shifts, seed=99, keep_trajectories=(lab == "single"))
        res[lab] = ev
        print(f"\n{lab}: plant over {a.shifts} held-out variations (seed 99)")
        for k in EVAL_METRICS:
            b, o = ev["baseline"]["mean"][k], ev["optimized"]["mean"][k]
            print(f"  {k:16s} baseline {b:9.4g}  optimized {o:9.4g}  {ev['change_pct'][k]:+7.1f} %")
    mo = P.measured_output_mean
    plots.plot_inputs(single).savefig(f"{a.out}/fig4_control_inputs.png", dpi=110)
    plots.plot_outputs(single, mo).savefig(f"{a.out}/fig5_control_outputs.png", dpi=110)
    ev = res["single"]
    plots.plot_plant_comparison(ev["baseline"]["trajectories"][:8],
                                ev["optimized"]["trajectories"][:8]).savefig(
        f"{a.out}/control_plant_comparison.png", dpi=110)
    summary = {lab: {"change_pct": v["change_pct"],
                     "baseline": {k: v["baseline"]["mean"][k] for k in EVAL_METRICS},
                     "optimized": {k: v["optimized"]["mean"][k] for k in EVAL_METRICS}}
               for lab, v in res.items()}
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
