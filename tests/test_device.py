"""shiftlab.device.Program: compiles started ahead on a compile thread."""

import numpy as np
import pytest

from shiftlab import device
from shiftlab.device import Program


def _counting(fun):
    traces = []

    def f(*args):
        traces.append(1)  # runs once per trace
        return fun(*args)

    return f, traces


def test_precompiled_program_is_not_traced_again():
    f, traces = _counting(lambda x, a: x * a + 1.0)
    prog = Program(f)
    fut = prog.precompile(np.zeros(3), 2.0)
    assert prog.precompile(np.zeros(3), 5.0) is None  # same signature: started already
    y = prog(np.ones(3), 2.0)  # waits for the background compile, then uses it
    assert fut.done() and fut.exception() is None
    np.testing.assert_allclose(y, 3.0)
    assert len(traces) == 1
    prog(np.ones(4), 2.0)  # another shape: a compile of its own
    assert len(traces) == 2


def test_precompile_waits_for_what_it_comes_after():
    order = []
    first = Program(lambda x: (order.append("first"), x + 1)[1])
    second = Program(lambda x: (order.append("second"), x - 1)[1])
    f1 = first.precompile(np.zeros(2))
    f2 = second.precompile(np.zeros(2), after=[f1, None])
    f2.result()
    assert order == ["first", "second"]


def test_failed_background_compile_raises_at_the_call():
    prog = Program(lambda x: x @ x)  # (2, 3) @ (2, 3): a shape error while tracing
    fut = prog.precompile(np.zeros((2, 3)))
    assert fut.exception() is not None
    with pytest.raises(TypeError, match="dot_general"):
        prog(np.zeros((2, 3)))


def test_precompile_off_is_a_no_op(monkeypatch):
    monkeypatch.setattr(device, "PRECOMPILE", False)
    device._compile_pool.cache_clear()
    try:
        f, traces = _counting(lambda x: x + 1.0)
        prog = Program(f)
        assert prog.precompile(np.zeros(2)) is None
        assert traces == []
        np.testing.assert_allclose(prog(np.zeros(2)), 1.0)
    finally:
        monkeypatch.undo()
        device._compile_pool.cache_clear()


def test_fit_precompiles_what_it_runs():
    """A Gauss-Newton fit's programs compile ahead: the sensitivity scan is traced once,
    on a compile thread, and the fit's own calls find it (no second trace)."""
    import threading
    import warnings

    from shiftlab import plant
    from shiftlab.identify import IdentificationProblem, fit
    from shiftlab.identify import problem as P
    from shiftlab.models import TorqueConverter

    prob = IdentificationProblem(TorqueConverter(), plant.ensemble(2, seed=4), nuisance=())
    key = (prob.model, prob.substeps, tuple(prob.meas_idx))
    P._SENS_CACHE.pop(key, None)
    threads = []
    real = P._sensitivity_program

    def spy(*k):
        prog = real(*k)
        inner = prog._fun

        def traced(*a):
            threads.append(threading.current_thread().name)
            return inner(*a)

        prog._fun = traced
        return prog

    P._sensitivity_program = spy
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = fit(prob, covariance=False)
    finally:
        P._sensitivity_program = real
        P._SENS_CACHE.pop(key, None)
    assert np.isfinite(r.cost)
    assert len(threads) == 1 and threads[0].startswith("shiftlab-compile")
