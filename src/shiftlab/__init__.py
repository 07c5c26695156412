"""shiftlab: adjoint-based identification and feedforward control of gear shifts.

Importing shiftlab enables float64 in JAX (gradients are checked to 1e-9): at once when
JAX is already imported, else through ``JAX_ENABLE_X64=1`` in the environment (unless
set), which JAX reads when it is imported, and which processes started from this one
inherit.  JAX itself is imported by the first name that computes (``shiftlab._jax``), so
``import shiftlab`` and ``shiftlab --help`` stay fast.
"""

import os as _os
import sys as _sys

if "jax" in _sys.modules:  # the user's JAX came first: configure it now
    from shiftlab import _jax  # noqa: F401
else:
    _os.environ.setdefault("JAX_ENABLE_X64", "1")

from shiftlab.errors import (  # noqa: E402
    ConfigError,
    DataError,
    ModelError,
    ShiftlabError,
    SimulationError,
)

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
    "AutoDiff": "shiftlab.adjoint",
    "ContinuousAdjoint": "shiftlab.adjoint",
    "DiscreteAdjoint": "shiftlab.adjoint",
    "OutputErrorCost": "shiftlab.adjoint",
    "check_gradient": "shiftlab.adjoint",
    "Experiment": "shiftlab.data",
    "Scales": "shiftlab.data",
    "SimulationResult": "shiftlab.integrate",
    "simulate": "shiftlab.integrate",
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
               "report", "adjoint", "config", "integrate", "device", "cache", "atomic",
               "checkpoint", "pipeline", "cli")


def __getattr__(name):  # lazy: `import shiftlab` stays fast and cycle-free
    import importlib

    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name in _SUBMODULES:
        return importlib.import_module(f"shiftlab.{name}")
    raise AttributeError(f"module 'shiftlab' has no attribute {name!r}")
