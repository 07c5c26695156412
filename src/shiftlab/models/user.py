"""Loading a user-defined model from a Python file: an explicit, documented opt-in.

Data and config files never execute code.  A model file does — it is Python — so
:func:`load_model_file` refuses unless the caller passes ``trust=True`` (the CLI's
``--trust-model-file``).  The file must define ``MODEL``: a :class:`~shiftlab.models.Model`
instance (e.g. a :class:`~shiftlab.models.FunctionModel`).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from shiftlab.errors import ModelError
from shiftlab.models.base import Model


def load_model_file(path, trust: bool = False) -> Model:
    """Import ``path`` and return its ``MODEL``; refuses without ``trust=True``."""
    path = Path(path)
    if not trust:
        raise ModelError(
            f"{path}: loading a model from a Python file runs that file's code; pass "
            "trust=True (CLI: --trust-model-file) if you wrote it or trust its author")
    if not path.is_file() or path.suffix != ".py":
        raise ModelError(f"{path}: not a Python file (.py); check the path")
    spec = importlib.util.spec_from_file_location(f"shiftlab_user_model_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as e:  # noqa: BLE001 - the user's file: report, don't crash
        raise ModelError(f"{path}: importing the model file failed ({type(e).__name__}: "
                         f"{e}); fix the file") from None
    model = getattr(module, "MODEL", None)
    if not isinstance(model, Model):
        raise ModelError(f"{path}: defines no `MODEL` (a shiftlab.models.Model instance, "
                         "e.g. FunctionModel(rhs, state_names, input_names, param_names))")
    return model
