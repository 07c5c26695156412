"""shiftlab: adjoint-based identification and feedforward control of gear shifts.

Importing shiftlab enables float64 in JAX (gradients are checked to 1e-9).
"""

import jax

jax.config.update("jax_enable_x64", True)


def _enable_compilation_cache() -> None:
    """Persistent JIT cache: first calls 6-10x faster in a new process (benchmarks/
    bench_startup.py).  ``~/.cache/shiftlab/jax`` or ``SHIFTLAB_JAX_CACHE_DIR``, private
    to this user (:func:`shiftlab.cache.private_cache_dir`; a folder others could write is
    refused with a warning); ``SHIFTLAB_JAX_CACHE=0`` turns it off; a user's own cache
    directory wins (the JAX_COMPILATION_CACHE_DIR variable, or
    ``jax_compilation_cache_dir`` set before the import)."""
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

from shiftlab.adjoint import (  # noqa: E402
    AutoDiff,
    ContinuousAdjoint,
    DiscreteAdjoint,
    OutputErrorCost,
    check_gradient,
)
from shiftlab.data import Experiment, Scales  # noqa: E402
from shiftlab.errors import (  # noqa: E402
    ConfigError,
    DataError,
    ModelError,
    ShiftlabError,
    SimulationError,
)
from shiftlab.integrate import SimulationResult, simulate  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "AutoDiff",
    "ContinuousAdjoint",
    "DiscreteAdjoint",
    "OutputErrorCost",
    "SimulationResult",
    "check_gradient",
    "simulate",
    "ConfigError",
    "DataError",
    "Experiment",
    "ModelError",
    "Scales",
    "ShiftlabError",
    "SimulationError",
    "__version__",
]

_LAZY = {
    "IdentificationProblem": "shiftlab.identify",
    "FitResult": "shiftlab.identify",
    "IdentifyOptions": "shiftlab.identify",
    "fit": "shiftlab.identify",
    "ControlOptions": "shiftlab.control.problem",
    "optimize_control": "shiftlab.control.optimize",
    "ShiftControlProblem": "shiftlab.control.problem",
    "ControlResult": "shiftlab.control.optimize",
}
_SUBMODULES = ("models", "plant", "metrics", "identify", "control", "data", "distributed",
               "report", "adjoint", "config")


def __getattr__(name):  # lazy: `import shiftlab` stays fast and cycle-free
    import importlib

    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name in _SUBMODULES:
        return importlib.import_module(f"shiftlab.{name}")
    raise AttributeError(f"module 'shiftlab' has no attribute {name!r}")
