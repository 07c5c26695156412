"""Start-up (issue 7, target 6): first-call latency (trace + JIT compile) and recompiles.

Each configuration runs in a fresh subprocess on the standard problem:
``no cache`` (JAX default), ``persistent cache, empty`` (first process filling a fresh
``jax_compilation_cache_dir``) and ``persistent cache, warm`` (a second process reading
it).  Also counts compilations of the jitted kernels when only data values change (new θ,
q0, measurements, inputs and weights of the same shapes), via ``_cache_size()``.

    python benchmarks/bench_startup.py
"""

from __future__ import annotations

import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent

CHILD = r"""
import sys, time, json
t_import = time.perf_counter()
import jax
cache = sys.argv[1]
if cache != "-":
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
sys.path.insert(0, sys.argv[2]); sys.path.insert(0, sys.argv[3])
import numpy as np
import shiftlab
from shiftlab.adjoint import cost as cm
from bench_core import standard_problem
t_import = time.perf_counter() - t_import
cost, th, q0 = standard_problem()
out = {"import_s": t_import}
t0 = time.perf_counter(); cost.value(th, q0); out["value_first_s"] = time.perf_counter() - t0
t0 = time.perf_counter(); cost.value_and_grad(th, q0)
out["grad_first_s"] = time.perf_counter() - t0
t0 = time.perf_counter(); cost.value_and_grad(th * 1.001, q0)
out["grad_second_s"] = time.perf_counter() - t0
n_vg, n_v = cm._value_and_grad._cache_size(), cm._value._cache_size()
# only data values change: new theta, q0, data (same shapes), weights
cost2, th2, q02 = standard_problem(seed=7)
c3 = shiftlab.OutputErrorCost(cost.model, cost.t, np.asarray(cost.data.u) * 1.01,
                              np.asarray(cost.data.y) + 0.01, cost.measured, Q=[1, 2, 3, 4],
                              R0=5.0, Rbar=1e-2, theta_ref=th2)
for c, t, q in ((cost, th2, q02), (cost2, th2, q02), (c3, th, q0)):
    c.value(t, q); c.value_and_grad(t, q)
out["recompiles_value_and_grad"] = cm._value_and_grad._cache_size() - n_vg
out["recompiles_value"] = cm._value._cache_size() - n_v
print(json.dumps(out))
"""


def run(cache: str):
    import os

    env = dict(os.environ, SHIFTLAB_JAX_CACHE="0")  # "no cache" must not find shiftlab's
    from bench_core import run_child  # imports shiftlab: only the children are timed

    r = run_child(["-c", CHILD, cache, HERE, HERE.parent / "tests"], env=env)
    if "error" in r:
        raise RuntimeError(f"startup child ({cache}): {r['error']}")
    return r


def measure():
    res = {"no cache": run("-")}
    with tempfile.TemporaryDirectory(prefix="shiftlab_jaxcache_") as d:
        res["persistent cache, empty"] = run(d)
        res["persistent cache, warm"] = run(d)
        res["cache_MB"] = sum(f.stat().st_size for f in Path(d).rglob("*") if f.is_file()) / 2**20
    return res


def table(res) -> str:
    lines = ["| configuration | import [s] | first value [s] | first value_and_grad [s] | "
             "second value_and_grad [ms] | recompiles (data-only changes) |",
             "|---|---:|---:|---:|---:|---:|"]
    for k, r in res.items():
        if not isinstance(r, dict):
            continue
        lines.append(f"| {k} | {r['import_s']:.2f} | {r['value_first_s']:.2f} | "
                     f"{r['grad_first_s']:.2f} | {1e3 * r['grad_second_s']:.1f} | "
                     f"{r['recompiles_value'] + r['recompiles_value_and_grad']} |")
    lines.append(f"\npersistent cache size after both kernels: {res['cache_MB']:.1f} MB")
    return "\n".join(lines)


def main():
    res = measure()
    print(table(res))
    return res


if __name__ == "__main__":
    main()
