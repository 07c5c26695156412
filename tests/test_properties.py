"""Property tests of the simulator's invariants, and that no data file can run code."""

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import shiftlab
from helpers import initial_states, shift_inputs
from shiftlab.errors import ModelError
from shiftlab.models import Combined, Transmission, load_model_file

T = np.arange(0, 1.0, 0.01)
SETTINGS = settings(max_examples=15, deadline=None)


@SETTINGS
@given(alpha=st.floats(0.1, 3.0), seed=st.integers(0, 1000))
def test_linear_transmission_is_homogeneous(alpha, seed):
    """Eq. (4) is linear: scaling q0 and u scales the trajectory."""
    m = Transmission()
    u = shift_inputs(m, T, 1, seed)[0]
    q0 = initial_states(m, 1, seed)[0]
    a = shiftlab.simulate(m, m.nominal_theta(), q0, T, u).states
    b = shiftlab.simulate(m, m.nominal_theta(), alpha * q0, T, alpha * u).states
    np.testing.assert_allclose(b, alpha * a, rtol=1e-10, atol=1e-12)


@SETTINGS
@given(perm=st.permutations(range(4)), seed=st.integers(0, 1000))
def test_ensemble_order_does_not_matter(perm, seed):
    m = Combined()
    u = shift_inputs(m, T, 4, seed)
    q0 = initial_states(m, 4, seed)
    th = m.nominal_theta()
    a = shiftlab.simulate(m, th, q0, T, u).states
    p = list(perm)
    b = shiftlab.simulate(m, th, q0[p], T, u[p]).states
    np.testing.assert_array_equal(a[p], b)


@SETTINGS
@given(k=st.integers(1, 80), seed=st.integers(0, 1000))
def test_restart_from_an_intermediate_state_continues_the_trajectory(k, seed):
    """One-step method: simulating from q_k on t[k:] reproduces the tail exactly."""
    m = Combined()
    u = shift_inputs(m, T, 1, seed)[0]
    q0 = initial_states(m, 1, seed)[0]
    full = shiftlab.simulate(m, m.nominal_theta(), q0, T, u).states
    tail = shiftlab.simulate(m, m.nominal_theta(), full[k], T[k:], u[k:]).states
    np.testing.assert_allclose(tail, full[k:], rtol=1e-13, atol=1e-15)


@SETTINGS
@given(scale=st.floats(1.0, 1e6), seed=st.integers(0, 100))
def test_simulation_never_returns_finite_nonsense(scale, seed):
    """Whatever θ, a simulation is either valid and finite, or flagged with NaN after."""
    m = Combined()
    rng = np.random.default_rng(seed)
    th = m.nominal_theta() * (1 + scale * 1e-3 * rng.standard_normal(38))
    sim = shiftlab.simulate(m, th, initial_states(m, 2, seed), T, shift_inputs(m, T, 2, seed))
    for e in range(2):
        if sim.valid[e]:
            assert np.all(np.isfinite(sim.states[e]))
        else:
            k = sim.first_invalid[e]
            assert np.all(np.isnan(sim.states[e, k:]))


def test_no_code_runs_from_data_or_config():
    """No eval/exec/pickle of user data anywhere in the package."""
    src = Path(shiftlab.__file__).parent
    bad = re.compile(r"\b(eval|exec)\(|pickle\.load|yaml\.load\(|np\.load\([^)]*allow_pickle"
                     r"\s*=\s*True")
    # adjoint/numba_kernel.py compiles source it generates itself from a jaxpr (names it
    # makes, a fixed primitive table, literals as repr(float)/repr(int)): no user text
    generated = {"numba_kernel.py"}
    hits = [f"{p}:{i + 1}" for p in src.rglob("*.py") if p.name not in generated
            for i, line in enumerate(p.read_text().splitlines())
            if bad.search(line) and "exec_module" not in line]
    assert hits == []


def test_no_other_deserializer_or_dynamic_import():
    """The holes the eval/pickle check above leaves: other unpicklers (``pickle.loads``,
    ``pd.read_pickle``, marshal, shelve, joblib, dill, torch) and dynamic imports.
    Imports by name are allowed only where the names are package constants (lazy
    attributes, CLI command modules); loading a Python file only in models/user.py,
    behind ``trust=True``."""
    src = Path(shiftlab.__file__).parent
    unpicklers = re.compile(r"pickle\.loads?\(|read_pickle\(|marshal\.loads?\(|shelve\.open|"
                            r"joblib\.load|dill\.|torch\.load|cloudpickle\.loads?\(")
    dynamic = re.compile(r"\b(import_module|__import__|spec_from_file_location|"
                         r"run_path|compile)\(")
    allowed = {"__init__.py": ("import_module",), "cli/__init__.py": ("__import__",),
               "models/user.py": ("spec_from_file_location",),
               "adjoint/numba_kernel.py": ("compile",)}  # its own
    # generated source, compiled from the text it generated (the cache file only names it)
    hits = []
    for p in src.rglob("*.py"):
        rel = p.relative_to(src).as_posix()
        for i, line in enumerate(p.read_text().splitlines()):
            code = line.split("#", 1)[0]
            if unpicklers.search(code):
                hits.append(f"{rel}:{i + 1}: {line.strip()}")
            m = dynamic.search(code)
            if m and not any(m.group(1) == a for a in allowed.get(rel, ())) \
                    and "re.compile" not in code and "jit" not in code:
                hits.append(f"{rel}:{i + 1}: {line.strip()}")
    assert hits == []


HOSTILE = "__import__('pathlib').Path('{sentinel}').touch()"


def test_hostile_strings_in_config_and_data_are_never_run(tmp_path):
    """Python expressions in config values, data cells, headers and sidecars are data:
    each is refused (or kept as text) and the sentinel file is never created."""
    import json

    from typer.testing import CliRunner

    from shiftlab.cli import app
    from shiftlab.config import load_config
    from shiftlab.data import load_shift_file, write_experiment
    from shiftlab.errors import ShiftlabError
    from shiftlab.plant import ensemble

    sentinel = tmp_path / "PWNED"
    code = HOSTILE.format(sentinel=sentinel)
    cfgs = [f'[identify]\nmodel = "{code}"\n', f'[identify]\nmax_iter = "{code}"\n',
            f'[identify]\nweights = {{ engine_speed = "{code}" }}\n',
            f'[control]\noptimizer = "{code}"\n', f'[data]\nchannel_map = {{ x = "{code}" }}\n']
    for i, text in enumerate(cfgs):
        f = tmp_path / f"c{i}.toml"
        f.write_text(text.replace("\\", "/"))
        with pytest.raises(ShiftlabError):
            load_config(f)
        r = CliRunner().invoke(app, ["config", "--check", str(f)])
        assert r.exit_code == 1 and "Traceback" not in r.output
    good = write_experiment(ensemble(1, seed=0)[0], tmp_path / "s.csv")
    lines = good.read_text().splitlines()
    cells = lines[3].split(",")
    cells[1] = '"' + code + '"'
    bad = tmp_path / "cell.csv"
    bad.write_text("\n".join(lines[:3] + [",".join(cells)] + lines[4:]) + "\n")
    with pytest.raises(ShiftlabError, match="text"):
        load_shift_file(bad)
    side = json.loads((tmp_path / "s.csv.json").read_text())
    side["units"]["engine_speed_rpm"] = code
    (tmp_path / "s.csv.json").write_text(json.dumps(side))
    with pytest.raises(ShiftlabError):
        load_shift_file(good)
    assert not sentinel.exists()


def test_model_file_needs_explicit_trust(tmp_path):
    f = tmp_path / "my_model.py"
    f.write_text("from shiftlab.models import FunctionModel\n"
                 "MODEL = FunctionModel(lambda q, th, u: -th[0] * q + u, ['x'], ['u'], ['k'])\n")
    with pytest.raises(ModelError, match="trust"):
        load_model_file(f)
    m = load_model_file(f, trust=True)
    assert m.state_names == ("x",)
    g = tmp_path / "bad.py"
    g.write_text("X = 1\n")
    with pytest.raises(ModelError, match="MODEL"):
        load_model_file(g, trust=True)
