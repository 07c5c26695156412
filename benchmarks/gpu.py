"""Ensemble gradient for E = 10^3 ... 10^6 shifts on whatever device JAX sees (issue 8).

No code changes for a GPU: install a CUDA jaxlib (``pip install "jax[cuda12]"``) and
JAX puts the cost's arrays and jitted kernels on ``jax.devices()[0]``.  Problem:
``Combined`` (6 states, 4 measured), K = 121 samples at 100 Hz (the plant's grid),
float64, discrete adjoint, synthetic data from the model (inputs of 1 000 shifts tiled
with 1 % per-shift gains).

Memory: the compiled kernel's memory analysis at a probe size gives bytes per shift;
E larger than fits in ``--mem-frac`` of the device memory is computed in chunks of the
largest power of ten that fits (the same compiled kernel, one chunk after another,
partial sums added - exactly what a Dask worker does with its shards).  The chunks reuse
one resident chunk of data, so the numbers are compute, not host-to-device streaming.
Columns: setup = synthetic data + compile of that chunk size (0 when reused), grad =
one full ensemble gradient (median of ``--reps`` when it is one chunk).  Stops before an
E whose projected time exceeds what is left of ``--budget`` seconds.

    python benchmarks/gpu.py                  # 10^3 .. 10^6 (a GPU: < 5 min on one H100)
    python benchmarks/gpu.py --max-E 10000    # CPU smoke run
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import shiftlab  # noqa: E402  (float64)
from shiftlab.adjoint import OutputErrorCost  # noqa: E402
from shiftlab.adjoint import cost as cost_mod  # noqa: E402
from shiftlab.models import Combined  # noqa: E402

MEASURED = ["engine_speed", "turbine_speed", "propshaft_speed", "propshaft_torque"]


def device_memory(dev) -> tuple[int, str]:
    """(bytes usable, where the number comes from)."""
    try:
        st = dev.memory_stats() or {}
    except Exception:  # noqa: BLE001 - backends without memory stats
        st = {}
    if st.get("bytes_limit"):
        return int(st["bytes_limit"]), "device bytes_limit"
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")), "free host RAM"
    except (ValueError, OSError, AttributeError):
        return 8 << 30, "assumed 8 GiB"


def make_chunk(model, t, C: int, seed: int = 0):
    """(cost, θ, q0) of C synthetic shifts (model outputs at a perturbed θ + noise)."""
    from helpers import initial_states, shift_inputs

    rng = np.random.default_rng(seed)
    nb = min(C, 1000)
    ub = shift_inputs(model, t, nb, seed)
    qb = initial_states(model, nb, seed)
    idx = np.arange(C) % nb
    gain = 1 + 0.01 * rng.standard_normal((C, 1, model.n_inputs))
    u = ub[idx] * gain
    q0 = qb[idx]
    th = model.nominal_theta()
    y = np.asarray(shiftlab.simulate(model, th, q0, t, u).states)[..., model.state_index(
        MEASURED)]
    y = y + 0.005 * rng.standard_normal(y.shape)
    cost = OutputErrorCost(model, t, u, y, MEASURED, Q=1.0 / C, R0=1.0 / C)
    return cost, th * (1 + 0.02 * np.random.default_rng(seed + 1).standard_normal(th.size)), q0


def bytes_per_shift(cost, theta, q0) -> float | None:
    """Arguments + outputs + temporaries of the compiled gradient kernel, per shift."""
    try:
        th, q, d = cost._args(theta, q0, None)
        comp = cost_mod._value_and_grad.lower(cost.adjoint, cost.spec, th, q, d,
                                              ("theta",)).compile()
        ma = comp.memory_analysis()
        tot = (ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
        return tot / cost.n_experiments
    except Exception:  # noqa: BLE001 - no memory analysis on this backend
        return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-E", type=int, default=1_000_000)
    ap.add_argument("--min-E", type=int, default=1_000)
    ap.add_argument("--budget", type=float, default=270.0, help="seconds for the whole run")
    ap.add_argument("--mem-frac", type=float, default=0.5)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    t_start = time.perf_counter()
    dev = jax.devices()[0]
    model = Combined()
    t = np.arange(121) * 0.01
    mem, mem_src = device_memory(dev)
    t0 = time.perf_counter()
    probe, th, q0 = make_chunk(model, t, 1000)
    bps = bytes_per_shift(probe, th, q0)  # compiles the E = 1000 kernel
    t_probe = time.perf_counter() - t0
    per_shift = bps if bps else 400e3  # conservative guess when not measurable
    fit = max(1, int(a.mem_frac * mem / per_shift))
    cmax = 10 ** int(math.floor(math.log10(fit)))
    print(f"# jax {jax.__version__}, device {dev.device_kind} ({dev.platform}), "
          f"{mem / 2**30:.1f} GiB ({mem_src}); gradient kernel "
          f"{(per_shift / 1e3):.0f} kB/shift{'' if bps else ' (guessed)'} -> chunks of at "
          f"most {cmax:,} shifts")
    print(f"{'E':>9} {'chunk':>9} {'setup [s]':>11} {'grad [s]':>9} {'us/shift':>9} "
          f"{'shifts/s':>10} {'peak [GiB]':>10}")
    rows, cache = [], {}
    Es = [10 ** k for k in range(3, 7) if a.min_E <= 10 ** k <= a.max_E]
    last_rate = None
    for E in Es:
        C = min(E, cmax)
        n_chunks = E // C
        left = a.budget - (time.perf_counter() - t_start)
        if last_rate is not None and E / last_rate * (a.reps + 1) + 30 > left:
            print(f"{E:>9,} skipped: projected {E / last_rate * (a.reps + 1):.0f} s > "
                  f"{left:.0f} s left of --budget")
            break
        t0 = time.perf_counter()
        new = C not in cache
        if new:
            cache[C] = probe_c = (probe, th, q0) if C == 1000 else make_chunk(model, t, C)
            jax.block_until_ready(probe_c[0].value_and_grad(probe_c[1], probe_c[2])[1])
        t_compile = time.perf_counter() - t0 + (t_probe if new and C == 1000 else 0.0)
        cost, th_c, q0_c = cache[C]

        def full(cost=cost, th_c=th_c, q0_c=q0_c, n_chunks=n_chunks):
            J, g = 0.0, 0.0
            for _ in range(n_chunks):
                Jc, gc, _ = cost.value_and_grad(th_c, q0_c)  # to host: a real iteration
                J, g = J + Jc, g + gc
            return J, g

        reps = a.reps if n_chunks == 1 else 1
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            J, g = full()
            ts.append(time.perf_counter() - t0)
        tg = float(np.median(ts))
        if not np.isfinite(J):
            print(f"{E:>9,} cost not finite; check the synthetic data")
        last_rate = E / tg
        peak = None
        try:
            peak = (dev.memory_stats() or {}).get("peak_bytes_in_use")
        except Exception:  # noqa: BLE001
            pass
        rows.append({"E": E, "chunk": C, "compile_s": t_compile, "grad_s": tg,
                     "us_per_shift": 1e6 * tg / E, "shifts_per_s": E / tg,
                     "peak_bytes": peak})
        pk = f"{peak / 2**30:10.2f}" if peak else f"{'-':>10}"
        print(f"{E:>9,} {C:>9,} {t_compile:11.1f} {tg:9.3f} {1e6 * tg / E:9.2f} "
              f"{E / tg:10.3g} {pk}", flush=True)
    print(f"# total {time.perf_counter() - t_start:.0f} s")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"device": str(dev.device_kind), "platform": dev.platform,
                       "bytes_per_shift": bps, "rows": rows}, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
