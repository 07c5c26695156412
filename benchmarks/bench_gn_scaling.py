"""Gauss-Newton on large ensembles: the dense Jacobian against the arrow (issue 4/7).

    python benchmarks/bench_gn_scaling.py [--sizes 10 50 200 1000] [--iters 4]
        [--dense-max 200]

`Combined` (38 θ; per shift its engine-torque gain free, its unmeasured states set by the
first-sample rule: the defaults) on E plant shifts; plain Levenberg-Marquardt steps from
the equation-error start.  The dense Jacobian is run up to ``--dense-max`` shifts; beyond,
the table gives the size of the dense q0 block it would allocate (E·K·m rows × E·n
columns, before the free ones are picked).  Each
(E, Jacobian) runs in its own process (peak RSS is that fit's): the median seconds per
iteration after the first (compiled), the process's peak RSS, and the final J of both
(the arrow's solve is exact: the same iterates to rounding).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

ONE = r"""
import json, sys, time, warnings, importlib
import numpy as np
from shiftlab import plant
from shiftlab.identify import IdentificationProblem, fit
from shiftlab.identify.optimizers import GaussNewton
from shiftlab.models import Combined
F = importlib.import_module("shiftlab.identify.fit")
E, arrow, iters = int(sys.argv[1]), sys.argv[2] == "arrow", int(sys.argv[3])
prob = IdentificationProblem(Combined(), plant.ensemble(E, seed=0))
F.ARROW_MIN_SHIFTS = 1 if arrow else 10 ** 9
ts = []
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    r = fit(prob, optimizer=GaussNewton(max_iter=iters, geodesic=False), covariance=False,
            train_validated=False, callback=lambda *a: ts.append(time.perf_counter()))
E_, K, m = prob.y.shape
with open("/proc/self/status") as f:  # VmHWM: ru_maxrss counts the forking parent's too
    rss = next(int(ln.split()[1]) / 1024 for ln in f if ln.startswith("VmHWM:"))
print(json.dumps({"s_per_iter": float(np.median(np.diff(ts))), "J": r.cost,
                  "rss_MB": rss,
                  "columns": int(38 + prob.q0_mask.sum()),
                  "dense_q0_GB": E_ * K * m * E_ * prob.model.n_states * 8 / 1e9}))
"""


def measure(sizes, iters: int, dense_max: int = 200) -> list[dict]:
    rows = []
    for E in sizes:
        row = {"E": E}
        for kind in ("dense", "arrow"):
            if kind == "dense" and E > dense_max:
                row[kind] = None
                continue
            p = subprocess.run([sys.executable, "-c", ONE, str(E), kind, str(iters)],
                               capture_output=True, text=True)
            if p.returncode:
                row[kind] = {"error": (p.stderr.strip().splitlines() or ["?"])[-1]}
            else:
                row[kind] = json.loads(p.stdout.strip().splitlines()[-1])
        rows.append(row)
    return rows


def table(rows) -> str:
    out = ["| E | columns | dense s/iter | arrow s/iter | dense / arrow | dense peak RSS [MB] "
           "| arrow peak RSS [MB] | J dense | J arrow |", "|---:|---:|---:|---:|---:|---:|---:|"
           "---:|---:|"]
    for r in rows:
        d, a = r["dense"], r["arrow"]
        if "error" in (d or {}) or "error" in a:
            out.append(f"| {r['E']} | - | {(d or {}).get('error', '')} | "
                       f"{a.get('error', '')} | | | | | |")
            continue
        if d is None:
            out.append(f"| {r['E']} | {a['columns']} | not run (its dense q0 block: "
                       f"{a['dense_q0_GB']:.0f} GB) | {a['s_per_iter']:.3f} | | | "
                       f"{a['rss_MB']:.0f} | | {a['J']:.10g} |")
            continue
        out.append(f"| {r['E']} | {d['columns']} | {d['s_per_iter']:.3f} | "
                   f"{a['s_per_iter']:.3f} | {d['s_per_iter'] / a['s_per_iter']:.1f} | "
                   f"{d['rss_MB']:.0f} | {a['rss_MB']:.0f} | {d['J']:.10g} | {a['J']:.10g} |")
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 50, 200, 1000])
    ap.add_argument("--iters", type=int, default=4)
    ap.add_argument("--dense-max", type=int, default=200)
    a = ap.parse_args(argv)
    print(table(measure(a.sizes, a.iters, a.dense_max)))


if __name__ == "__main__":
    main()
