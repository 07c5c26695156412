"""Test-session setup: shiftlab's persistent caches live in a folder of the test suite's
own, never in the user's ``~/.cache/shiftlab``.

JAX's compilation cache folder is read once, when shiftlab first imports JAX
(shiftlab._jax), and the Numba kernel folder on every kernel build
(shiftlab.adjoint.numba_kernel.kernel_cache_dir); both come from
``SHIFTLAB_JAX_CACHE_DIR`` / ``SHIFTLAB_NUMBA_CACHE_DIR``
(shiftlab.cache.private_cache_dir).  They are set here, at import of this conftest,
which pytest does before it imports any test module (and so before shiftlab uses JAX).
The folder is ``$TMPDIR/shiftlab-test-cache-<uid>`` and is kept between runs: a cold
cache costs the suite about 2 minutes of compiles (measured: 558 s against ~400 s on
2 cores), and its entries are keyed by the programs' contents.  Set
``SHIFTLAB_TEST_CACHE_DIR`` to use another folder (an empty one: a cold run).
Subprocesses the tests start inherit the variables; tests that check the caches'
behaviour point them at their own temporary folders.
"""

from __future__ import annotations

import os
import tempfile

import pytest


def _private_root() -> str:
    """The kept cache root if it is this user's alone (a shared /tmp: another user could
    have made it, and the Numba cache holds code that is loaded), else a fresh one."""
    root = os.environ.get("SHIFTLAB_TEST_CACHE_DIR") or os.path.join(
        tempfile.gettempdir(), f"shiftlab-test-cache-{os.getuid() if hasattr(os, 'getuid') else 0}")
    try:
        os.makedirs(root, mode=0o700, exist_ok=True)
        st = os.lstat(root)
        mine = not hasattr(os, "getuid") or (st.st_uid == os.getuid() and not st.st_mode & 0o022)
        if mine and not os.path.islink(root):
            return root
    except OSError:
        pass
    return tempfile.mkdtemp(prefix="shiftlab-test-cache-")


_CACHE_ROOT = _private_root()
CACHE_DIRS = {kind: os.path.join(_CACHE_ROOT, kind) for kind in ("jax", "numba")}
for _kind, _path in CACHE_DIRS.items():
    os.makedirs(_path, mode=0o700, exist_ok=True)
    os.environ[f"SHIFTLAB_{_kind.upper()}_CACHE_DIR"] = _path


@pytest.fixture(scope="session", autouse=True)
def session_cache_dirs():
    """The test suite's cache folders {"jax": ..., "numba": ...}."""
    return dict(CACHE_DIRS)
