"""The one module of shiftlab that imports JAX: float64 on and the persistent
compilation cache set up before any shiftlab array exists or program compiles.

Every shiftlab module that uses JAX takes ``jax`` and ``jnp`` from here
(tests/test_lazy_import.py checks), so ``import shiftlab`` and the ``shiftlab`` command
line do not pay JAX's import (about 1.3 s) until something computes.
"""

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)  # gradients are checked to 1e-9


def _enable_compilation_cache() -> None:
    """Persistent JIT cache: first calls 6-10x faster in a new process (benchmarks/
    bench_startup.py).  ``~/.cache/shiftlab/jax`` or ``SHIFTLAB_JAX_CACHE_DIR``, private
    to this user (:func:`shiftlab.cache.private_cache_dir`; a folder others could write is
    refused with a warning); ``SHIFTLAB_JAX_CACHE=0`` turns it off; a user's own cache
    directory wins (the JAX_COMPILATION_CACHE_DIR variable, or
    ``jax_compilation_cache_dir`` set before shiftlab first uses JAX)."""
    import os

    from shiftlab.cache import private_cache_dir

    if os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir:
        return
    path = private_cache_dir("jax")
    if path is None:
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)


_enable_compilation_cache()

__all__ = ["jax", "jnp"]
