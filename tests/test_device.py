"""shiftlab.device.Program: compiles started ahead on a compile thread."""

from __future__ import annotations

import contextlib
import threading
import warnings

import numpy as np
import pytest

from shiftlab import device
from shiftlab.device import Program, cancel_on_error


@contextlib.contextmanager
def backend_compiles():
    """Yields a list of (program name, thread name) of every XLA compile meanwhile."""
    from jax import monitoring

    if not hasattr(monitoring, "unregister_event_duration_listener"):
        pytest.skip("this jax cannot unregister a monitoring listener")
    seen = []

    def listen(event, secs, fun_name=None, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            seen.append((fun_name, threading.current_thread().name))

    monitoring.register_event_duration_secs_listener(listen)
    try:
        yield seen
    finally:
        monitoring.unregister_event_duration_listener(listen)


needs_precompile = pytest.mark.skipif(not device.PRECOMPILE,
                                      reason="SHIFTLAB_PRECOMPILE=0 turns compiles ahead off")


def _on_compile_thread(thread: str) -> bool:
    return thread.startswith("shiftlab-compile")


@needs_precompile
def test_precompiled_program_compiles_once_on_a_compile_thread():
    def scaled(x, a):
        return x * a + 1.0

    prog = Program(scaled)
    with backend_compiles() as seen:
        fut = prog.precompile(np.zeros(3), 2.0)
        assert prog.precompile(np.zeros(3), 5.0) is None  # same signature: started already
        y = prog(np.ones(3), 2.0)  # waits for the background compile, then uses it
        assert fut.done() and fut.exception() is None
        ours = [t for f, t in seen if f == "jit(scaled)"]
        assert len(ours) == 1 and _on_compile_thread(ours[0]), seen
        prog(np.ones(4), 2.0)  # another shape: compiled by the call itself
        ours = [t for f, t in seen if f == "jit(scaled)"]
    np.testing.assert_allclose(y, 3.0)
    assert len(ours) == 2 and ours[1] == threading.current_thread().name


def test_signature_tells_apart_what_jit_compiles_apart():
    import jax.numpy as jnp

    prog = Program(lambda m, x, tree: x, static_argnums=0)
    sig = prog._signature
    x = np.zeros(2)
    assert sig(("a", x, (1.0,)), {}) == sig(("a", np.ones(2), (3.0,)), {})  # values: same
    assert sig(("a", x, (1.0,)), {}) != sig(("b", x, (1.0,)), {})  # a static value
    assert sig(("a", x, (1.0,)), {}) != sig(("a", x, (1.0, 2.0)), {})  # tree structure
    assert sig(("a", x, 1.0), {}) != sig(("a", x, np.float64(1.0)), {})  # weak vs strong
    assert sig(("a", jnp.asarray(1.0), 1), {}) != sig(("a", jnp.float64(1.0), 1), {})
    assert sig(("a", x.astype(np.float32), 1), {}) != sig(("a", x, 1), {})  # dtype


@needs_precompile
def test_precompile_waits_for_what_it_comes_after():
    order = []
    first = Program(lambda x: (order.append("first"), x + 1)[1])
    second = Program(lambda x: (order.append("second"), x - 1)[1])
    f1 = first.precompile(np.zeros(2))
    f2 = second.precompile(np.zeros(2), after=[f1, None])
    f2.result()
    assert order == ["first", "second"]


@needs_precompile
def test_failed_background_compile_raises_at_the_call():
    prog = Program(lambda x: x @ x)  # (2, 3) @ (2, 3): a shape error while tracing
    fut = prog.precompile(np.zeros((2, 3)))
    assert fut.exception() is not None
    with pytest.raises(TypeError, match="dot_general"):
        prog(np.zeros((2, 3)))


@needs_precompile
def test_an_error_cancels_the_compiles_not_started():
    gate = threading.Event()
    blocker = Program(lambda x: x + 1)
    queued = Program(lambda x: x * 2)
    f0 = device._compile_pool().submit(gate.wait)  # occupy the compile threads
    f1 = device._compile_pool().submit(gate.wait)
    fut = queued.precompile(np.zeros(2))
    with pytest.raises(KeyboardInterrupt), cancel_on_error([fut, None]):
        raise KeyboardInterrupt
    gate.set()
    f0.result(), f1.result()
    assert fut.cancelled()
    assert queued.precompile(np.zeros(2)) is not None  # cancelled: may start again
    np.testing.assert_allclose(queued(np.ones(2)), 2.0)
    del blocker


def test_precompile_off_is_a_no_op(monkeypatch):
    monkeypatch.setattr(device, "PRECOMPILE", False)
    device._compile_pool.cache_clear()
    try:
        prog = Program(lambda x: x + 1.0)
        assert prog.precompile(np.zeros(2)) is None
        np.testing.assert_allclose(prog(np.zeros(2)), 1.0)
    finally:
        monkeypatch.undo()
        device._compile_pool.cache_clear()


@needs_precompile
def test_combined_fit_compiles_its_programs_ahead(monkeypatch):
    """A Combined fit (geodesic steps, stability penalty, the start's torque-path refit)
    compiles its sensitivity scan, stability Jacobian and rows and simulation on compile
    threads, each once, none on the main thread, and every one of them is used."""
    from shiftlab import plant
    from shiftlab.data import Experiment
    from shiftlab.identify import IdentificationProblem, fit
    from shiftlab.identify import problem as problem_mod
    from shiftlab.identify import stability as stability_mod
    from shiftlab.models import Combined

    monkeypatch.setattr(problem_mod, "_SENS_CACHE", {})
    monkeypatch.setattr(stability_mod, "_PENALTY_PROGRAMS", {})
    shift = plant.ensemble(1, seed=4)[0]
    t = shift.time[::2][:53]  # 50 Hz, a grid no other test uses
    exp = Experiment(t, {k: np.interp(t, shift.time, v) for k, v in shift.channels.items()},
                     name="ahead")
    started, called = [], []
    real_pre, real_call = Program.precompile, Program.__call__

    def pre(self, *a, **kw):
        fut = real_pre(self, *a, **kw)
        if fut is not None:
            started.append((getattr(self, "__name__", "?"), self._signature(a, {})))
        return fut

    def call(self, *a, **kw):
        called.append((getattr(self, "__name__", "?"), self._signature(a, kw)))
        return real_call(self, *a, **kw)

    monkeypatch.setattr(Program, "precompile", pre)
    monkeypatch.setattr(Program, "__call__", call)
    with backend_compiles() as seen, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = fit(IdentificationProblem(Combined(), [exp]), covariance=False)
    assert np.isfinite(r.cost)
    names = {"sensitivity_scan", "res_and_jac", "residuals", "_simulate_jit"}
    assert {n for n, _ in started} == names
    assert set(started) <= set(called)  # nothing compiled for nothing
    ahead = [(f, th) for f, th in seen if f.removeprefix("jit(").rstrip(")") in names]
    assert sorted(f for f, _ in ahead) == sorted(f"jit({n})" for n in names), seen
    assert all(_on_compile_thread(th) for _, th in ahead), ahead


def test_map_blocks_keeps_order_and_does_not_nest():
    from shiftlab.device import map_blocks

    outer, inner_threads = [], []

    def f(a, b):
        me = threading.current_thread().name
        outer.append(me)

        def g(x):
            inner_threads.append((me, threading.current_thread().name))
            return x

        inner = map_blocks(g, [(1,), (2,), (3,)], threads=2)  # in a worker: in turn
        return a * 10 + b, inner

    out = map_blocks(f, [(i, i + 1) for i in range(7)], threads=2)
    assert [o[0] for o in out] == [i * 10 + i + 1 for i in range(7)]
    assert all(o[1] == [1, 2, 3] for o in out)
    assert outer[0] == threading.current_thread().name  # the first block: the caller's
    workers = [t for t in outer[1:] if t.startswith("shiftlab-block")]
    assert len(workers) == 6
    # a worker's own map_blocks ran on that worker, not on the pool it is part of
    assert all(o == i for o, i in inner_threads if o.startswith("shiftlab-block"))


def test_map_blocks_raises_a_workers_error():
    from shiftlab.device import map_blocks

    def f(k):
        if k == 4:
            raise ValueError("block 4 is bad")
        return k

    with pytest.raises(ValueError, match="block 4 is bad"):
        map_blocks(f, [(k,) for k in range(6)], threads=2)


def test_blocks_side_by_side_give_the_same_cost_and_gradients(monkeypatch):
    """A blocked ensemble cost on two worker threads equals the one evaluated in turn, to
    the last bit (the same blocks, the prior once, summed in the same order), for J, the
    θ and q0 gradients and the input gradients with ``u`` given per call; the blocks
    after the first ran on the worker threads."""
    import shiftlab.adjoint.cost as cost_mod
    from helpers import initial_states, shift_inputs
    from shiftlab.adjoint import OutputErrorCost
    from shiftlab.integrate import simulate
    from shiftlab.models import TorqueConverter

    m = TorqueConverter()
    t = np.arange(59) * 0.01  # a grid no other test uses: its programs are new
    u = shift_inputs(m, t, E=13, seed=2)
    q0 = initial_states(m, E=13, seed=2)
    th = m.nominal_theta()
    y = simulate(m, th, q0, t, u).states
    cost = OutputErrorCost(m, t, u, y * 1.01, list(m.state_names), y0=y[:, 0],
                           Rbar=1e-3, theta_ref=th * 0.9)
    cost.block_size = 4  # 4 blocks (the last of 1)
    threads = []
    real = cost_mod._value_and_grad

    def spy(*a, **kw):
        threads.append(threading.current_thread().name)
        return real(*a, **kw)

    monkeypatch.setattr(cost_mod, "_value_and_grad", spy)
    got = {}
    with backend_compiles() as seen:
        for n in (2, 1):  # side by side first: its workers meet the remainder's shape
            cost.block_threads = n
            got[n] = (cost.value(th * 1.02, q0), *cost.value_and_grad(th * 1.02, q0),
                      *cost.value_and_grad_inputs(th * 1.02, q0, u * 1.01))
    assert got[1][0] == got[2][0] and got[1][1] == got[2][1] and got[1][4] == got[2][4]
    for k in (2, 3, 5, 6):
        np.testing.assert_array_equal(got[1][k], got[2][k])
    assert sum(th.startswith("shiftlab-block") for th in threads[:8]) == 6  # n = 2: 3 + 3
    # at most one compile per program, block shape (4, 1) and gradient kind (θ, u): no
    # compile twice side by side (fewer where the persistent cache has them)
    names = [f for f, _ in seen]
    assert names.count("jit(_value_and_grad)") <= 4 and names.count("jit(_value)") <= 2, seen
