"""Fixed-step RK4 on the data grid, batched over an ensemble of experiments.

One RK4 step per sample interval (``substeps=m`` splits it in m), inputs interpolated
linearly between samples: the midpoint stages use the average of the two samples.
The time grid may be non-uniform; each interval is one step of its own length.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from shiftlab._jax import jax, jnp
from shiftlab.device import Program, jit_arg
from shiftlab.errors import DataError, SimulationError


def stage_fractions(substeps: int = 1) -> np.ndarray:
    """Where each RK4 stage samples the input: u = u0 + a (u1 − u0), a of shape (4m,)."""
    m = int(substeps)
    return np.array([a for j in range(m)
                     for a in (j / m, (j + 0.5) / m, (j + 0.5) / m, (j + 1) / m)])


def make_stage_step(rhs, substeps: int = 1):
    """Like :func:`make_step`, also returning the 4m RK4 stage points X (4m, n).

    Stage i of the step evaluates ``rhs(X[i], theta, u0 + a[i] (u1 − u0))`` with
    ``a = stage_fractions(m)``; the discrete adjoint linearizes ``rhs`` there.
    """
    m = int(substeps)
    if m < 1:
        raise SimulationError(f"`substeps` must be a positive integer, got {substeps!r}")

    def step(q, theta, u0, u1, h):
        hs = h / m
        du = u1 - u0
        xs = []
        for j in range(m):
            ua = u0 + (j / m) * du
            ub = u0 + ((j + 0.5) / m) * du
            uc = u0 + ((j + 1) / m) * du
            k1 = rhs(q, theta, ua)
            x2 = q + 0.5 * hs * k1
            k2 = rhs(x2, theta, ub)
            x3 = q + 0.5 * hs * k2
            k3 = rhs(x3, theta, ub)
            x4 = q + hs * k3
            k4 = rhs(x4, theta, uc)
            xs += [q, x2, x3, x4]
            q = q + (hs / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return q, jnp.stack(xs)

    return step


def make_step(rhs, substeps: int = 1):
    """One data-grid step q_k -> q_{k+1} of ``m`` RK4 substeps for a single experiment.

    ``step(q, theta, u0, u1, h)``: u0, u1 are the input samples at both ends of the
    interval of length h [s]; the input is linear in between.  (The same arithmetic as
    :func:`make_stage_step`, without keeping the stage points.)
    """
    m = int(substeps)
    if m < 1:
        raise SimulationError(f"`substeps` must be a positive integer, got {substeps!r}")

    def step(q, theta, u0, u1, h):
        hs = h / m
        du = u1 - u0
        for j in range(m):
            ua = u0 + (j / m) * du
            ub = u0 + ((j + 0.5) / m) * du
            uc = u0 + ((j + 1) / m) * du
            k1 = rhs(q, theta, ua)
            k2 = rhs(q + 0.5 * hs * k1, theta, ub)
            k3 = rhs(q + 0.5 * hs * k2, theta, ub)
            k4 = rhs(q + hs * k3, theta, uc)
            q = q + (hs / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return q

    return step


def batched_step(step):
    """``step`` vectorized over experiments: q (E,n), u0/u1 (E,n_in), shared theta and h."""
    return jax.vmap(step, in_axes=(0, None, 0, 0, None))


def forward_states(step, theta, q0, u, h, unroll: int = 1):
    """Scan the batched step over the grid. q0 (E,n), u (E,K,n_in), h (K-1,) -> (E,K,n)."""
    bstep = batched_step(step)
    ut = jnp.swapaxes(u, 0, 1)  # (K, E, n_in)

    def body(q, xs):
        u0, u1, hk = xs
        qn = bstep(q, theta, u0, u1, hk)
        return qn, qn

    _, qs = jax.lax.scan(body, q0, (ut[:-1], ut[1:], h), unroll=unroll)
    return jnp.concatenate([q0[:, None, :], jnp.swapaxes(qs, 0, 1)], axis=1)


def forward_stages(stage_step, theta, q0, u, h, unroll: int = 1):
    """Scan a :func:`make_stage_step` step over the grid, keeping every stage point.

    -> (q_K (E, n), X (K-1, E, 4m, n)); the grid states are X[:, :, 0] and q_K.
    """
    bstep = jax.vmap(stage_step, in_axes=(0, None, 0, 0, None))
    ut = jnp.swapaxes(u, 0, 1)  # (K, E, n_in)

    def body(q, xs):
        u0, u1, hk = xs
        return bstep(q, theta, u0, u1, hk)

    return jax.lax.scan(body, q0, (ut[:-1], ut[1:], h), unroll=unroll)


@partial(Program, fast_compile=False, static_argnums=(0, 1))
def _simulate_jit(model, substeps, theta, q0, u, h):
    q = forward_states(make_step(model.rhs, substeps), theta, q0, u, h)
    ok = model.valid(q)  # (E, K)
    # once invalid, stay invalid: everything after the first bad sample is NaN
    ok = jnp.cumprod(ok.astype(jnp.int32), axis=1).astype(bool)
    return jnp.where(ok[..., None], q, jnp.nan), ok


@dataclass
class SimulationResult:
    """States on the sample grid and a validity status per experiment.

    ``states``: (E, K, n) (or (K, n) for a single experiment); samples from the first
    invalid one on are NaN.  ``valid``: (E,) bool.  ``first_invalid``: (E,) sample index
    of the first invalid state (-1 when valid).  ``message``: one line for humans.
    """

    t: np.ndarray
    states: np.ndarray
    valid: np.ndarray
    first_invalid: np.ndarray
    state_names: tuple[str, ...]

    @property
    def all_valid(self) -> bool:
        return bool(np.all(self.valid))

    @property
    def message(self) -> str:
        if self.all_valid:
            return "ok"
        bad = np.flatnonzero(~np.atleast_1d(self.valid))
        k = int(np.atleast_1d(self.first_invalid)[bad[0]])
        return (
            f"{bad.size} of {np.atleast_1d(self.valid).size} simulations left the valid "
            f"region (non-finite state or turbine speed <= eps); first: experiment "
            f"{int(bad[0])} at t = {self.t[k]:.4g} s"
        )

    def raise_if_invalid(self):
        if not self.all_valid:
            raise SimulationError(self.message)
        return self

    def state(self, name: str) -> np.ndarray:
        return self.states[..., self.state_names.index(name)]


def check_grid(t) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise DataError(f"`t` must be a 1-D array of at least 2 samples, got shape {t.shape}")
    d = np.diff(t)
    if not np.all(np.isfinite(t)) or np.any(d <= 0):
        row = int(np.argmax(~(np.isfinite(d) & (d > 0)))) + 1
        raise DataError(f"`t` must be finite and strictly increasing; sample {row} is not")
    return t


def as_batch(model, q0, u, K: int):
    """Validate shapes; return (q0 (E,n), u (E,K,n_in), batched?)."""
    q0 = jit_arg(q0)
    u = jit_arg(u)
    batched = q0.ndim == 2
    if not batched:
        q0, u = q0[None], u[None]
    n, ni = model.n_states, model.n_inputs
    if q0.ndim != 2 or q0.shape[1] != n:
        raise DataError(f"`q0` must have shape (E, {n}) or ({n},) for {model.name}, "
                        f"got {tuple(q0.shape)}")
    if u.ndim == 2 and ni == u.shape[-1] and q0.shape[0] == 1:
        u = u[None]
    if u.shape != (q0.shape[0], K, ni):
        raise DataError(
            f"`u` must have shape (E={q0.shape[0]}, K={K}, n_inputs={ni}) with inputs "
            f"{list(model.input_names)}, got {tuple(u.shape)}"
        )
    return q0, u, batched


def _simulate_args(model, theta, q0, t, u, substeps):
    """(the arguments of ``_simulate_jit``, batched?) for :func:`simulate`."""
    theta = jit_arg(theta)
    if theta.shape != (model.n_params,):
        raise DataError(f"`theta` must have {model.n_params} values for {model.name}, "
                        f"got shape {tuple(theta.shape)}")
    q0, u, batched = as_batch(model, q0, u, t.size)
    return (model, int(substeps), theta, q0, u, jit_arg(np.diff(t))), batched


def precompile_simulation(model, q0, t, u, substeps: int = 1, after=()):
    """Start compiling :func:`simulate`'s program for these shapes on a compile thread
    (:meth:`shiftlab.device.Program.precompile`; θ's values do not matter)."""
    args, _ = _simulate_args(model, np.zeros(model.n_params), q0, check_grid(t), u, substeps)
    return _simulate_jit.precompile(*args, after=after)


def simulate(model, theta, q0, t, u, substeps: int = 1) -> SimulationResult:
    """Simulate ``model`` with RK4 on the sample grid ``t`` [s].

    q0: (n,) or (E, n); u: (K, n_inputs) or (E, K, n_inputs) in ``model.input_names``
    order.  Returns a :class:`SimulationResult` whose ``states`` are (K, n) or (E, K, n).
    """
    t = check_grid(t)
    args, batched = _simulate_args(model, theta, q0, t, u, substeps)
    q, ok = _simulate_jit(*args)
    q, ok = np.asarray(q), np.asarray(ok)
    valid = ok.all(axis=1)
    first = np.where(valid, -1, np.argmin(ok, axis=1))
    if not batched:
        q, valid, first = q[0], valid[0], first[0]
    return SimulationResult(t, q, np.asarray(valid), np.asarray(first), model.state_names)
