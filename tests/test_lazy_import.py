"""JAX is imported by shiftlab._jax alone, so `import shiftlab` and `shiftlab --help` do
not pay its import (1.3 s of 1.65 s for `--help`), and float64 holds however the user
imports: shiftlab first or JAX first, or a computing module directly."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "shiftlab"


def test_only_the_jax_module_imports_jax():
    """Every other module takes jax/jnp from shiftlab._jax (where float64 and the
    compile cache are set); a JAX submodule import (numba_kernel's Literal) may follow it."""
    bad = []
    for p in SRC.rglob("*.py"):
        if p.name == "_jax.py":
            continue
        text = p.read_text()
        for n, line in enumerate(text.splitlines(), 1):
            if re.match(r"\s*import jax\b", line):
                bad.append(f"{p.relative_to(SRC)}:{n}: {line.strip()}")
            elif re.match(r"\s*from jax\b", line) and "from shiftlab._jax import" not in \
                    text[:text.index(line)]:
                bad.append(f"{p.relative_to(SRC)}:{n}: {line.strip()} (before shiftlab._jax)")
    assert not bad, "\n".join(bad)


def _run(code: str, **env) -> str:
    e = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**e, **env}, timeout=120)
    assert p.returncode == 0, p.stderr
    return p.stdout.strip()


def test_cli_and_package_import_without_jax():
    out = _run("import sys, shiftlab, shiftlab.cli, shiftlab.errors; "
               "print('jax' in sys.modules, shiftlab.DataError.__name__)")
    assert out == "False DataError"


@pytest.mark.parametrize("code", [
    "import shiftlab; import jax.numpy as jnp",  # shiftlab first: the environment
    "import jax.numpy as jnp; import shiftlab",  # JAX first: configured at once
    "import shiftlab.models; import jax.numpy as jnp",  # a computing module
    "import shiftlab; from shiftlab import OutputErrorCost; import jax.numpy as jnp",
])
def test_float64_however_imported(code):
    assert _run(code + "; print(jnp.ones(1).dtype, jnp.asarray(0.1).dtype)") == \
        "float64 float64"


def test_lazy_names_resolve():
    names = ("AutoDiff ContinuousAdjoint DiscreteAdjoint OutputErrorCost check_gradient "
             "Experiment Scales SimulationResult simulate IdentificationProblem fit "
             "ControlResult").split()
    out = _run("import shiftlab; print(all(callable(getattr(shiftlab, n)) for n in "
               f"{names!r}))")
    assert out == "True"
