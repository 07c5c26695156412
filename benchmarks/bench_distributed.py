"""Distributed ensemble gradient (issue 8): speedup with 1 and 2 Dask workers, overhead.

E shifts (default 10 000) are ``--base`` truth-plant shifts (~60 ms each to simulate)
tiled with small perturbations (0.2 % gain and sensor-size noise per copy).  Rows:

* single process: ``LocalBackend`` (one OutputErrorCost over all E), in this process
* ``1 proc, 4 shards``: the same process, the local:2 shards one after another (the
  per-shift cost depends on the batch size; this isolates the parallel speedup)
* ``local:1``, ``local:2``: ``DaskBackend`` LocalCluster, 1 thread per worker, 2 shards
  per worker (the shards stay in worker memory; θ and q0 blocks go out per iteration)

Per iteration: wall (client view), the busiest worker's compute (its shards in turn),
overhead = wall − that (serialization of q0/∇q0, scheduling, reduction), and a no-op
round trip on the same shards (pure scheduling + transfer cost).  Every process runs
XLA single-threaded so the rows compare like with like.  Timings on a shared machine are
noisy: compare rows of one run.

    python benchmarks/bench_distributed.py [--E 10000] [--base 100] [--reps 3]
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false "
                                   "intra_op_parallelism_threads=1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import shiftlab  # noqa: E402,F401
from shiftlab.data import Experiment  # noqa: E402
from shiftlab.distributed import (  # noqa: E402
    DaskBackend,
    LocalBackend,
    LocalExecutor,
    build_cost,
)
from shiftlab.distributed.shard import ShardResult  # noqa: E402
from shiftlab.identify.problem import IdentificationProblem  # noqa: E402
from shiftlab.models import Combined, TorqueConverter  # noqa: E402

MODELS = {"combined": Combined, "torque-converter": TorqueConverter}


def tiled_ensemble(E: int, base: int, seed: int = 0):
    """E experiments: ``base`` plant shifts, each copy with a 0.2 % gain and noise."""
    from shiftlab.plant import ensemble

    t0 = time.perf_counter()
    src = ensemble(base, seed=seed, rate=100)
    t_plant = time.perf_counter() - t0
    rng = np.random.default_rng(seed + 7)
    exps = []
    for i in range(E):
        b = src[i % base]
        if i < base:
            exps.append(b)
            continue
        ch = {k: v * (1 + 0.002 * rng.standard_normal())
              + 0.001 * np.std(v) * rng.standard_normal(v.size)
              if k != "gear" else v for k, v in b.channels.items()}
        exps.append(Experiment(b.time, ch, {}, f"{b.name}_{i // base:04d}"))
    return src, exps, t_plant


def timed(fn, reps):
    fn()  # warm-up (compiles on the workers)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def _noop(shard, theta, q0):
    return ShardResult(shard.index, shard.n, 0.0, np.zeros_like(theta), np.zeros_like(q0),
                       0.0, os.getpid())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--E", type=int, default=10_000)
    ap.add_argument("--base", type=int, default=100)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--model", default="combined", choices=sorted(MODELS))
    ap.add_argument("--json", default=None, help="also write the numbers to this file")
    a = ap.parse_args(argv)
    model = MODELS[a.model]()
    base, exps, t_plant = tiled_ensemble(a.E, min(a.base, a.E))
    # q0 rule on the base shifts, then tiled; plain model states (no per-shift gain state)
    prob = IdentificationProblem(model, base, nuisance=())
    theta = model.nominal_theta() * 1.02
    q0b = prob.initial_states(theta)
    q0 = q0b[np.arange(a.E) % len(base)]
    print(f"# {a.E} shifts ({len(base)} plant shifts in {t_plant:.1f} s, tiled), model "
          f"{model.name}, K={base[0].time.size}, {os.cpu_count()} CPUs (shared: noisy)")
    out = {"E": a.E, "model": model.name, "rows": []}

    load0 = os.getloadavg()[0]
    # build every backend first, then time them in interleaved rounds (the machine is
    # shared: drifting load hits every row alike); report median and best of the rounds
    nws = [int(w) for w in a.workers.split(",")]
    ns = 2 * max(nws)
    t0 = time.perf_counter()
    local = LocalBackend().build(model, exps)
    rows = {"single process": {"build_s": time.perf_counter() - t0, "cost": local}}
    # the same process, in the local:N shards one after another (the per-shift cost
    # depends on the batch size: this separates that from the parallel speedup)
    rows[f"1 proc, {ns} shards"] = {"cost": build_cost(LocalExecutor(), model, exps,
                                                       n_shards=ns)}
    backends = []
    for nw in nws:
        t0 = time.perf_counter()
        be = DaskBackend(f"local:{nw}")
        be.client  # noqa: B018
        t_up = time.perf_counter() - t0
        t0 = time.perf_counter()
        c = be.build(model, exps)
        rows[f"local:{nw}"] = {"startup_s": t_up, "build_s": time.perf_counter() - t0,
                               "cost": c}
        backends.append(be)
    ref = None
    for r in rows.values():  # first iteration: compiles (workers in parallel)
        t0 = time.perf_counter()
        J, gt, _ = r["cost"].value_and_grad(theta, q0)
        r["first_iter_s"] = time.perf_counter() - t0
        ref = (J, gt) if ref is None else ref
        r["rel_err"] = max(abs(J - ref[0]) / abs(ref[0]),
                           float(np.max(np.abs(gt - ref[1])) / np.max(np.abs(ref[1]))))
        r.update(walls=[], comp=[], ovh=[], noop=[])
    for _ in range(a.reps):
        for name, r in rows.items():
            c = r["cost"]
            t0 = time.perf_counter()
            c.value_and_grad(theta, q0)
            w = time.perf_counter() - t0
            lt = c.last_timing
            dask_row = name.startswith("local:")
            r["walls"].append(w)
            r["comp"].append(lt["compute_critical_s"] if dask_row else w)
            r["ovh"].append(lt["overhead_s"] if dask_row else 0.0)
            if dask_row:
                _, blocks = c._split(theta, q0)
                t0 = time.perf_counter()
                c._ex.map(_noop, theta, blocks)
                r["noop"].append(time.perf_counter() - t0)
    t_loc = float(np.median(rows["single process"]["walls"]))
    for name, r in rows.items():
        c = r.pop("cost")
        w = float(np.median(r["walls"]))
        out["rows"].append({
            "backend": name, "wall_s": w, "wall_best_s": float(min(r["walls"])),
            "compute_s": float(np.median(r["comp"])),
            "overhead_s": float(np.median(r["ovh"])),
            "noop_s": float(np.median(r["noop"])) if r["noop"] else 0.0,
            "speedup": t_loc / w, **{k: v for k, v in r.items()
                                     if k not in ("walls", "comp", "ovh", "noop")},
            "shards": c.n_shards})
    for be in backends:
        be.close()
    out["loadavg"] = [load0, os.getloadavg()[0]]
    print(f"# load average {out['loadavg'][0]:.1f} at the start, {out['loadavg'][1]:.1f} "
          f"at the end; {a.reps} interleaved rounds, medians (best)")
    print(f"{'backend':>17} {'iter [s]':>14} {'busiest wkr':>11} {'overhead':>9} "
          f"{'no-op trip':>10} {'speedup':>8} {'rel err':>8}  first iter")
    for r in out["rows"]:
        it = f"{r['wall_s']:.3f} ({r['wall_best_s']:.2f})"
        print(f"{r['backend']:>17} {it:>14} {r['compute_s']:11.3f} "
              f"{r['overhead_s']:9.3f} {r['noop_s']:10.3f} {r['speedup']:8.2f} "
              f"{r['rel_err']:8.0e}  {r['first_iter_s']:.1f} s")
    c1 = t_loc / a.E
    ov = max(r["overhead_s"] for r in out["rows"])
    out["per_shift_s"] = c1
    print(f"# compute per shift (single process, 1 core): {1e3 * c1:.3f} ms; "
          f"overhead per iteration up to {1e3 * ov:.0f} ms")
    for W in (100, 1000):
        est = 1e6 * c1 / W + ov
        print(f"# estimate for 10^6 shifts on {W} workers: {est:.2f} s per iteration "
              f"(compute {1e6 * c1 / W:.2f} s + overhead ~{ov:.2f} s, q0 in/out 2x48 MB)")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    sys.exit(main() and 0)
