"""Handing data and programs to XLA: host arrays without a compile, compile options.

``jnp.asarray(numpy_array)`` compiles a small program per new shape (JAX ≥ 0.10: about
15 ms each, a dozen of them per fit) and costs ~45 µs a call after that.  Arrays kept
for many calls go over once by :func:`to_device`; a jitted call's per-call arguments
are best plain float64 NumPy (:func:`jit_arg`: the jit's own transfer, ~10 µs for two
arguments, against ~85 µs by ``jax.device_put``; measured on this 2-core CPU).
"""

from __future__ import annotations

import functools

import numpy as np

from shiftlab._jax import jax, jnp

#: XLA options for programs compiled once per fit and run a few hundred times (the
#: Gauss-Newton sensitivity scan): the classic fusion emitters compile about 25 % faster
#: at the same run time on CPU (measured, benchmarks/bench_identify.py); the adjoint
#: programs keep XLA's default, which runs them faster.
FAST_COMPILE = {"xla_cpu_use_fusion_emitters": False}


@functools.cache
def _fast_options() -> dict:
    """FAST_COMPILE where this jax/XLA accepts it, else {} (one tiny compile to check:
    older XLA builds refuse an unknown option)."""
    try:
        jax.jit(lambda x: x + 1.0, compiler_options=FAST_COMPILE)(np.zeros(1))
    except Exception:  # noqa: BLE001 - any refusal means: compile with the defaults
        return {}
    return dict(FAST_COMPILE)


def jit_fast(fun, **jit_kw):
    """``jax.jit(fun, **jit_kw)`` compiled with :data:`FAST_COMPILE` where available
    (decided at the first call: importing compiles nothing)."""
    jitted = None

    @functools.wraps(fun)
    def call(*args, **kw):
        nonlocal jitted
        if jitted is None:
            opts = _fast_options()
            jitted = jax.jit(fun, **jit_kw, **({"compiler_options": opts} if opts else {}))
        return jitted(*args, **kw)

    return call


def to_device(x, dtype=jnp.float64) -> jax.Array:
    """x as a float64 (or ``dtype``) JAX array; a JAX array or tracer passes through."""
    if isinstance(x, jax.Array):
        return x if x.dtype == dtype else x.astype(dtype)
    return jax.device_put(np.asarray(x, dtype=dtype))


def jit_arg(x):
    """x as a float64 NumPy array for a jitted call (a JAX array or tracer passes)."""
    if isinstance(x, jax.Array):
        return x if x.dtype == jnp.float64 else x.astype(jnp.float64)
    return np.asarray(x, dtype=np.float64)
