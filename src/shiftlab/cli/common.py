"""What every command shares: one-line errors, ``--json`` output, safe output folders."""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import typer
from rich.console import Console

from shiftlab.atomic import json_text, write_json_atomic  # noqa: F401  (re-exported)
from shiftlab.errors import ShiftlabError

console = Console(stderr=True)


def fail(message: str, code: int = 1):
    """Exit non-zero with one line naming what is wrong and the fix."""
    from rich.markup import escape

    # escape: messages name TOML sections like `[identify]`, which rich would eat as markup
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def handle_errors(fn):
    """Turn ShiftlabError (and other expected failures) into one line + exit code 1/2;
    a failed command leaves no empty --out folder behind (:func:`prepare_out`)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        _CREATED.clear()
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except BaseException as e:
            _remove_empty_created()
            _fail_with(e)

    return wrapper


def _fail_with(e: BaseException):
    """One line and exit code for an expected failure; anything else is raised."""
    if isinstance(e, ShiftlabError):
        fail(str(e).splitlines()[0] if str(e) else type(e).__name__)
    if isinstance(e, (FileNotFoundError, IsADirectoryError, PermissionError)):
        fail(f"{e.filename or e}: {e.strerror or e}; check the path")
    if isinstance(e, KeyboardInterrupt):
        fail("interrupted", 130)
    if isinstance(e, Exception) and not os.environ.get("SHIFTLAB_DEBUG"):
        # last resort: still one line, no traceback
        fail(f"internal error ({type(e).__name__}: {e}); rerun with SHIFTLAB_DEBUG=1 "
             "for a traceback and report it", 2)
    raise e


def _remove_empty_created() -> None:
    for d in reversed(_CREATED):
        try:
            d.rmdir()  # only an empty folder goes
        except OSError:
            pass
    _CREATED.clear()


#: folders :func:`prepare_out` created in this command (removed again if it fails empty)
_CREATED: list[Path] = []


def emit(payload: dict, as_json: bool, human=None):
    """Print ``payload`` as JSON on stdout when ``--json``, else call ``human()``."""
    if as_json:
        sys.stdout.write(json_text(payload) + "\n")
    elif human is not None:
        human()


def prepare_out(out: Path, force: bool, names=()) -> Path:
    """Create ``out``; refuse to overwrite existing result files unless ``force``."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ShiftlabError(f"{out}: exists and is not a folder; choose another --out")
    made = [d for d in (out, *out.parents) if not d.exists()]  # (innermost first)
    out.mkdir(parents=True, exist_ok=True)
    _CREATED.extend(reversed(made))  # removed innermost first, each only if empty
    if not force:
        for n in names:
            if (out / n).exists():
                raise ShiftlabError(f"{out / n} already exists; pass --force to overwrite "
                                    "or choose another --out")
    return out


def refuse_existing(paths, force: bool) -> None:
    """Raise before writing anything if one of ``paths`` exists and ``force`` is off."""
    if force:
        return
    for p in paths:
        if Path(p).exists():
            raise ShiftlabError(f"{p} already exists; pass --force to overwrite or choose "
                                "another --out")


def resolve_out(out, resume) -> Path:
    """The output folder of a resumable command: ``--out``, else the ``--resume`` folder,
    which must hold an interrupted run's checkpoint."""
    from shiftlab.errors import ConfigError

    if out is None and resume is None:
        raise ConfigError("pass --out DIR (or --resume DIR to continue a run there)")
    if resume is not None and not (Path(resume) / "checkpoint.json").is_file():
        raise ConfigError(f"{resume}: no checkpoint.json there; pass the --out folder of "
                          "an interrupted run to --resume")
    return Path(resume if out is None else out)
