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
    hits = [f"{p}:{i + 1}" for p in src.rglob("*.py")
            for i, line in enumerate(p.read_text().splitlines())
            if bad.search(line) and "exec_module" not in line]
    assert hits == []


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
