"""Private on-disk cache folders (JAX's compiled programs, the Numba kernels).

A cache folder is a trust boundary: what is in it runs (JAX's persistent cache holds XLA
executables, Numba's cache index is a pickle).  So a folder is created private (0o700)
and refused, with a warning, when it is not owned by this user or is group/world
writable: a shared ``/tmp`` folder another user could fill is never loaded from.
Import-light (os, stat, warnings): ``import shiftlab`` calls it before JAX compiles.
"""

from __future__ import annotations

import os
import stat


def private_cache_dir(kind: str) -> str | None:
    """The folder of cache ``kind`` ("jax" or "numba"): ``SHIFTLAB_<KIND>_CACHE_DIR`` or
    ``~/.cache/shiftlab/<kind>``; None (no cache) when ``SHIFTLAB_<KIND>_CACHE=0``, when it
    cannot be made (read-only home) or when it is not private to this user."""
    key = f"SHIFTLAB_{kind.upper()}_CACHE"
    if os.environ.get(key, "1") == "0":
        return None
    path = os.environ.get(f"{key}_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "shiftlab", kind)
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.stat(path)
    except OSError:
        return None
    if hasattr(os, "getuid") and (st.st_uid != os.getuid()
                                  or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)):
        import warnings

        warnings.warn(f"{path}: not private to this user (owner or group/world write "
                      f"bits), so the {kind} cache is off; chmod 700 it or set "
                      f"{key}_DIR", stacklevel=3)
        return None
    return path
