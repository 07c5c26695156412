"""Core benchmark (issue 2): cost and cost+gradient on the standard problem.

Standard problem: ``Combined``, 10 experiments × 301 samples, Δt = 10 ms, float64,
4 measured states.  Prints one table with every row as a multiple of this package's
jit forward cost, measured in the same run (the machines are noisy: compare ratios).

    python benchmarks/bench_core.py [--reps 200]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import shiftlab  # noqa: E402,F401  (enables float64)
from shiftlab.adjoint import AutoDiff, ContinuousAdjoint, DiscreteAdjoint  # noqa: E402
from shiftlab.adjoint import cost as cost_mod  # noqa: E402
from shiftlab.models import Combined  # noqa: E402

MEASURED = ["engine_speed", "turbine_speed", "propshaft_speed", "propshaft_torque"]


def standard_problem(E=10, K=301, dt=0.01, seed=0):
    """The standard identification problem on data from the model itself (+ noise)."""
    from helpers import initial_states, shift_inputs

    m = Combined()
    t = np.arange(K) * dt
    u = shift_inputs(m, t, E, seed)
    q0 = initial_states(m, E, seed)
    th = m.nominal_theta()
    y = shiftlab.simulate(m, th, q0, t, u).states[..., m.state_index(MEASURED)]
    y = y + 0.005 * np.random.default_rng(seed).standard_normal(y.shape)
    cost = shiftlab.OutputErrorCost(m, t, u, y, MEASURED, R0=1.0, Rbar=1e-3, theta_ref=th)
    rng = np.random.default_rng(seed + 1)
    return cost, th * (1 + 0.05 * rng.standard_normal(th.size)), q0


def best_time(fn, reps: int) -> float:
    """Median wall time [s] of ``fn()`` (blocked until ready) after a warm-up call."""
    jax.block_until_ready(fn())
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def peak_rss_MB() -> float:
    """This process's peak RSS (VmHWM; unlike ru_maxrss not inherited from a forking parent)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def run_child(argv, env=None, timeout=None) -> dict:
    """Run ``python *argv`` in a fresh process; the JSON value on its last stdout line,
    or ``{"error": ...}`` (its last stderr line, a timeout, or no JSON) when it fails."""
    import json
    import subprocess

    try:
        p = subprocess.run([sys.executable, *map(str, argv)], capture_output=True, text=True,
                           env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s"}
    if p.returncode:
        return {"error": (p.stderr.strip().splitlines() or [f"exit {p.returncode}"])[-1]}
    try:
        return json.loads(p.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        return {"error": "no JSON on the child's last output line"}


def rows(cost, theta, q0, reps):
    th, q, d = cost._args(theta, q0, None)
    spec = cost.spec
    fwd = lambda: cost_mod._value(spec, th, q, d)  # noqa: E731
    out = [("forward cost (jit, lax.scan RK4)", best_time(fwd, reps))]
    for label, adj in [("cost+gradient, discrete adjoint", DiscreteAdjoint()),
                       ("cost+gradient, continuous adjoint (eq. 9)", ContinuousAdjoint()),
                       ("cost+gradient, jax.grad through lax.scan", AutoDiff())]:
        f = lambda adj=adj: cost_mod._value_and_grad(adj, spec, th, q, d, ("theta",))  # noqa: E731
        out.append((label, best_time(f, reps)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=100)
    ap.add_argument("-E", type=int, default=10)
    a = ap.parse_args(argv)
    cost, theta, q0 = standard_problem(E=a.E)
    res = rows(cost, theta, q0, a.reps)
    base = res[0][1]
    print(f"Standard problem: Combined, {a.E} experiments x 301 samples, dt = 10 ms, float64, "
          f"4 measured states; jax {jax.__version__} on {jax.devices()[0].platform}")
    print(f"{'':46s} {'time [ms]':>10s} {'x forward':>10s}")
    for label, t in res:
        print(f"{label:46s} {1e3 * t:10.3f} {t / base:10.2f}")
    return res


if __name__ == "__main__":
    main()
