"""Client side: the ensemble cost J(θ, q0) = Σ_shards J_s + prior, with its gradient.

:class:`EnsembleCost` has the :class:`~shiftlab.adjoint.OutputErrorCost` interface that
identification uses (``value``, ``value_and_grad``, ``n_experiments``, ``data``), so
``identify.Variables`` and every optimizer run on it unchanged.  The shards live in an
executor (in-process for :class:`~shiftlab.distributed.LocalBackend`, Dask futures for
:class:`~shiftlab.distributed.DaskBackend`); this class only splits q0, reduces the
partial results and adds the prior ½(θ−θ̄)ᵀR̄(θ−θ̄) once.
"""

from __future__ import annotations

import copy
import time
from types import SimpleNamespace

import numpy as np

from shiftlab.adjoint.terms import as_weight, trapezoid_weights
from shiftlab.distributed import shard as _shard
from shiftlab.errors import DataError, ShiftlabError


class IncompleteReduction(ShiftlabError, RuntimeError):
    """A reduction did not see every shard's experiments exactly once (never summed)."""


class EnsembleCost:
    """Σ over shards of the output-error cost, plus the prior term counted once.

    Attributes: ``names`` (experiment order = row order of q0), ``counts`` (experiments
    per shard), ``t``, ``measured``, ``data`` (w, Q, R0, Rbar, theta_ref, y0 as in
    OutputErrorCost.data, NumPy), ``last_timing`` of the latest evaluation (wall; worker
    compute sum, slowest shard, critical path = the busiest worker's shards in sequence;
    overhead = wall − critical path), ``recoveries`` (iterations redone after a lost
    worker).
    """

    def __init__(self, executor, model, t, measured, names, counts, *, Q, R0, y0,
                 u_first, theta_ref=None, Rbar=0.0):
        self._ex = executor
        self.model = model
        self.t = np.asarray(t, float)
        self.measured = list(measured)
        self.names = list(names)
        self.counts = [int(c) for c in counts]
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)]).astype(int)
        p = model.n_params
        theta_ref = np.zeros(p) if theta_ref is None else np.asarray(theta_ref, float)
        if theta_ref.shape != (p,):
            raise DataError(f"`theta_ref` must have {p} values, got {theta_ref.shape}")
        m = len(self.measured)
        self.data = SimpleNamespace(
            w=trapezoid_weights(self.t), h=np.diff(self.t), Q=as_weight(Q, m, "Q"),
            R0=as_weight(R0, m, "R0"), Rbar=as_weight(Rbar, p, "Rbar"),
            theta_ref=theta_ref, y0=np.asarray(y0, float))
        self.u_first = np.asarray(u_first, float)
        self.last_timing: dict = {}

    # --- the OutputErrorCost interface ------------------------------------------------
    @property
    def n_experiments(self) -> int:
        return int(self.offsets[-1])

    @property
    def n_shards(self) -> int:
        return len(self.counts)

    @property
    def recoveries(self) -> int:
        return int(getattr(self._ex, "recoveries", 0))

    def with_prior(self, theta_ref=None, Rbar=None) -> EnsembleCost:
        """The same shards with another prior (cheap: nothing is sent to the workers)."""
        c = copy.copy(self)
        c.data = SimpleNamespace(**vars(self.data))
        p = self.model.n_params
        if theta_ref is not None:
            c.data.theta_ref = np.asarray(theta_ref, float).reshape(p)
        if Rbar is not None:
            c.data.Rbar = as_weight(Rbar, p, "Rbar")
        return c

    def prior(self, theta):
        """(½ rᵀR̄r, R̄ᵀ-symmetrized gradient) with r = θ − θ̄."""
        r = np.asarray(theta, float) - self.data.theta_ref
        R = self.data.Rbar
        return 0.5 * float(r @ R @ r), 0.5 * (R @ r + R.T @ r)

    def value(self, theta, q0) -> float:
        """J (``inf`` when any shift's simulation leaves the valid region)."""
        theta, blocks = self._split(theta, q0)
        res = self._run(_shard.shard_value, theta, blocks)
        J = sum(r.J for r in res) + self.prior(theta)[0]
        return float(J) if np.isfinite(J) else float("inf")

    def value_and_grad(self, theta, q0):
        """(J, DJ/Dθ (p,), DJ/Dq0 (E, n)) — partial adjoints reduced over all shards."""
        theta, blocks = self._split(theta, q0)
        res = self._run(_shard.shard_value_and_grad, theta, blocks)
        Jp, gp = self.prior(theta)
        J = sum(r.J for r in res) + Jp
        g_th = np.sum([r.g_theta for r in res], axis=0) + gp
        g_q0 = np.concatenate([r.g_q0 for r in res], axis=0)
        return (float(J) if np.isfinite(J) else float("inf")), g_th, g_q0

    def initial_states(self, theta) -> np.ndarray:
        """q0 (E, n) by identify's first-sample rule, computed shard by shard."""
        model = self.model
        meas = model.state_index(self.measured)
        unmeas = [i for i in range(model.n_states) if i not in meas]
        out = self._ex.map(_shard.shard_initial_states, np.asarray(theta, float),
                           [(meas, unmeas)] * self.n_shards, star=True)
        out = sorted(out, key=lambda r: r[0])
        return np.concatenate([q for _, q in out], axis=0)

    def close(self) -> None:
        """Release the shards (worker memory); the backend's cluster stays up."""
        self._ex.release()

    # --- internals ----------------------------------------------------------------------
    def _split(self, theta, q0):
        theta = np.asarray(theta, float)
        p, n, E = self.model.n_params, self.model.n_states, self.n_experiments
        if theta.shape != (p,):
            raise DataError(f"`theta` must have {p} values, got shape {theta.shape}")
        q0 = np.asarray(q0, float)
        if q0.ndim == 1:
            q0 = np.broadcast_to(q0, (E, q0.size))
        if q0.shape != (E, n):
            raise DataError(f"`q0` must have shape (E={E}, n={n}), got {q0.shape}")
        o = self.offsets
        return theta, [np.ascontiguousarray(q0[o[i]:o[i + 1]]) for i in range(self.n_shards)]

    def _run(self, fn, theta, blocks):
        t0 = time.perf_counter()
        res = self._ex.map(fn, theta, blocks)
        wall = time.perf_counter() - t0
        self._check(res, fn is _shard.shard_value_and_grad)
        cs = [r.compute_s for r in res]
        per_worker: dict = {}
        for r in res:
            per_worker[r.worker] = per_worker.get(r.worker, 0.0) + r.compute_s
        crit = max(per_worker.values())
        self.last_timing = {"wall_s": wall, "compute_sum_s": float(sum(cs)),
                            "compute_max_s": float(max(cs)), "compute_critical_s": crit,
                            "overhead_s": max(wall - crit, 0.0), "shards": len(res),
                            "workers": len(per_worker), "recoveries": self.recoveries}
        return res

    def _check(self, res, grads: bool):
        """Every shard exactly once, with its full experiment count: else raise."""
        if len(res) != self.n_shards:
            raise IncompleteReduction(f"got {len(res)} shard results, expected "
                                      f"{self.n_shards}; not summing a partial ensemble")
        n = self.model.n_states
        for i, r in enumerate(res):
            if r.index != i or r.n != self.counts[i]:
                raise IncompleteReduction(
                    f"shard {i}: result is for shard {r.index} with {r.n} experiments, "
                    f"expected {self.counts[i]}; not summing a partial ensemble")
            if grads and (r.g_q0 is None or r.g_q0.shape != (self.counts[i], n)):
                raise IncompleteReduction(f"shard {i}: q0 gradient has the wrong shape")
        total = sum(r.n for r in res)
        if total != self.n_experiments:
            raise IncompleteReduction(f"reduced {total} experiments, expected "
                                      f"{self.n_experiments}")
