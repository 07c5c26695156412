"""Regenerate docs/api.md from the docstrings of shiftlab's public names.

    python docs/make_api.py
"""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path

MODULES = [
    "shiftlab", "shiftlab.models", "shiftlab.adjoint", "shiftlab.data", "shiftlab.plant",
    "shiftlab.metrics", "shiftlab.identify", "shiftlab.control", "shiftlab.distributed",
    "shiftlab.report.figures", "shiftlab.report.html", "shiftlab.config",
]


def _sig(obj) -> str:
    try:
        return str(inspect.signature(obj))
    except (TypeError, ValueError):
        return ""


def _doc(obj) -> str:
    d = inspect.getdoc(obj) or ""
    return d.strip()


def render() -> str:
    out = ["# shiftlab API reference", "",
           "Generated from the docstrings by `python docs/make_api.py`; the public names of "
           "each module (its `__all__`).", ""]
    for modname in MODULES:
        try:
            mod = importlib.import_module(modname)
        except ImportError as e:  # a reference with holes must not be written over a whole one
            raise SystemExit(f"make_api: {modname} is not importable ({e}); run it in the "
                             "project's environment (pip install -e .)") from None
        out += [f"## `{modname}`", "", _doc(mod).split("\n\n")[0], ""]
        names = getattr(mod, "__all__", None) or [
            n for n, o in vars(mod).items() if not n.startswith("_")
            and getattr(o, "__module__", "") == modname and callable(o)]
        for name in names:
            obj = getattr(mod, name, None)
            if obj is None or inspect.ismodule(obj):
                continue
            if not (inspect.isclass(obj) or inspect.isfunction(obj)):
                continue
            kind = "class" if inspect.isclass(obj) else "def"
            out += [f"### `{modname}.{name}`", "", f"```python\n{kind} {name}{_sig(obj)}\n```",
                    "", _doc(obj), ""]
            if inspect.isclass(obj):
                for mname, m in vars(obj).items():
                    if mname.startswith("_") or not (inspect.isfunction(m) or isinstance(
                            m, (classmethod, staticmethod, property))):
                        continue
                    f = m.fget if isinstance(m, property) else getattr(m, "__func__", m)
                    doc = (_doc(f).split("\n\n")[0]) if _doc(f) else ""
                    out.append(f"- `{mname}{'' if isinstance(m, property) else _sig(f)}`"
                               + (f" — {doc}" if doc else ""))
                out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    p = Path(__file__).with_name("api.md")
    p.write_text(render())
    print(f"wrote {p}")
