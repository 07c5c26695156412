"""The paper's identification cost J and its gradient, with a choice of adjoint.

>>> cost = OutputErrorCost(Combined(), t, u, y, measured=["engine_speed", ...])
>>> J, dJ_dtheta, dJ_dq0 = cost.value_and_grad(theta, q0)

Adjoint strategies are objects: :class:`DiscreteAdjoint` (default; exact gradient of
the computed J), :class:`ContinuousAdjoint` (the paper's eq. 9), :class:`AutoDiff`
(``jax.grad`` through the scan; a reference).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from shiftlab._jax import jax, jnp
from shiftlab.adjoint import autodiff, continuous, discrete
from shiftlab.adjoint.terms import CostData, CostSpec, Select, as_weight, trapezoid_weights
from shiftlab.device import jit_arg, map_blocks, to_device
from shiftlab.errors import DataError
from shiftlab.integrate import check_grid

# --- strategies -------------------------------------------------------------------------


@dataclass(frozen=True)
class DiscreteAdjoint:
    """Discrete adjoint of the RK4 scheme (discretize-then-optimize): exact to round-off."""

    name = "discrete"
    kernel = staticmethod(discrete.value_and_grad)


@dataclass(frozen=True)
class ContinuousAdjoint:
    """The paper's continuous adjoint (eq. 9), integrated backwards along the trajectory."""

    name = "continuous"
    kernel = staticmethod(continuous.value_and_grad)


@dataclass(frozen=True)
class AutoDiff:
    """``jax.grad`` through the ``lax.scan`` RK4 (reference; slower)."""

    name = "autodiff"
    kernel = staticmethod(autodiff.value_and_grad)


@partial(jax.jit, static_argnums=(0, 1, 5))
def _value_and_grad(adjoint, spec, theta, q0, d, wrt=("theta", "u")):
    J, g_th, g_q0, g_u = adjoint.kernel(spec, theta, q0, d, wrt)
    # DJ/Du not asked for: not returned (its zeros, E×K×n_in, would be copied to the host)
    return J, g_th, g_q0, (g_u if "u" in wrt else None)


@partial(jax.jit, static_argnums=(0,))
def _value(spec, theta, q0, d):
    return discrete.value(spec, theta, q0, d)


def _broadcast(x, shape):
    """x broadcast to shape, staying NumPy (a jit argument) or JAX (a traced value)."""
    return (np if isinstance(x, np.ndarray) else jnp).broadcast_to(x, shape)


# --- the cost ---------------------------------------------------------------------------


class TrajectoryCost:
    """A cost ½Σ w (h(q)−y)ᵀQ(h(q)−y) + IC + prior on a batched RK4 simulation.

    The common machinery of identification (h = C q) and control (h = eq. 11 outputs).
    ``u`` may be replaced per call (control optimization) without recompiling.
    """

    def __init__(self, model, t, u, y, output, ic_idx=(), *, Q=1.0, R0=0.0, Rbar=0.0,
                 theta_ref=None, y0=None, adjoint=None, substeps: int = 1):
        self.model = model
        self.t = check_grid(t)
        K = self.t.size
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        if u.ndim == 2:
            u = u[None]
        if y.ndim == 2:
            y = y[None]
        E = u.shape[0]
        if u.shape != (E, K, model.n_inputs):
            raise DataError(
                f"`u` must have shape (E, K={K}, {model.n_inputs}) for inputs "
                f"{list(model.input_names)}, got {u.shape}")
        m = y.shape[-1]
        if y.shape != (E, K, m):
            raise DataError(f"`y` must have shape (E={E}, K={K}, m), got {y.shape}")
        for name, a in (("u", u), ("y", y)):
            if not np.all(np.isfinite(a)):
                e, k, c = np.argwhere(~np.isfinite(a))[0]
                raise DataError(f"`{name}` is not finite at experiment {e}, sample {k}, "
                                f"column {c}; clean or drop those samples")
        ic_idx = tuple(int(i) for i in ic_idx)
        p = model.n_params
        if y0 is None:
            y0 = np.zeros((E, len(ic_idx)))
        y0 = np.broadcast_to(np.asarray(y0, dtype=float), (E, len(ic_idx)))
        theta_ref = np.zeros(p) if theta_ref is None else np.asarray(theta_ref, dtype=float)
        if theta_ref.shape != (p,):
            raise DataError(f"`theta_ref` must have {p} values, got {theta_ref.shape}")
        self.adjoint = adjoint or DiscreteAdjoint()
        self.spec = CostSpec(model, output, ic_idx, int(substeps))
        self.data = CostData(
            u=to_device(u), y=to_device(y), y0=to_device(y0),
            h=to_device(np.diff(self.t)), w=to_device(trapezoid_weights(self.t)),
            Q=to_device(as_weight(Q, m, "Q")),
            R0=to_device(as_weight(R0, len(ic_idx), "R0")),
            Rbar=to_device(as_weight(Rbar, p, "Rbar")), theta_ref=to_device(theta_ref),
        )

    @property
    def n_experiments(self) -> int:
        return int(self.data.u.shape[0])

    def _args(self, theta, q0, u):
        theta, q0 = jit_arg(theta), jit_arg(q0)
        if q0.ndim == 1:
            q0 = _broadcast(q0, (self.n_experiments, q0.size))
        d = self.data if u is None else self.data._replace(
            u=_broadcast(jit_arg(u), self.data.u.shape))
        return theta, q0, d

    #: ensembles larger than this are evaluated in blocks of this many experiments: the
    #: same J and gradient (the prior counted once), a cache-sized working set and
    #: bounded memory.  None (default): as many experiments as keep the stored stage
    #: points, their adjoints and inputs within ``block_bytes``.
    block_size: int | None = None
    #: working-set budget of one block [bytes].  Measured (Combined, E = 10 000, 2-core
    #: EPYC, 32 MB L3): K = 301 gradient 1.3-1.7 s in blocks of 40-100 (8 MB: 58) vs
    #: 2.7 s in blocks of 1 000 and 2.7 s at 150; K = 121 0.78 s (blocks of 72-144) vs
    #: 1.13 s (1 000)
    block_bytes: int = 8 * 2**20

    def block(self) -> int:
        """Experiments per block (``block_size``, or from ``block_bytes``)."""
        if self.block_size is not None:
            return max(1, int(self.block_size))
        K, n_in = self.data.u.shape[1:]
        n = self.spec.model.n_states
        per = K * 4 * self.spec.substeps * (2 * n + n_in) * 8  # X, κ, U of one shift
        return int(min(1000, max(8, self.block_bytes // per)))

    def _blocks(self, theta, q0, u):
        """(θ, q0, data) per block of experiments; the prior only in the first block."""
        th, q0, d = self._args(theta, q0, u)
        E, B = int(q0.shape[0]), self.block()
        if E <= B:
            return [(th, q0, d)]
        B = -(-E // -(-E // B))  # equal blocks (one shape, one compile, except a remainder)
        out = []
        for a in range(0, E, B):
            sl = slice(a, min(a + B, E))
            db = d._replace(u=d.u[sl], y=d.y[sl], y0=d.y0[sl])
            if a:
                db = db._replace(Rbar=jnp.zeros_like(d.Rbar))
            out.append((th, q0[sl], db))
        return out

    #: worker threads that evaluate the blocks side by side (None: the package's
    #: :data:`shiftlab.device.BLOCK_THREADS`; 1: in turn).  Measured (Combined, E = 10 000,
    #: 173 blocks, 2 cores): gradient 1.0-1.3 s on 2 threads against 1.5-2.0 s in turn.
    block_threads: int | None = None

    def value(self, theta, q0, u=None) -> float:
        """J (``inf`` when any simulation leaves the valid region)."""
        return float(sum(map_blocks(lambda *b: _value(self.spec, *b),
                                    self._blocks(theta, q0, u), self.block_threads)))

    def value_and_grad(self, theta, q0, u=None):
        """(J, DJ/Dθ (p,), DJ/Dq0 (E, n)) from one forward and one adjoint solve."""
        J, g_th, g_q0, _ = self._vg(theta, q0, u, ("theta",))
        return J, g_th, g_q0

    def value_and_grad_all(self, theta, q0, u=None):
        """(J, DJ/Dθ, DJ/Dq0, DJ/Du (E, K, n_inputs)) — every input sample's gradient too."""
        return self._vg(theta, q0, u, ("theta", "u"))

    def value_and_grad_inputs(self, theta, q0, u=None):
        """(J, DJ/Dq0, DJ/Du) without DJ/Dθ (what control optimization needs; cheaper)."""
        J, _, g_q0, g_u = self._vg(theta, q0, u, ("u",))
        return J, g_q0, g_u

    def grad_inputs(self, theta, q0, u=None) -> np.ndarray:
        """DJ/Du for every sample of every input, shape (E, K, n_inputs)."""
        return self.value_and_grad_inputs(theta, q0, u)[2]

    def _vg(self, theta, q0, u, wrt):
        if getattr(self.adjoint, "host_kernel", False):  # NumbaAdjoint: one compiled loop
            if u is not None or "u" in wrt:
                from shiftlab.errors import ModelError

                raise ModelError(f"{type(self.adjoint).__name__} gives DJ/Dθ and DJ/Dq0 "
                                 "only; use DiscreteAdjoint() for input gradients")
            J, g_th, g_q0 = self.adjoint.value_and_grad(self, theta, q0)
            return J, g_th, g_q0, None

        parts = map_blocks(lambda *b: _value_and_grad(self.adjoint, self.spec, *b, wrt),
                           self._blocks(theta, q0, u), self.block_threads)
        J = float(sum(p[0] for p in parts))
        g_th = np.sum([np.asarray(p[1]) for p in parts], axis=0)
        g_q0 = np.concatenate([np.asarray(p[2]) for p in parts])
        g_u = (np.concatenate([np.asarray(p[3]) for p in parts]) if "u" in wrt
               else None)  # value_and_grad drops it
        return J, g_th, g_q0, g_u

    def with_adjoint(self, adjoint) -> TrajectoryCost:
        """The same cost with another adjoint strategy."""
        import copy

        c = copy.copy(self)
        c.adjoint = adjoint
        return c


class OutputErrorCost(TrajectoryCost):
    """The paper's identification cost J summed over an ensemble of experiments.

    t (K,) [s]; u (E, K, n_inputs) in ``model.input_names`` order; y (E, K, n_measured)
    in ``measured`` order; Q, R0 (n_measured × n_measured) and R̄ (p × p), 1-D diagonals
    accepted; ``theta_ref`` θ̄ (p,); ``y0`` (E, n_measured) defaults to y[:, 0].
    """

    def __init__(self, model, t, u, y, measured, *, Q=1.0, R0=0.0, Rbar=0.0,
                 theta_ref=None, y0=None, adjoint=None, substeps: int = 1):
        measured = list(measured)
        idx = tuple(model.state_index(measured))
        y_arr = np.asarray(y, dtype=float)
        if y_arr.shape[-1] != len(idx):
            raise DataError(f"`y` has {y_arr.shape[-1]} columns but `measured` names "
                            f"{len(idx)} states: {measured}")
        if y0 is None:
            y0 = y_arr[..., 0, :] if y_arr.ndim == 3 else y_arr[None, 0, :]
        self.measured = measured
        super().__init__(model, t, u, y_arr, Select(idx), idx, Q=Q, R0=R0, Rbar=Rbar,
                         theta_ref=theta_ref, y0=y0, adjoint=adjoint, substeps=substeps)
