"""Handing data and programs to XLA: host arrays without a compile, compile options,
compiles started ahead on compile threads (:class:`Program`).

``jnp.asarray(numpy_array)`` compiles a small program per new shape (JAX ≥ 0.10: about
15 ms each, a dozen of them per fit) and costs ~45 µs a call after that.  Arrays kept
for many calls go over once by :func:`to_device`; a jitted call's per-call arguments
are best plain float64 NumPy (:func:`jit_arg`: the jit's own transfer, ~10 µs for two
arguments, against ~85 µs by ``jax.device_put``; measured on this 2-core CPU).
"""

from __future__ import annotations

import functools
import os
from concurrent.futures import ThreadPoolExecutor, wait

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


class Program:
    """``jax.jit(fun, **jit_kw)`` whose compile can start ahead, on a background thread.

    fast_compile: compile with :data:`FAST_COMPILE` where this XLA accepts it (decided at
    the first use: importing compiles nothing).  :meth:`precompile` lowers and compiles
    for given arguments' shapes on a compile thread (XLA releases the GIL while it
    compiles, so a fit's programs compile side by side and next to its own start-up
    work); a call waits for the pending compiles first, then finds the compiled program
    in jit's cache.  A failed background compile is left to the call, which compiles
    again and raises its own error.
    """

    def __init__(self, fun, *, fast_compile: bool = True, **jit_kw):
        functools.update_wrapper(self, fun)
        self._fun, self._fast, self._jit_kw = fun, fast_compile, jit_kw
        self._jitted = None
        self._pending: list = []  # futures of compiles started ahead
        self._started: set = set()  # their argument signatures
        st = jit_kw.get("static_argnums", ())
        self._static = {st} if isinstance(st, int) else set(st)

    def jitted(self):
        """The underlying ``jax.jit`` object (created at the first use)."""
        if self._jitted is None:
            opts = _fast_options() if self._fast else {}
            self._jitted = jax.jit(self._fun, **self._jit_kw,
                                   **({"compiler_options": opts} if opts else {}))
        return self._jitted

    def precompile(self, *args, after=(), **kw):
        """Start compiling for these arguments (their shapes and dtypes, and the static
        ones' values) on a compile thread, once the compiles ``after`` (futures) are done;
        -> its future (None: off by :data:`PRECOMPILE`, or started before)."""
        pool = _compile_pool()
        key = _signature(args, kw, self._static)
        if pool is None or key in self._started:  # (a nested fit asks again: compiling)
            return None
        self._started.add(key)
        jitted = self.jitted()

        def compile_():
            wait([f for f in after if f is not None])
            jitted.lower(*args, **kw).compile()

        fut = pool.submit(compile_)
        self._pending.append(fut)
        return fut

    def __call__(self, *args, **kw):
        while self._pending:  # a compile started ahead: let it finish (errors: ours)
            fut = self._pending.pop()
            try:
                fut.result()
            except Exception:  # noqa: BLE001 - the call below compiles and raises
                pass
        return self.jitted()(*args, **kw)


def _signature(args, kw, static=()) -> tuple:
    """A compile's key: the static arguments' values, the others' shapes and dtypes (a
    Python scalar's type)."""
    def sig(a):
        return (np.shape(a), str(a.dtype)) if hasattr(a, "dtype") else type(a).__name__

    return (tuple(a if i in static else sig(a) for i, a in enumerate(args)),
            tuple((k, sig(v)) for k, v in sorted(kw.items())))


def jit_fast(fun, **jit_kw) -> Program:
    """``jax.jit(fun, **jit_kw)`` compiled with :data:`FAST_COMPILE` where available,
    as a :class:`Program`."""
    return Program(fun, fast_compile=True, **jit_kw)


#: background compiles (:meth:`Program.precompile`); SHIFTLAB_PRECOMPILE=0 turns them off
PRECOMPILE = os.environ.get("SHIFTLAB_PRECOMPILE", "1") != "0"
#: compile threads: XLA compiles one program on one core
COMPILE_THREADS = max(1, min(2, os.cpu_count() or 1))


@functools.cache
def _compile_pool():
    """The shared compile thread pool (None when :data:`PRECOMPILE` is off)."""
    if not PRECOMPILE:
        return None
    return ThreadPoolExecutor(COMPILE_THREADS, thread_name_prefix="shiftlab-compile")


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
