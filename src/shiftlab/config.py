"""One TOML file for every run option, validated against the options dataclasses.

Each section maps onto one options dataclass (``[identify]`` -> ``IdentifyOptions``, ...).
An unknown or misspelled key is an error that names the file, section and key and
suggests the right one; a wrong type or an out-of-range value names the expected one.
Config files are data only: nothing in them is ever executed.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path

from shiftlab.errors import ConfigError, suggest


def read_toml(path) -> dict:
    """Parse a TOML file; syntax errors name the file and line."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found; check the path") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML ({e}); fix the syntax there") from None


def _type_ok(value, tp) -> bool:
    origin = typing.get_origin(tp)
    if tp is typing.Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, a) for a in typing.get_args(tp))
    if tp is type(None):
        return value is None
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin in (list, tuple):
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            return False
        inner = args[0] if args else typing.Any
        return all(_type_ok(v, inner) for v in value)
    if origin is dict or tp is dict:
        return isinstance(value, dict)
    if origin is typing.Literal:
        return value in typing.get_args(tp)
    if isinstance(tp, type):
        return isinstance(value, tp)
    return True


def _describe(tp) -> str:
    if typing.get_origin(tp) is typing.Literal:
        return " or ".join(repr(a) for a in typing.get_args(tp))
    return getattr(tp, "__name__", str(tp)).replace("typing.", "")


def build_options(cls, values: dict, where: str):
    """Instantiate dataclass ``cls`` from ``values``, validating keys and types.

    ``where`` names the source for messages, e.g. ``"run.toml [identify]"``.
    Range checks live in the dataclass's ``__post_init__`` (raise ConfigError there).
    """
    if not isinstance(values, dict):
        raise ConfigError(f"{where}: must be a table of options, got {type(values).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    for k, v in values.items():
        if k not in fields:
            raise ConfigError(f"{where}: unknown key `{k}`{suggest(k, fields)}; "
                              f"valid keys: {', '.join(fields)}")
        if not _type_ok(v, hints[k]):
            raise ConfigError(f"{where}: `{k}` must be {_describe(hints[k])}, got {v!r}")
    try:
        return cls(**values)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None


def load_section(path, section: str, cls, sections: dict | None = None):
    """Options of one section of config file ``path`` (defaults when absent or no file)."""
    if path is None:
        return cls()
    data = read_toml(path)
    if sections is not None:
        unknown = set(data) - set(sections)
        if unknown:
            k = sorted(unknown)[0]
            raise ConfigError(f"{path}: unknown section `[{k}]`{suggest(k, sections)}; "
                              f"valid sections: {', '.join(sections)}")
    return build_options(cls, data.get(section, {}), f"{path} [{section}]")
