"""NumbaAdjoint: the generated scalar kernel gives the discrete adjoint's gradients."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import shiftlab
from helpers import LOAD_SHARE, initial_states, shift_inputs
from shiftlab.adjoint import DiscreteAdjoint, NumbaAdjoint, OutputErrorCost
from shiftlab.errors import ModelError
from shiftlab.models import Combined, FunctionModel, TorqueConverter, Transmission

K, DT = 121, 0.01


def _cost(model, theta, E=3, adjoint=None, R0=0.7, Rbar=1e-3):
    t = np.arange(K) * DT
    u = shift_inputs(model, t, E, 0)
    q0 = initial_states(model, E, 0)
    meas = [s for s in model.state_names if not s.endswith(("_1", "_2"))]
    idx = model.state_index(meas)
    y = shiftlab.simulate(model, theta, q0, t, u).states[..., idx]
    y = y + 0.01 * np.random.default_rng(0).standard_normal(y.shape)
    Q = np.diag(np.arange(1.0, len(meas) + 1))
    Q[0, -1] = Q[-1, 0] = 0.2  # a full (symmetric) weight
    return OutputErrorCost(model, t, u, y, meas, Q=Q, R0=R0, Rbar=Rbar,
                           theta_ref=theta * 1.1, adjoint=adjoint), q0


@pytest.mark.parametrize(("model", "parallel"), [(TorqueConverter(), True),
                                                 (Transmission(), True), (Combined(), True),
                                                 (Combined(), False),
                                                 (Combined(**LOAD_SHARE), False)],
                         ids=["torque-converter", "transmission", "combined", "combined-serial",
                              "combined-load-share"])
def test_same_value_and_gradients_as_the_discrete_adjoint(model, parallel):
    th = model.nominal_theta() * 1.03
    cost, q0 = _cost(model, model.nominal_theta())
    J0, g0, gq0 = cost.value_and_grad(th, q0)
    J1, g1, gq1 = cost.with_adjoint(NumbaAdjoint(parallel=parallel)).value_and_grad(th, q0)
    assert abs(J1 - J0) <= 1e-13 * abs(J0)
    np.testing.assert_allclose(g1, g0, rtol=1e-11, atol=1e-13 * np.abs(g0).max())
    np.testing.assert_allclose(gq1, gq0, rtol=1e-11, atol=1e-13 * np.abs(gq0).max())


def test_user_model_with_transcendental_functions():
    m = FunctionModel(lambda q, th, u: jnp.stack([
        -th[0] * jnp.tanh(q[0]) + th[1] * jnp.exp(-q[1] ** 2) * u[0],
        th[2] * (q[0] - q[1]) / (1.0 + q[0] ** 2) + jnp.sqrt(1.0 + u[0] ** 2)]),
        ["x", "v"], ["engine_torque"], ["a", "b", "c"], name="toy", theta0=(2.0, 1.0, 3.0))
    t = np.arange(K) * DT
    u = 0.5 + 0.3 * np.sin(3 * t)[None, :, None] * np.ones((2, 1, 1))
    q0 = np.array([[0.2, 0.1], [0.3, -0.1]])
    th = np.array([2.0, 1.0, 3.0])
    y = shiftlab.simulate(m, th, q0, t, u).states
    cost = OutputErrorCost(m, t, u, y + 0.01, ["x", "v"])
    a = cost.value_and_grad(th * 1.1, q0)
    b = cost.with_adjoint(NumbaAdjoint()).value_and_grad(th * 1.1, q0)
    assert abs(a[0] - b[0]) <= 1e-13 * abs(a[0])
    np.testing.assert_allclose(b[1], a[1], rtol=1e-11)
    np.testing.assert_allclose(b[2], a[2], rtol=1e-10, atol=1e-14)


def test_invalid_trajectory_is_inf_and_input_gradients_are_refused():
    m = Combined()
    cost, q0 = _cost(m, m.nominal_theta(), adjoint=NumbaAdjoint())
    bad = q0.copy()
    bad[0, 1] = -0.5  # turbine speed below zero: outside the valid region
    J, g, gq = cost.value_and_grad(m.nominal_theta(), bad)
    assert J == np.inf and not np.any(g)
    assert np.isinf(cost.with_adjoint(DiscreteAdjoint()).value_and_grad(
        m.nominal_theta(), bad)[0])
    with pytest.raises(ModelError, match="input gradients"):
        cost.value_and_grad_inputs(m.nominal_theta(), q0)


def test_unsupported_primitive_is_named():
    m = FunctionModel(lambda q, th, u: jnp.cumsum(q) * th[0] + u[0], ["x", "v"],
                      ["engine_torque"], ["a"], name="cumsum model")
    t = np.arange(20) * DT
    u = np.ones((1, 20, 1))
    cost = OutputErrorCost(m, t, u, np.zeros((1, 20, 2)), ["x", "v"],
                           adjoint=NumbaAdjoint())
    with pytest.raises(ModelError, match="cumsum"):
        cost.value_and_grad(np.array([0.1]), np.array([[0.1, 0.2]]))


def test_nuisance_gain_model():
    """The per-shift gain wrapper (extra constant states) compiles and agrees too."""
    from shiftlab.identify.nuisance import InputGainModel

    m = InputGainModel(TorqueConverter())
    t = np.arange(K) * DT
    u = shift_inputs(TorqueConverter(), t, 2, 0)
    q0 = np.hstack([initial_states(TorqueConverter(), 2, 0), [[1.05], [0.97]]])
    th = m.nominal_theta()
    y = shiftlab.simulate(m, th, q0, t, u).states[..., :2]
    cost = OutputErrorCost(m, t, u, y + 0.01, ["engine_speed", "turbine_speed"])
    a = cost.value_and_grad(th * 1.02, q0)
    b = cost.with_adjoint(NumbaAdjoint(parallel=False)).value_and_grad(th * 1.02, q0)
    assert abs(a[0] - b[0]) <= 1e-13 * abs(a[0])
    np.testing.assert_allclose(b[1], a[1], rtol=1e-11)
    np.testing.assert_allclose(b[2], a[2], rtol=1e-10, atol=1e-14)


_CACHE_SCRIPT = """
import json, sys
import numpy as np
sys.path.insert(0, {tests!r})
from test_numba_adjoint import _cost
from shiftlab.adjoint import NumbaAdjoint
from shiftlab.adjoint.numba_kernel import compile_kernel
from shiftlab.models import TorqueConverter
m = TorqueConverter()
cost, q0 = _cost(m, m.nominal_theta())
J, g, gq = cost.with_adjoint(NumbaAdjoint(parallel=False)).value_and_grad(
    m.nominal_theta() * 1.03, q0)
fb = compile_kernel(m, False)[0]
print(json.dumps(dict(J=float(J), g=np.asarray(g).tolist(), hits=sum(fb.stats.cache_hits.values()),
                      misses=sum(fb.stats.cache_misses.values()))))
"""


@pytest.mark.slow
def test_kernel_is_cached_on_disk_checked_and_optional(tmp_path):
    """A second process loads the machine code (Numba cache hit, no compile); a kernel
    file that is not the generated text is rewritten (what runs is always compiled from
    the generated text); a read-only cache folder or the cache off: compiled in memory,
    the same numbers."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = _CACHE_SCRIPT.format(tests=str(Path(__file__).parent))

    def run(**env):
        p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                           env={**os.environ, "SHIFTLAB_NUMBA_CACHE_DIR": str(tmp_path),
                                **env}, check=True)
        return json.loads(p.stdout.strip().splitlines()[-1])

    first = run()
    assert first["hits"] == 0 and first["misses"] == 1
    (kernel,) = tmp_path.glob("kernel_*.py")
    text = kernel.read_text()
    second = run()
    assert second["hits"] == 1 and second["misses"] == 0
    assert second["J"] == first["J"] and second["g"] == first["g"]
    tampered = text.replace("return 0", "return 1", 1)
    assert tampered != text
    kernel.write_text(tampered)  # tampered / stale: rewritten (Numba's cache is keyed
    third = run()  # by the file's content, so the original machine code is valid again)
    assert kernel.read_text() == text
    assert third["J"] == first["J"] and third["g"] == first["g"]
    off = run(SHIFTLAB_NUMBA_CACHE="0")
    assert off["hits"] == 0 and off["J"] == first["J"] and off["g"] == first["g"]
    blocked = tmp_path / "blocked"
    blocked.mkdir(mode=0o700)
    (blocked / kernel.name).mkdir()  # its file name taken by a folder: cannot be written
    frozen = run(SHIFTLAB_NUMBA_CACHE_DIR=str(blocked))
    assert frozen["J"] == first["J"] and frozen["hits"] == 0
    assert [p.name for p in blocked.iterdir()] == [kernel.name]  # no temp file left


def test_cache_folder_others_can_write_is_refused(tmp_path, monkeypatch):
    from shiftlab.adjoint.numba_kernel import kernel_cache_dir

    d = tmp_path / "shared"
    d.mkdir()
    d.chmod(0o777)
    monkeypatch.setenv("SHIFTLAB_NUMBA_CACHE_DIR", str(d))
    with pytest.warns(UserWarning, match="not private"):
        assert kernel_cache_dir() is None
    d.chmod(0o700)
    assert kernel_cache_dir() == str(d)


def test_jax_cache_folder_others_can_write_is_refused(tmp_path):
    """The JAX compilation cache holds executables: shiftlab's first use of JAX refuses a
    folder others can write (warning, cache off) and uses a private one."""
    import os
    import subprocess
    import sys

    code = ("import warnings; warnings.simplefilter('always'); import shiftlab.models, jax; "
            "print(repr(jax.config.jax_compilation_cache_dir))")
    d = tmp_path / "shared"
    d.mkdir()
    d.chmod(0o777)
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_COMPILATION_CACHE_DIR", "SHIFTLAB_JAX_CACHE")}

    def run():
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env={**env, "SHIFTLAB_JAX_CACHE_DIR": str(d)}, timeout=120)
        assert p.returncode == 0, p.stderr
        return p.stdout.strip().splitlines()[-1], p.stderr

    out, err = run()
    assert out == "None" and "not private to this user" in err and "jax cache" in err
    d.chmod(0o700)
    out, err = run()
    assert out == repr(str(d)) and "not private" not in err


def test_non_uniform_grid_same_as_the_discrete_adjoint():
    """On a grid of 10, 20 and 5 ms steps the kernel gives the discrete adjoint's J and
    gradients, and J is the trapezoid rule over the actual steps (not a uniform grid's)."""
    pytest.importorskip("numba")
    m = TorqueConverter()
    t = np.cumsum(np.r_[0.0, np.full(60, 0.01), np.full(30, 0.02), np.full(20, 0.005)])
    u = shift_inputs(m, t, 2, 0)
    q0 = initial_states(m, 2, 0)
    y = shiftlab.simulate(m, m.nominal_theta(), q0, t, u).states + 0.01
    cost = OutputErrorCost(m, t, u, y, ["engine_speed", "turbine_speed"], R0=1.0, Rbar=1e-3,
                           theta_ref=m.nominal_theta())
    th = m.nominal_theta() * 1.02
    J0, g0, gq0 = cost.value_and_grad(th, q0)
    J1, g1, gq1 = cost.with_adjoint(NumbaAdjoint(parallel=False)).value_and_grad(th, q0)
    assert abs(J1 - J0) <= 1e-13 * abs(J0)
    np.testing.assert_allclose(g1, g0, rtol=1e-11, atol=1e-13 * np.abs(g0).max())
    np.testing.assert_allclose(gq1, gq0, rtol=1e-11, atol=1e-13 * np.abs(gq0).max())
    r = shiftlab.simulate(m, th, q0, t, u).states - y
    h = np.diff(t)
    w = np.r_[h, 0.0] / 2 + np.r_[0.0, h] / 2
    J = 0.5 * np.einsum("k,eki,eki->", w, r, r) + 0.5 * np.sum((q0 - y[:, 0]) ** 2)
    J += 0.5 * 1e-3 * np.sum((th - m.nominal_theta()) ** 2)
    assert J1 == pytest.approx(J, rel=1e-12)
