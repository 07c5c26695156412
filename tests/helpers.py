"""Shift-like test problems for every model (normalized units, time in seconds)."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from shiftlab.models import (
    Combined,
    ShiftControl,
    TorqueConverter,
    Transmission,
    combined_options,
)

Q0 = {
    "torque-converter": [0.45, 0.40],
    "transmission": [0.18, 0.50, 0.50, 0.80],
    "combined": [0.45, 0.40, 0.18, 0.50, 0.50, 0.80],
    "shift-control": [0.45, 0.40, 0.18, 0.50, 0.50, 0.80, 0.40],
}

LOAD_SHARE = combined_options("load_share")
MODELS = [TorqueConverter(), Transmission(), Combined(), Combined(**LOAD_SHARE), ShiftControl(),
          ShiftControl(jerk_tau=0.016, **LOAD_SHARE)]


def model_id(model) -> str:
    """A test id: the model's name and its structural options where not the defaults."""
    extra = [getattr(model, "offgoing", None) or getattr(
        getattr(model, "_combined", None), "offgoing", "capacity")]
    extra = [] if extra == ["capacity"] else [extra[0].replace("_", "-")]
    if getattr(model, "jerk_tau", 0):
        extra.append("jerk")
    return "-".join([model.name, *extra])


def ramp(t, t0, t1):
    return np.clip((t - t0) / (t1 - t0), 0.0, 1.0)


def shift_inputs(model, t, E=1, seed=0):
    """(E, K, n_inputs) inputs of a 1-2 upshift at t = 1 s, with shift-to-shift spread."""
    rng = np.random.default_rng(seed)
    K = t.size
    u = np.zeros((E, K, model.n_inputs))
    for e in range(E):
        a = 1 + 0.05 * rng.standard_normal(3)
        yf = 0.4 * a[0] * (1 - 0.25 * ramp(t, 1.1, 1.2) * (1 - ramp(t, 1.5, 1.6)))
        c0 = 0.5 * a[1] * (1 - ramp(t, 1.0, 1.15))
        c1 = 0.6 * a[2] * ramp(t, 1.0, 1.2)
        if model.name == "torque-converter":
            yp = 0.8 - 0.3 * ramp(t, 1.0, 1.15) + 0.15 * ramp(t, 1.15, 1.6)
            npp = 0.18 + 0.01 * t
            u[e] = np.stack([yf, yp, npp], -1)
        elif model.name == "shift-control":
            u[e] = np.stack([np.gradient(yf, t), c1, c0], -1)
        else:
            u[e] = np.stack([yf, c0, c1], -1)
    return u


def initial_states(model, E=1, seed=0, spread=0.01):
    rng = np.random.default_rng(seed + 100)
    q0 = np.array(Q0[model.name])
    if model.n_states > q0.size:  # ShiftControl's jerk filter starts on Ῡp
        q0 = np.append(q0, q0[5])
    return q0[None] * (1 + spread * rng.standard_normal((E, q0.size)))


@contextlib.contextmanager
def lowered_programs():
    """Yields a list that collects the name of every program JAX lowers meanwhile (a
    lowering happens on every compile, from the persistent cache or not)."""
    from jax import monitoring

    if not hasattr(monitoring, "unregister_event_duration_listener"):
        pytest.skip("this jax cannot unregister a monitoring listener")
    lowered = []

    def listen(event, secs, fun_name=None, **_):
        if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
            lowered.append(fun_name)

    monitoring.register_event_duration_secs_listener(listen)
    try:
        yield lowered
    finally:
        monitoring.unregister_event_duration_listener(listen)


def knot_gradient_error(problem, first: int = 2):
    """(x, J, rel. error of DJ/Dx vs central differences) of a control problem at its
    initial guess, on four knots spread over both controls."""
    from shiftlab.adjoint import central_difference, rel_error

    x = problem.x_from_profiles(*problem.initial_profiles())
    J, g = problem.value_and_grad(x)
    n0 = problem.n_knots[0]
    idx = [first, n0 // 2, n0 + first - 1, n0 + problem.n_knots[1] // 2]

    def f(v):
        return problem.value(x + np.eye(x.size)[idx].T @ v)

    fd = central_difference(f, np.zeros(len(idx)), rel_step=1e-4)
    return x, J, rel_error(g[idx], fd)

