"""Long horizon (issue 7, target 5): a 1-hour log at 100 Hz (360 000 steps), E = 1.

Gradient of the ``Combined`` output-error cost by the discrete adjoint storing every
stage point vs :class:`CheckpointedAdjoint` (boundary states every ``segment`` steps).
Memory: XLA's compiled temp-buffer size (``memory_analysis``, exact for the jitted
gradient) and each variant's peak RSS in its own subprocess.  Times are medians of a few
interleaved calls (noisy shared machine: read the ratio).

    python benchmarks/bench_long.py [--hours 1] [--segment 2000]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
from bench_core import peak_rss_MB, run_child  # noqa: E402

MEASURED = ["engine_speed", "turbine_speed", "propshaft_speed", "propshaft_torque"]


def long_problem(hours=1.0, fs=100.0):
    import shiftlab
    from shiftlab.models import Combined

    m = Combined()
    K = int(round(hours * 3600 * fs)) + 1
    t = np.arange(K) / fs
    # a shift every 3 s: the 3-s shift pattern repeated, with slow variation
    period = 300
    base = np.arange(period) / fs
    from helpers import shift_inputs
    u1 = shift_inputs(m, base, 1, 0)[0]
    u = np.tile(u1, (K // period + 1, 1))[:K][None]
    u = u * (1 + 0.05 * np.sin(2 * np.pi * t / 600.0))[None, :, None]
    q0 = np.array([[0.45, 0.40, 0.18, 0.50, 0.50, 0.80]])
    th = m.nominal_theta()
    y = shiftlab.simulate(m, th, q0, t, u).raise_if_invalid().states[..., m.state_index(MEASURED)]
    y = y + 0.005 * np.random.default_rng(0).standard_normal(y.shape)
    cost = shiftlab.OutputErrorCost(m, t, u, y, MEASURED, R0=1.0, Rbar=1e-3, theta_ref=th)
    return cost, th * (1 + 0.02 * np.random.default_rng(1).standard_normal(th.size)), q0


def run_one(kind, hours, segment, reps):
    from shiftlab.adjoint import DiscreteAdjoint
    from shiftlab.adjoint import cost as cm
    from shiftlab.adjoint.checkpointed import CheckpointedAdjoint

    cost, th, q0 = long_problem(hours)
    T, Q, D = cost._args(th, q0, None)
    adj = DiscreteAdjoint() if kind == "store" else CheckpointedAdjoint(segment)
    comp = cm._value_and_grad.lower(adj, cost.spec, T, Q, D, ("theta",)).compile()
    ma = comp.memory_analysis()
    f = lambda: cm._value_and_grad(adj, cost.spec, T, Q, D, ("theta",))  # noqa: E731
    out = jax.block_until_ready(f())
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t0)
    fw = lambda: cm._value(cost.spec, T, Q, D)  # noqa: E731
    jax.block_until_ready(fw())
    tf = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fw())
        tf.append(time.perf_counter() - t0)
    return dict(kind=kind, steps=int(T.size and D.h.shape[0]), time_s=float(np.median(ts)),
                forward_s=float(np.median(tf)),
                temp_MB=ma.temp_size_in_bytes / 2**20 if ma else None,
                maxrss_MB=peak_rss_MB(),
                grad=np.asarray(out[1]).tolist())


def measure(hours=1.0, segment=2000, reps=3):
    res = {}
    for kind in ("store", "checkpointed"):
        res[kind] = {"kind": kind, **run_child([__file__, "--child", kind, "--hours", hours,
                                                "--segment", segment, "--reps", reps])}
    if all("grad" in r for r in res.values()):
        a, b = (np.array(res[k]["grad"]) for k in ("store", "checkpointed"))
        res["rel_err"] = float(np.linalg.norm(a - b) / np.linalg.norm(a))
    return res


def table(res, segment) -> str:
    lines = ["| variant | steps | gradient [s] | forward [s] | × forward | XLA temp [MB] | "
             "peak RSS [MB] |", "|---|---:|---:|---:|---:|---:|---:|"]
    for k, lbl in (("store", "discrete adjoint, all stage points stored"),
                   ("checkpointed", f"CheckpointedAdjoint(segment={segment})")):
        r = res[k]
        if "error" in r:
            lines.append(f"| {lbl} | failed: {r['error']} | | | | | |")
            continue
        lines.append(f"| {lbl} | {r['steps']} | {r['time_s']:.3f} | {r['forward_s']:.3f} | "
                     f"{r['time_s'] / r['forward_s']:.2f} | {r['temp_MB']:.1f} | "
                     f"{r['maxrss_MB']:.0f} |")
    if "rel_err" in res:
        s, c = res["store"], res["checkpointed"]
        lines.append(f"\ncheckpointed / stored compute: {c['time_s'] / s['time_s']:.2f}×; "
                     f"gradient rel. difference {res['rel_err']:.1e}")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--segment", type=int, default=2000)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--child")
    a = ap.parse_args(argv)
    if a.child:
        import shiftlab  # noqa: F401  (float64)
        print(json.dumps(run_one(a.child, a.hours, a.segment, a.reps)))
        return None
    res = measure(a.hours, a.segment, a.reps)
    print(table(res, a.segment))
    return res


if __name__ == "__main__":
    main()
