"""Test-session setup: shiftlab's persistent caches live in a per-session temporary folder.

JAX's compilation cache folder is read once, when shiftlab first imports JAX
(shiftlab._jax), and the Numba kernel folder on every kernel build
(shiftlab.adjoint.numba_kernel.kernel_cache_dir); both come from
``SHIFTLAB_JAX_CACHE_DIR`` / ``SHIFTLAB_NUMBA_CACHE_DIR``
(shiftlab.cache.private_cache_dir).  They are set here, at import of this conftest,
which pytest does before it imports any test module (and so before shiftlab uses JAX),
so the suite never writes into ``~/.cache/shiftlab``.  Subprocesses the tests start
inherit the variables.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

_CACHE_ROOT = tempfile.mkdtemp(prefix="shiftlab-test-caches-")  # private (0o700)
CACHE_DIRS = {kind: os.path.join(_CACHE_ROOT, kind) for kind in ("jax", "numba")}
for _kind, _path in CACHE_DIRS.items():
    os.environ[f"SHIFTLAB_{_kind.upper()}_CACHE_DIR"] = _path


@pytest.fixture(scope="session", autouse=True)
def session_cache_dirs():
    """The per-session cache folders {"jax": ..., "numba": ...}; removed at the end.
    Guards that no test run fills the user's ~/.cache with compiled programs."""
    yield dict(CACHE_DIRS)
    shutil.rmtree(_CACHE_ROOT, ignore_errors=True)
