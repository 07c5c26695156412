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


def json_safe(o, found: list | None = None, path: tuple = ()):
    """A strict-JSON copy of ``o``: NumPy values as Python ones, non-finite floats as
    None (JSON has no NaN or Infinity; Python's ``NaN`` tokens break jq, JavaScript and
    MATLAB readers).  ``found``: each non-finite float is appended to it as (its path in
    the JSON, value), for a writer that keeps what the nulls stood for elsewhere."""
    import math

    import numpy as np

    if isinstance(o, dict):
        return {str(k): json_safe(v, found, (*path, str(k))) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_safe(v, found, (*path, i)) for i, v in enumerate(o)]
    if isinstance(o, np.ndarray):
        return json_safe(o.tolist(), found, path)
    if isinstance(o, (bool, np.bool_)):
        return bool(o)
    if isinstance(o, (np.floating, float)):
        v = float(o)
        if math.isfinite(v):
            return v
        if found is not None:
            found.append((path, v))
        return None
    if isinstance(o, np.integer):
        return int(o)
    return o


def restore_nonfinite(d, paths, values) -> None:
    """Put each recorded non-finite value back where ``d`` (read JSON) holds its null:
    ``paths`` as :func:`json_safe` found them (lists of keys and indices, or those as JSON
    text), ``values`` floats or their text ("inf", "-inf", "nan")."""
    for p, v in zip(paths, values, strict=True):
        path = p if isinstance(p, list) else json.loads(str(p))
        o = d
        try:
            for k in path[:-1]:
                o = o[k]
            if o[path[-1]] is None:
                o[path[-1]] = float(v)
        except (KeyError, IndexError, TypeError):  # edited since: that value is gone
            continue


def json_text(payload) -> str:
    """``payload`` as strict JSON text (:func:`json_safe`), indented."""
    return json.dumps(json_safe(payload), indent=2, default=_jsonable, allow_nan=False)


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
    """Write strict JSON (:func:`json_text`: NumPy values as lists/numbers, non-finite
    floats as null) by :func:`replace_atomic`."""
    def write(f):
        f.write(json_text(payload))
        f.write("\n")

    return replace_atomic(path, write, "w")


def write_bytes_atomic(path: Path, data: bytes, fsync: bool = False) -> Path:
    """Write ``data`` by :func:`replace_atomic`."""
    return replace_atomic(path, lambda f: f.write(data), "wb", fsync)
