"""Backends: where the shards of an ensemble cost live and run.

Protocol (what identification needs from a backend)::

    backend.build(model, sources, *, measured=None, scales=None, t=None, Q="auto",
                  weights=None, R0=0.0, Rbar=0.0, theta_ref=None, y0=None, adjoint=None,
                  substeps=1, savgol_window=11, rate=None) -> EnsembleCost
    backend.close();  with backend: ...

``sources``: a list of :class:`~shiftlab.data.Experiment`, a folder / glob / list of
shift files (read by the workers, each task its own shard's files), or :class:`Arrays`
(``build_arrays(model, t, u, y, measured, ...)``: prepared model inputs/outputs, e.g. an
IdentificationProblem's ``u``/``y`` with its input delays applied).  ``build`` is
memoized on its data arguments, so calling it again with another prior (``theta_ref``,
``Rbar``) reuses the shards already on the workers.

* :class:`LocalBackend` - in this process, one shard (the reference).
* :class:`DaskBackend` - ``DaskBackend("local:4")``, ``DaskBackend("tcp://host:8786")``,
  ``DaskBackend(client)``; shards are futures that stay in worker memory.
* :func:`make_backend` - what ``shiftlab identify --scheduler`` calls.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pickle
import re
from pathlib import Path

import numpy as np

from shiftlab.data.experiment import common_start
from shiftlab.distributed import shard as _shard
from shiftlab.distributed.cost import EnsembleCost, IncompleteReduction
from shiftlab.errors import ConfigError, DataError, suggest

# --- executors: hold the shards, run one function on every shard ----------------------


class LocalExecutor:
    """Shards as plain objects in this process."""

    recoveries = 0

    def __init__(self):
        self.raw, self.shards = [], []

    @property
    def n_workers(self) -> int:
        return 1

    def load(self, specs):
        self.raw = [_shard.load_raw(s) for s in specs]

    def skip_leading(self, specs, changed):
        """Drop the leading samples ``specs[i].skip`` of the loaded shards ``changed``."""
        for i in changed:
            self.raw[i] = _shard.skip_leading(self.raw[i], specs[i].skip)

    def raw_map(self, fn, *args):
        return [fn(r, *args) for r in self.raw]

    def make_shards(self, config, y0_blocks, savgol_window):
        self.shards = [_shard.make_shard(r, config, y, savgol_window)
                       for r, y in zip(self.raw, y0_blocks, strict=True)]
        self.raw = []  # the shard holds the truncated arrays

    def map(self, fn, theta, per_shard, star=False):
        return [fn(s, theta, *a) if star else fn(s, theta, a)
                for s, a in zip(self.shards, per_shard, strict=True)]

    def release(self):
        self.raw, self.shards = [], []


def _recoverable():
    import asyncio
    import concurrent.futures

    from distributed.client import FutureCancelledError
    from distributed.comm.core import CommClosedError
    from distributed.scheduler import KilledWorker

    return (KilledWorker, FutureCancelledError, CommClosedError, asyncio.CancelledError,
            concurrent.futures.CancelledError)


class DaskExecutor:
    """Shards as Dask futures (``pure=False``) that stay in worker memory.

    Each shard's lineage is load_raw(spec) -> make_shard(raw, config, y0): if a worker is
    lost, the scheduler recomputes the lost shards from their file lists (or arrays) on
    the remaining workers and reruns the iteration's tasks.  If that itself fails
    (KilledWorker, cancelled futures), the shards that are not in memory are resubmitted
    from their specs and the whole iteration is rerun, up to ``max_recoveries`` times.
    """

    def __init__(self, client, max_recoveries: int = 3, timeout: float | None = None):
        self.client = client
        self.max_recoveries = int(max_recoveries)
        self.timeout = timeout
        self.specs, self.raw, self.shards, self.recoveries = [], [], [], 0
        self._make_args = None

    @property
    def n_workers(self) -> int:
        return max(len(self.client.scheduler_info()["workers"]), 1)

    def _workers(self):
        return sorted(self.client.scheduler_info()["workers"])

    def _submit(self, fn, *args, worker=None):
        kw = {"workers": [worker], "allow_other_workers": True} if worker else {}
        return self.client.submit(fn, *args, pure=False, **kw)

    def load(self, specs):
        import warnings

        self.specs = list(specs)
        ws = self._workers()
        with warnings.catch_warnings():  # in-memory shards travel in the graph, on purpose:
            warnings.filterwarnings("ignore", message=".*[Ll]arge graph")  # recomputable
            self.raw = [self._submit(_shard.load_raw, s,
                                     worker=ws[i % len(ws)] if ws else None)
                        for i, s in enumerate(self.specs)]

    def skip_leading(self, specs, changed):
        """Drop the leading samples ``specs[i].skip`` of the loaded shards ``changed`` on
        their workers (no file is read again); a shard rebuilt after a lost worker reads
        its files with the skip of its spec."""
        self.specs = list(specs)
        for i in changed:
            self.raw[i] = self._submit(_shard.skip_leading, self.raw[i], self.specs[i].skip)

    def raw_map(self, fn, *args):
        return self._gather([self._submit(fn, r, *args) for r in self.raw])

    def make_shards(self, config, y0_blocks, savgol_window):
        self._make_args = (config, list(y0_blocks), savgol_window)
        self.shards = [self._submit(_shard.make_shard, r, config, y, savgol_window)
                       for r, y in zip(self.raw, y0_blocks, strict=True)]
        self._gather([self._submit(_ping, s) for s in self.shards])  # build errors now

    def _rebuild(self, i):
        config, y0s, sg = self._make_args
        self.raw[i] = self._submit(_shard.load_raw, self.specs[i])
        self.shards[i] = self._submit(_shard.make_shard, self.raw[i], config, y0s[i], sg)

    def _gather(self, futs):
        from distributed import wait

        if self.timeout is not None:
            done = wait(futs, timeout=self.timeout)
            if done.not_done:
                raise IncompleteReduction(
                    f"{len(done.not_done)} of {len(futs)} shard tasks did not finish in "
                    f"{self.timeout} s; not summing a partial ensemble")
        return self.client.gather(futs)

    def map(self, fn, theta, per_shard, star=False):
        rec = _recoverable()
        last = None
        for _ in range(self.max_recoveries + 1):
            futs = [self._submit(fn, s, theta, *a) if star else self._submit(fn, s, theta, a)
                    for s, a in zip(self.shards, per_shard, strict=True)]
            try:
                return self._gather(futs)
            except rec as e:
                last = e
                self.recoveries += 1
                for f in futs:
                    f.cancel()
                for i, s in enumerate(self.shards):
                    if s.status != "finished" or futs[i].status in ("error", "cancelled"):
                        self._rebuild(i)
        raise IncompleteReduction(f"iteration failed after {self.max_recoveries} recoveries "
                                  f"from lost workers ({type(last).__name__}: {last})")

    def release(self):
        for f in self.raw + self.shards:
            f.release()
        self.raw, self.shards = [], []


def _ping(shard):
    return shard.n


# --- building an ensemble cost ----------------------------------------------------------


def _measured_default(model):
    from shiftlab.data.experiment import SIGNAL_SOURCES

    return [s for s in model.state_names if s in SIGNAL_SOURCES]


class Arrays:
    """Prepared arrays as a source: t (K,), u (E, K, n_in), y (E, K, m), shift names."""

    def __init__(self, t, u, y, names=None):
        self.t = np.asarray(t, float)
        self.u, self.y = np.asarray(u, float), np.asarray(y, float)
        E = self.u.shape[0]
        self.names = list(names) if names is not None else [f"shift_{i}" for i in range(E)]
        if self.y.shape[0] != E or len(self.names) != E:
            raise DataError(f"`u` has {E} shifts but `y` {self.y.shape[0]} and names "
                            f"{len(self.names)}")

    def __len__(self):
        return len(self.names)


def _resolve_sources(sources):
    """('paths', [Path]), ('experiments', [Experiment]) or ('arrays', Arrays)."""
    from shiftlab.data import Experiment

    if isinstance(sources, Arrays):
        return "arrays", sources

    if isinstance(sources, str | os.PathLike):
        sources = [sources]
    sources = list(sources)
    if not sources:
        raise DataError("no experiments given; pass at least one training shift")
    if all(isinstance(s, Experiment) for s in sources):
        return "experiments", sources
    if any(isinstance(s, Experiment) for s in sources):
        raise DataError("`sources` mixes Experiments and file paths; pass one kind")
    from shiftlab.data.io import expand_paths
    from shiftlab.data.load import SUFFIXES

    paths = expand_paths(sources, SUFFIXES)
    missing = [p for p in paths if not p.exists()]
    if missing:
        raise DataError(f"{missing[0]}: no such shift file")
    return "paths", [str(p.resolve()) for p in paths]


def _partition(E: int, n_shards: int):
    """Contiguous blocks with at most two sizes (each size compiles once per worker)."""
    n_shards = max(1, min(int(n_shards), E))
    b, r = divmod(E, n_shards)
    sizes = [b + 1] * r + [b] * (n_shards - r)
    o = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    return [(int(o[i]), int(o[i + 1])) for i in range(n_shards)]


def auto_Q(var, E: int, T: float, measured, weights=None) -> np.ndarray:
    """IdentificationProblem's Q="auto": diag(w_c / var_c / (E·T)), var floored."""
    var = np.maximum(np.asarray(var, float), 1e-12 + 1e-6 * np.max(var))
    wts = np.ones(len(measured))
    for k, v in (weights or {}).items():
        if k not in measured:
            raise ConfigError(f"weight for unknown channel `{k}`{suggest(k, measured)}; "
                              f"measured: {', '.join(measured)}")
        wts[list(measured).index(k)] = float(v)
    return np.diag(wts / var / (E * T))


def build_cost(executor, model, sources, *, measured=None, scales=None, t=None, Q="auto",
               weights=None, R0=0.0, Rbar=0.0, theta_ref=None, y0=None, adjoint=None,
               substeps: int = 1, savgol_window: int = 11, rate=None,
               check_plausibility: bool = True, channel_map=None,
               n_shards: int = 1) -> EnsembleCost:
    """Load the shards into ``executor``, agree on grid and weights, build their costs.

    ``rate``, ``check_plausibility`` and ``channel_map`` (a ChannelMap or its dict) read
    the files as :func:`shiftlab.data.load_shift_file` does (the keywords of
    :meth:`shiftlab.config.DataOptions.loader_args`)."""
    from shiftlab.data import Scales
    from shiftlab.data.load import _as_map

    cmap = _as_map(channel_map)
    cmap = None if cmap is None else cmap.to_dict()

    scales = scales or Scales()
    measured = list(_measured_default(model) if measured is None else measured)
    model.state_index(measured)
    kind, items = _resolve_sources(sources)
    E = len(items)
    blocks = _partition(E, n_shards)
    ins, meas = tuple(model.input_names), tuple(measured)
    specs = []
    for i, (a, b) in enumerate(blocks):
        if kind == "paths":
            specs.append(_shard.ShardSpec(i, ins, meas, scales, paths=tuple(items[a:b]),
                                          rate=rate, check_plausibility=check_plausibility,
                                          channel_map=cmap))
        elif kind == "arrays":
            arr = (items.names[a:b], [items.t] * (b - a), list(items.u[a:b]),
                   list(items.y[a:b]))
            specs.append(_shard.ShardSpec(i, ins, meas, scales, arrays=arr))
        else:
            arr = _shard.experiment_arrays(items[a:b], ins, meas, scales)
            specs.append(_shard.ShardSpec(i, ins, meas, scales, arrays=arr))
    executor.load(specs)
    # grid: one common grid (the caller's t, else the first shift's) for every shift
    infos = executor.raw_map(_shard.raw_info)
    names = [n for inf in infos for n in inf["names"]]
    if t is None:  # files or Experiments: one axis of time since each shift's command
        dt = float(np.median(np.diff(infos[0]["t0"])))
        first = common_start(names, [s for inf in infos for s in inf["starts"]], dt)
        if any(first):  # a shift a sample early: its shard drops that sample
            changed = [i for i, (a, b) in enumerate(blocks) if any(first[a:b])]
            specs = [dataclasses.replace(s, skip=tuple(first[a:b]))
                     for s, (a, b) in zip(specs, blocks, strict=True)]
            executor.skip_leading(specs, changed)
            infos = executor.raw_map(_shard.raw_info)
    for inf in infos:
        if inf["bad_grid"]:
            raise DataError(f"{inf['bad_grid'][0]}: its sample times differ from "
                            f"{inf['names'][0]}'s; all shifts must share one grid - "
                            "resample them to one rate (e.g. `rate=100`)")
    Kmin = min(k for inf in infos for k in inf["K"])
    if t is None:
        t = np.asarray(infos[0]["t0"][:Kmin], float)
    t = np.asarray(t, float)
    K = t.size
    if K < 8:
        raise DataError(f"shifts have only {K} samples in common; need at least 8")
    if Kmin < K:
        raise DataError(f"a shift has only {Kmin} samples; the grid has {K}")
    for inf in infos:
        if not np.allclose(np.diff(t), np.diff(inf["t0"][:K]), rtol=1e-6, atol=1e-9):
            raise DataError(f"{inf['names'][0]}: its sample times differ from the common "
                            "grid; resample every shift to one rate (e.g. `rate=100`)")
    stats = executor.raw_map(_shard.raw_stats, K, int(savgol_window))
    counts = [s["n"] for s in stats]
    if sum(counts) != E or [s["index"] for s in stats] != list(range(len(specs))):
        raise IncompleteReduction(f"shards hold {sum(counts)} experiments, expected {E}")
    y0_all = np.concatenate([s["y0"] for s in stats]) if y0 is None else \
        np.broadcast_to(np.asarray(y0, float), (E, len(measured))).copy()
    if isinstance(Q, str):
        if Q != "auto":
            raise ConfigError(f"`Q` must be 'auto' or numbers, got {Q!r}")
        var = np.sum([s["var_sum"] for s in stats], axis=0) / E
        Q = auto_Q(var, E, float(t[-1] - t[0]), measured, weights)
    config = _shard.ShardConfig(model, t, meas, Q, R0, adjoint, int(substeps))
    executor.make_shards(config, [y0_all[a:b] for a, b in blocks], int(savgol_window))
    return EnsembleCost(executor, model, t, measured, names, counts, Q=Q, R0=R0, y0=y0_all,
                        u_first=np.concatenate([s["u_first"] for s in stats]),
                        theta_ref=theta_ref, Rbar=Rbar)


class _Memo:
    """Reuse shards when build() is called again with the same data (another prior)."""

    def __init__(self):
        self._m = {}

    def key(self, model, sources, kw):
        data = {k: v for k, v in kw.items() if k not in ("Rbar", "theta_ref")}
        if isinstance(sources, Arrays):  # the caller's arrays (held by the memo entry)
            src = ("arrays", id(sources.u), id(sources.y), sources.u.shape, sources.y.shape)
            return hashlib.sha1(pickle.dumps((model, src, sorted(data.items(), key=str)),
                                             protocol=4)).hexdigest()
        src = tuple(str(s) for s in sources) if isinstance(sources, list | tuple) and all(
            isinstance(s, str | os.PathLike) for s in sources) else (
            str(sources) if isinstance(sources, str | os.PathLike) else ("id", id(sources)))
        h = hashlib.sha1(pickle.dumps((model, src, sorted(data.items(), key=str)),
                                      protocol=4)).hexdigest()
        return h

    def get(self, key):
        hit = self._m.get(key)
        return None if hit is None else hit[1]

    def put(self, key, sources, cost):
        self._m[key] = (sources, cost)  # hold `sources`: its id() stays unique

    def clear(self):
        for _, c in self._m.values():
            c.close()
        self._m.clear()


def _build_memo(backend, executor_factory, n_shards, model, sources, kw):
    try:
        key = backend._memo.key(model, sources, kw)
    except Exception:  # noqa: BLE001 - unpicklable argument: no memo, still correct
        key = None
    core = backend._memo.get(key) if key else None
    if core is None:
        core = build_cost(executor_factory(), model, sources, n_shards=n_shards(
            sources), **{k: v for k, v in kw.items() if k not in ("Rbar", "theta_ref")})
        if key:
            backend._memo.put(key, sources, core)
    return core.with_prior(theta_ref=kw.get("theta_ref"), Rbar=kw.get("Rbar", 0.0))


class LocalBackend:
    """Everything in this process: one shard, the reference the others must match."""

    name = "local"

    def __init__(self):
        self._memo = _Memo()

    def build(self, model, sources, **kw) -> EnsembleCost:
        return _build_memo(self, LocalExecutor, lambda s: 1, model, sources, kw)

    def build_arrays(self, model, t, u, y, measured, names=None, **kw) -> EnsembleCost:
        """From prepared arrays (what IdentificationProblem holds: delays applied...)."""
        return self.build(model, Arrays(t, u, y, names), measured=measured, t=t, **kw)

    def close(self):
        self._memo.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        return "LocalBackend()"


class DaskBackend:
    """Shards on a Dask cluster; the optimizer and the reduction on this client.

    scheduler: "local:N" (a LocalCluster of N worker processes, one thread each), a
    scheduler address ("tcp://host:8786"), a scheduler file (``*.json``), or a
    ``distributed.Client``.  shards_per_worker: shards per worker at build time (more
    shards = finer rebalancing after a lost worker); max_shard_size bounds a task's
    memory.  jax_cache_dir: JAX persistent compilation cache shared by the local
    workers ("auto": this process's, else the private ``~/.cache/shiftlab/jax`` of
    :func:`shiftlab.cache.private_cache_dir`; None: off) - each worker otherwise
    compiles the cost itself.  timeout: seconds an iteration may take before it is
    declared failed (None: no limit).
    """

    name = "dask"

    def __init__(self, scheduler=None, *, shards_per_worker: int = 2,
                 max_shard_size: int = 20000, max_recoveries: int = 3,
                 timeout: float | None = None, jax_cache_dir="auto",
                 connect_timeout: float = 10.0):
        from distributed import Client

        self._client, self._cluster, self._owns = None, None, False
        self.n_local = None
        self.address = None
        self.scheduler_file = None
        if isinstance(scheduler, Client):
            self._client = scheduler
        elif scheduler is None:
            self.n_local = os.cpu_count() or 1
        else:
            kind, val = parse_scheduler(scheduler)
            if kind == "local":
                self.n_local = val
            elif kind == "file":
                self.scheduler_file = val
            else:
                self.address = val
        self.shards_per_worker = int(shards_per_worker)
        self.max_shard_size = int(max_shard_size)
        self.max_recoveries = int(max_recoveries)
        self.timeout = timeout
        self.connect_timeout = float(connect_timeout)
        if jax_cache_dir == "auto":  # this process's cache, else the private default
            from shiftlab._jax import jax
            from shiftlab.cache import private_cache_dir

            jax_cache_dir = jax.config.jax_compilation_cache_dir or private_cache_dir("jax")
        self.jax_cache_dir = jax_cache_dir
        self._memo = _Memo()

    # --- the cluster ------------------------------------------------------------------
    def worker_env(self) -> dict:
        """Environment of local worker processes: one XLA thread, shared JAX cache."""
        env = {"OMP_NUM_THREADS": "1", "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + (
            " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")).strip()}
        if self.jax_cache_dir:
            env["JAX_COMPILATION_CACHE_DIR"] = str(self.jax_cache_dir)
            env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
        return env

    @property
    def client(self):
        if self._client is None:
            import logging

            from distributed import Client, LocalCluster

            if self.n_local is not None:
                self._cluster = LocalCluster(
                    n_workers=self.n_local, threads_per_worker=1, processes=True,
                    dashboard_address=None, silence_logs=logging.ERROR,
                    env=self.worker_env())
                self._client = Client(self._cluster)
            else:
                target = self.address or self.scheduler_file
                try:
                    if self.scheduler_file:
                        self._client = Client(scheduler_file=self.scheduler_file,
                                              timeout=self.connect_timeout)
                    else:
                        self._client = Client(self.address, timeout=self.connect_timeout)
                except (OSError, TimeoutError) as e:
                    raise ConfigError(
                        f"cannot reach the Dask scheduler at {target} within "
                        f"{self.connect_timeout:g} s ({type(e).__name__}); start one "
                        "(`dask scheduler`, dask-jobqueue, dask-kubernetes) or use "
                        "--scheduler local:N") from None
            self._owns = True
        return self._client

    @property
    def cluster(self):
        """The LocalCluster this backend started (None for a remote scheduler)."""
        self.client  # noqa: B018
        return self._cluster

    def build(self, model, sources, **kw) -> EnsembleCost:
        def factory():
            return DaskExecutor(self.client, self.max_recoveries, self.timeout)

        def n_shards(sources):
            nw = max(len(self.client.scheduler_info()["workers"]), 1)
            E = len(sources)
            return max(self.shards_per_worker * nw, -(-E // self.max_shard_size))

        if not isinstance(sources, list | tuple | Arrays):  # a folder or glob: its files
            sources = _resolve_sources(sources)[1]
        return _build_memo(self, factory, n_shards, model, sources, kw)

    def build_arrays(self, model, t, u, y, measured, names=None, **kw) -> EnsembleCost:
        """From prepared arrays (what IdentificationProblem holds: delays applied...);
        the shards travel in the task graph (recomputable after a lost worker)."""
        return self.build(model, Arrays(t, u, y, names), measured=measured, t=t, **kw)

    def close(self):
        self._memo.clear()
        if self._owns and self._client is not None:
            self._client.close()
            if self._cluster is not None:
                self._cluster.close()
        self._client = self._cluster = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        what = (f"local:{self.n_local}" if self.n_local is not None else
                self.address or self.scheduler_file or "client")
        return f"DaskBackend({what!r})"


# --- the CLI's --scheduler ---------------------------------------------------------------

_ADDR = re.compile(r"^(?:(tcp|tls|ucx|ws|wss|inproc)://)?([A-Za-z0-9_.\-]+|\[[0-9A-Fa-f:]+\])"
                   r":(\d{1,5})$")


def parse_scheduler(value: str):
    """("local", N) | ("address", "tcp://host:port") | ("file", path); ConfigError else."""
    if not isinstance(value, str):
        raise ConfigError(f"--scheduler must be text (ADDRESS or local:N), got {value!r}")
    s = value.strip()
    hint = ("use local:N (N worker processes on this machine, e.g. local:4), a scheduler "
            "address such as tcp://10.0.0.5:8786, or a scheduler file *.json")
    if not s:
        raise ConfigError(f"--scheduler is empty; {hint}")
    if s.lower() == "local" or s.lower().startswith("local:"):
        n = s.split(":", 1)[1].strip() if ":" in s else ""
        if not n.isdigit() or int(n) < 1:
            raise ConfigError(f"--scheduler {value!r}: the worker count must be a positive "
                              f"integer, e.g. local:4")
        if int(n) > 1024:
            raise ConfigError(f"--scheduler {value!r}: {n} local workers is more than this "
                              "machine can hold; use a cluster scheduler address")
        return "local", int(n)
    if s.endswith(".json"):
        if not Path(s).is_file():
            raise ConfigError(f"--scheduler {value!r}: scheduler file not found")
        return "file", s
    m = _ADDR.match(s)
    if not m:
        raise ConfigError(f"--scheduler {value!r} is neither local:N nor HOST:PORT; {hint}")
    port = int(m.group(3))
    if not 1 <= port <= 65535:
        raise ConfigError(f"--scheduler {value!r}: port {port} is outside 1-65535")
    return "address", s if m.group(1) else f"tcp://{s}"


def make_backend(scheduler: str | None = None, **kw):
    """The backend for ``shiftlab identify --scheduler``: None -> LocalBackend (no Dask),
    "local:N" -> DaskBackend on a new LocalCluster, ADDRESS -> DaskBackend on that
    scheduler.  Malformed values raise ConfigError at once; the connection is made at
    the first build (unreachable scheduler -> ConfigError then)."""
    if scheduler is None:
        return LocalBackend()
    parse_scheduler(scheduler)
    return DaskBackend(scheduler, **kw)
