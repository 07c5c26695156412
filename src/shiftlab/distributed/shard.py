"""Worker side: one shard of shifts, loaded once and kept as a ready-to-use cost.

Each function here is a task.  A shard's lifecycle on a worker is

    raw = load_raw(spec)                 # reads the shard's files (or takes arrays)
    info = raw_info(raw)                 # names, sample counts, grid (small, to client)
    stats = raw_stats(raw, K, window)    # channel variances, y0, first samples (small)
    shard = make_shard(raw, config)      # OutputErrorCost of the shard, *no prior*
    shard_value_and_grad(shard, θ, q0)   # every iteration: partial (J, ∇θ, ∇q0)

Every result carries the shard index and its experiment count, so the client can prove
that the reduction saw every experiment exactly once.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np

from shiftlab import _jax  # noqa: F401  (float64 in JAX on the worker)
from shiftlab.errors import DataError

#: test hook: a callable run at the start of every iteration task on this worker
#: (tests install ``os._exit`` here with ``client.run`` to kill a worker mid-iteration)
_fault = None


@dataclass
class ShardSpec:
    """What a worker needs to (re)build shard ``index``: file paths or in-memory arrays."""

    index: int
    input_names: tuple
    measured: tuple
    scales: object
    paths: tuple = ()
    rate: float | None = None
    check_plausibility: bool = True
    channel_map: dict | None = None  # ChannelMap.to_dict(): vendor names and units
    arrays: tuple | None = None  # (names, times, u list, y list) for in-memory sources
    skip: tuple = ()  # leading samples each shift drops (the common start; empty: none)

    @property
    def size(self) -> int:
        return len(self.paths) if self.arrays is None else len(self.arrays[0])


@dataclass
class RawShard:
    index: int
    names: list
    times: list  # per experiment (K_e,)
    u: list  # per experiment (K_e, n_in), normalized model inputs
    y: list  # per experiment (K_e, m), normalized measured states


def experiment_arrays(exps, input_names, measured, scales):
    """(names, times, u, y) of Experiments (the client uses it for in-memory sources)."""
    names, times, us, ys = [], [], [], []
    for e in exps:
        names.append(e.name)
        times.append(np.asarray(e.time_from_command, float))
        us.append(e.signals(list(input_names), scales))
        ys.append(e.signals(list(measured), scales))
    return names, times, us, ys


def load_raw(spec: ShardSpec) -> RawShard:
    """Read the shard's files (on the worker) or unpack its arrays."""
    if spec.arrays is not None:
        names, times, us, ys = spec.arrays
    else:
        from shiftlab.data.load import load_shift_file

        exps = [load_shift_file(p, spec.channel_map, spec.rate, spec.check_plausibility)
                for p in spec.paths]
        names, times, us, ys = experiment_arrays(exps, spec.input_names, spec.measured,
                                                 spec.scales)
    return skip_leading(RawShard(spec.index, list(names), list(times), list(us), list(ys)),
                        spec.skip)


def skip_leading(raw: RawShard, skip) -> RawShard:
    """``raw`` with ``skip[i]`` leading samples dropped from its shift i (the common
    start on the time-since-command axis)."""
    out = RawShard(raw.index, list(raw.names), list(raw.times), list(raw.u), list(raw.y))
    for i, n in enumerate(skip):
        out.times[i], out.u[i], out.y[i] = out.times[i][n:], out.u[i][n:], out.y[i][n:]
    return out


def raw_info(raw: RawShard) -> dict:
    """Names, sample counts, first times since the command and the grid check of the
    shard (against its first shift)."""
    Ks = [t.size for t in raw.times]
    K = min(Ks)
    t0 = raw.times[0]
    bad = [n for n, t in zip(raw.names, raw.times, strict=True)
           if not np.allclose(np.diff(t0[:K]), np.diff(t[:K]), rtol=1e-6, atol=1e-9)]
    return {"index": raw.index, "names": raw.names, "K": Ks, "t0": t0, "bad_grid": bad,
            "starts": [float(t[0]) for t in raw.times]}


def raw_stats(raw: RawShard, K: int, savgol_window: int) -> dict:
    """Per-shard sums for the auto weights, the smoothed first samples and first inputs."""
    from shiftlab.identify.problem import smooth

    y = np.stack([a[:K] for a in raw.y])  # (E, K, m)
    u = np.stack([a[:K] for a in raw.u])
    for name, a in (("inputs", u), ("measurements", y)):
        if not np.all(np.isfinite(a)):
            e, k, _ = np.argwhere(~np.isfinite(a))[0]
            raise DataError(f"{raw.names[e]}: {name} not finite at sample {k}; clean or "
                            "drop those samples")
    ys = np.swapaxes(smooth(np.swapaxes(y, 0, 1), savgol_window), 0, 1)
    return {"index": raw.index, "n": y.shape[0], "var_sum": np.var(y, axis=1).sum(axis=0),
            "y0": ys[:, 0, :], "u_first": u[:, 0, :]}


@dataclass
class ShardConfig:
    """Everything of the cost that is the same on every shard (prior excluded)."""

    model: object
    t: np.ndarray
    measured: tuple
    Q: object = 1.0
    R0: object = 0.0
    adjoint: object = None
    substeps: int = 1


@dataclass
class Shard:
    """A shard's OutputErrorCost without the prior term (Rbar = 0), kept on a worker.

    Pickles as its arrays (the jitted cost is rebuilt on arrival), so the scheduler can
    move or replicate it cheaply.
    """

    index: int
    names: list
    config: ShardConfig
    u: np.ndarray
    y: np.ndarray
    y0: np.ndarray
    _cost: object = field(default=None, repr=False)

    @property
    def n(self) -> int:
        return int(self.u.shape[0])

    @property
    def cost(self):
        if self._cost is None:
            from shiftlab.adjoint import OutputErrorCost

            c = self.config
            self._cost = OutputErrorCost(c.model, c.t, self.u, self.y, list(c.measured),
                                         Q=c.Q, R0=c.R0, Rbar=0.0, theta_ref=None,
                                         y0=self.y0, adjoint=c.adjoint, substeps=c.substeps)
            if _on_dask_worker():  # the cluster runs the shards side by side already
                self._cost.block_threads = 1
        return self._cost

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_cost"] = None
        return d


def _on_dask_worker() -> bool:
    """True in a Dask worker (its shards' blocks run in turn: the cluster's workers are
    the parallelism); False in-process (one local shard keeps its block threads)."""
    import sys

    dask = sys.modules.get("distributed")  # (a Dask worker has imported it)
    if dask is None:
        return False
    try:
        dask.get_worker()
    except ValueError:
        return False
    return True


def make_shard(raw: RawShard, config: ShardConfig, y0=None, savgol_window: int = 11) -> Shard:
    """The ready-to-use shard: data truncated to the common grid, y0 smoothed here."""
    K = config.t.size
    st = raw_stats(raw, K, savgol_window) if y0 is None else None
    y0 = st["y0"] if y0 is None else np.asarray(y0, float)
    sh = Shard(raw.index, raw.names, config, np.stack([a[:K] for a in raw.u]),
               np.stack([a[:K] for a in raw.y]), y0)
    sh.cost  # noqa: B018  (build now: errors surface at build time, not mid-fit)
    return sh


@dataclass
class ShardResult:
    index: int
    n: int
    J: float
    g_theta: np.ndarray | None
    g_q0: np.ndarray | None
    compute_s: float
    worker: int = 0  # process id: shards on one worker run one after another


def shard_value_and_grad(shard: Shard, theta, q0) -> ShardResult:
    """Partial (J, ∇θJ, ∇q0J) of the shard's experiments (no prior)."""
    if _fault is not None:
        _fault()
    t0 = time.perf_counter()
    J, gt, gq = shard.cost.value_and_grad(np.asarray(theta, float), np.asarray(q0, float))
    return ShardResult(shard.index, shard.n, float(J), np.asarray(gt), np.asarray(gq),
                       time.perf_counter() - t0, os.getpid())


def shard_value(shard: Shard, theta, q0) -> ShardResult:
    """Partial J (one forward simulation)."""
    if _fault is not None:
        _fault()
    t0 = time.perf_counter()
    J = shard.cost.value(np.asarray(theta, float), np.asarray(q0, float))
    return ShardResult(shard.index, shard.n, float(J), None, None, time.perf_counter() - t0,
                       os.getpid())


def shard_initial_states(shard: Shard, theta, meas_idx, unmeas_idx, u_first=None):
    """q0 of the shard's shifts by the first-sample rule (identify.problem)."""
    from shiftlab.identify.problem import first_sample_states

    u_first = shard.u[:, 0, :] if u_first is None else u_first
    return shard.index, first_sample_states(shard.config.model, theta, shard.y0, u_first,
                                            list(meas_idx), list(unmeas_idx))


def set_fault(fn) -> None:
    """Install (or clear with None) the iteration fault hook on this process."""
    global _fault
    _fault = fn
