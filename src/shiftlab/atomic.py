"""Writing results so they are never half-written: temp file in the same folder, rename."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def _jsonable(o):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serializable: {type(o).__name__}")


def _umask() -> int:
    """The process's umask (read by setting it, then put back)."""
    mask = os.umask(0o22)
    os.umask(mask)
    return mask


def replace_atomic(path: Path, write, mode: str = "wb", fsync: bool = False) -> Path:
    """Make ``path`` hold what ``write(f)`` writes to ``f``, a temp file in the same folder
    opened with ``mode`` ("wb", or "w": UTF-8 text, no newline translation), then renamed
    over ``path``: a concurrent reader sees the old file or the new one, never half of
    one, and a failed write leaves no temp file.  The file gets the permissions a plain
    ``open`` would give it (0666 less the umask), so colleagues can read shared results.
    ``fsync``: flush to disk first."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        text = {} if "b" in mode else {"encoding": "utf-8", "newline": ""}
        with os.fdopen(fd, mode, **text) as f:
            write(f)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # as open() would make it (mkstemp: 0600)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json_atomic(path: Path, payload: dict) -> Path:
    """Write JSON (indented, NumPy values as lists/numbers) by :func:`replace_atomic`."""
    def write(f):
        json.dump(payload, f, indent=2, default=_jsonable)
        f.write("\n")

    return replace_atomic(path, write, "w")


def write_bytes_atomic(path: Path, data: bytes, fsync: bool = False) -> Path:
    """Write ``data`` by :func:`replace_atomic`."""
    return replace_atomic(path, lambda f: f.write(data), "wb", fsync)
