"""Distributed ensemble cost (issue 8): Dask shards vs the single-process cost.

A LocalCluster with 2 worker processes (1 thread each) reads Parquet shift files of the
truth plant; its gradient must equal the single-process OutputErrorCost to 1e-12
relative, an identification on it must reach the same θ, and a worker killed while an
iteration is in flight must not change the result.
"""

from __future__ import annotations

import functools
import os

import numpy as np
import pytest

import shiftlab  # noqa: F401
from shiftlab.data import read_experiments, write_experiment
from shiftlab.distributed import (
    DaskBackend,
    IncompleteReduction,
    LocalBackend,
    LocalExecutor,
    make_backend,
    parse_scheduler,
)
from shiftlab.distributed import shard as _shard
from shiftlab.errors import ConfigError, DataError
from shiftlab.identify import IdentificationProblem
from shiftlab.models import TorqueConverter

E = 8  # 4 shards of 2 on 2 workers: one shape, one compile per worker


def rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@pytest.fixture(scope="module")
def shift_dir(tmp_path_factory):
    from shiftlab.plant import ensemble

    d = tmp_path_factory.mktemp("fleet")
    for e in ensemble(E, seed=3, rate=100):
        write_experiment(e, d / f"{e.name}.parquet")
    return d


@pytest.fixture(scope="module")
def problem(shift_dir):
    """The plain problem (no per-shift gains, no delays): the files hold all it needs."""
    return IdentificationProblem(TorqueConverter(), read_experiments(shift_dir), Rbar=1e-2,
                                 nuisance=None)


@pytest.fixture(scope="module")
def point(problem):
    th = problem.model.nominal_theta() * 1.03
    return th, problem.initial_states(th)


@pytest.fixture(scope="module")
def reference(problem, point):
    cost = problem.cost(theta_ref=problem.model.nominal_theta())
    return cost, cost.value_and_grad(*point)


@pytest.fixture(scope="module")
def backend():
    with DaskBackend("local:2") as b:
        yield b


def build_like(backend, problem, sources):
    """The distributed cost with exactly the problem's weights and prior."""
    return backend.build(problem.model, sources, measured=problem.measured, t=problem.t,
                         Q=problem.Q, R0=0.0, Rbar=problem.Rbar,
                         theta_ref=problem.model.nominal_theta(),
                         y0=problem.y_smooth[:, 0, :])


# --- no cluster ---------------------------------------------------------------------


@pytest.mark.parametrize("bad", ["", "local", "local:", "local:0", "local:-2", "local:x",
                                 "local:2.5", "host", "tcp://host", "host:99999",
                                 "tcp://a b:8786", "nope.json"])
def test_malformed_scheduler_is_a_config_error(bad):
    with pytest.raises(ConfigError, match="scheduler"):
        make_backend(bad)


def test_scheduler_values_parse():
    assert parse_scheduler("local:3") == ("local", 3)
    assert parse_scheduler("10.0.0.5:8786") == ("address", "tcp://10.0.0.5:8786")
    assert parse_scheduler("tls://sched.example:8786")[1] == "tls://sched.example:8786"
    assert isinstance(make_backend(None), LocalBackend)
    b = make_backend("local:2")  # nothing starts before the first build
    assert isinstance(b, DaskBackend) and b._client is None


def test_local_backend_equals_output_error_cost(problem, point, reference, shift_dir):
    _, (J, gt, gq) = reference
    for src in (problem.experiments, shift_dir):  # in memory, or read from the files
        c = build_like(LocalBackend(), problem, src)
        J2, gt2, gq2 = c.value_and_grad(*point)
        assert abs(J2 - J) <= 1e-13 * abs(J) and rel(gt2, gt) < 1e-13 and rel(gq2, gq) < 1e-13
        assert c.value(*point) == pytest.approx(J, rel=1e-13)


def test_build_arrays_equals_the_problems_cost(shift_dir):
    """The IdentificationProblem hook: its prepared u/y (gains, delays) in shards."""
    p = IdentificationProblem(TorqueConverter(), read_experiments(shift_dir), Rbar=1e-2,
                              input_delay_s=0.01)
    th = p.model.nominal_theta()
    q0 = p.initial_states(th)
    ref = p.cost(theta_ref=th)
    J, gt, gq = ref.value_and_grad(th * 1.01, q0)
    be = LocalBackend()
    R0 = ref.data.R0
    kw = dict(Q=p.Q, R0=np.asarray(R0), y0=p.y_smooth[:, 0, :], substeps=p.substeps,
              adjoint=p.adjoint)
    c = be.build_arrays(p.model, p.t, p.u, p.y, p.measured, names=p.names, Rbar=p.Rbar,
                        theta_ref=th, **kw)
    J2, gt2, gq2 = c.value_and_grad(th * 1.01, q0)
    assert abs(J2 - J) <= 1e-13 * abs(J) and rel(gt2, gt) < 1e-13 and rel(gq2, gq) < 1e-13
    c2 = be.build_arrays(p.model, p.t, p.u, p.y, p.measured, names=p.names, Rbar=0.0, **kw)
    assert c2._ex is c._ex  # another prior: the same shards


def test_auto_weights_from_files_match_the_problem(problem, shift_dir):
    c = LocalBackend().build(problem.model, str(shift_dir / "*.parquet"))
    assert c.n_experiments == E and c.names == problem.names
    assert rel(c.data.Q, problem.Q) < 1e-14
    assert rel(c.data.y0, problem.y_smooth[:, 0, :]) < 1e-14
    th = problem.model.nominal_theta()
    assert rel(c.initial_states(th), problem.initial_states(th)) < 1e-14


def test_vendor_files_are_read_through_the_channel_map(problem, shift_dir, tmp_path, point):
    """Files with their own channel names and units (what `[data]` describes) build the
    same cost as shiftlab's own files when the backend gets the channel map."""
    import pandas as pd

    from shiftlab.data import ChannelMap

    names = {"engine_speed_rpm": "EngSpd", "turbine_speed_rpm": "TurbSpd"}
    for f in sorted(shift_dir.glob("*.parquet")):
        df = pd.read_parquet(f).rename(columns=names)
        df["TurbSpd"] = df["TurbSpd"] * (2 * np.pi / 60)  # logged in rad/s
        df.to_parquet(tmp_path / f.name)
    cmap = ChannelMap({"EngSpd": "engine_speed_rpm", "TurbSpd": ("turbine_speed_rpm", "rad/s")})
    own = LocalBackend().build(problem.model, str(shift_dir / "*.parquet"))
    vendor = LocalBackend().build(problem.model, str(tmp_path / "*.parquet"),
                                  channel_map=cmap)
    assert vendor.names == own.names
    assert rel(vendor.value_and_grad(*point)[1], own.value_and_grad(*point)[1]) < 1e-12


def test_a_missing_shard_is_never_summed(problem, point):
    c = build_like(LocalBackend(), problem, problem.experiments)

    class Lossy(LocalExecutor):
        def map(self, fn, theta, per_shard, star=False):
            r = super().map(fn, theta, per_shard, star)
            r[0].n -= 1  # a shard that silently dropped an experiment
            return r

    lossy = Lossy()
    lossy.shards = c._ex.shards
    c._ex = lossy
    with pytest.raises(IncompleteReduction, match="expected"):
        c.value_and_grad(*point)


def test_bad_grid_names_the_shift(problem, tmp_path):
    from shiftlab.data import resample

    exps = list(problem.experiments)
    exps[2] = resample(exps[2], 50)
    with pytest.raises(DataError, match=exps[2].name):
        LocalBackend().build(problem.model, exps)


# --- LocalCluster with 2 workers -------------------------------------------------------


def test_dask_gradient_equals_single_process(backend, problem, point, reference, shift_dir):
    _, (J, gt, gq) = reference
    c = build_like(backend, problem, shift_dir)  # workers read their shards' files
    assert c.n_shards == 4 and sum(c.counts) == E and c.names == problem.names
    J2, gt2, gq2 = c.value_and_grad(*point)
    assert abs(J2 - J) <= 1e-12 * abs(J)
    assert rel(gt2, gt) < 1e-12 and rel(gq2, gq) < 1e-12
    assert c.value(*point) == pytest.approx(J, rel=1e-12)
    t = c.last_timing
    assert t["shards"] == 4 and t["wall_s"] >= t["compute_max_s"]
    # a second build with another prior reuses the shards on the workers
    c2 = backend.build(problem.model, shift_dir, measured=problem.measured, t=problem.t,
                       Q=problem.Q, R0=0.0, Rbar=0.0, y0=problem.y_smooth[:, 0, :])
    assert c2._ex is c._ex


def test_dask_files_align_on_the_command_as_the_problem(backend, problem, tmp_path):
    """Files on a log clock whose commands fall between samples: the shifts a sample
    early (the first of a shard among them) drop that sample on their workers, as
    IdentificationProblem does; the same J and gradient."""
    from shiftlab.data import Experiment

    files = []
    for k, e in enumerate(problem.experiments):
        tc = 5.0 + 4 * k - (0.007 if k % 2 else 0.0)  # odd shifts start 0.7 samples later
        md = {kk: v for kk, v in e.metadata.items() if kk != "shift_command_time_s"}
        moved = Experiment(e.time + 5.0 + 4 * k, dict(e.channels),
                           {**md, "command_time_s": tc}, e.name)
        files.append(str(write_experiment(moved, tmp_path / f"{e.name}.parquet")))
    exps = read_experiments(tmp_path)
    prob = IdentificationProblem(TorqueConverter(), exps, Rbar=1e-2, nuisance=None)
    assert prob.first == [1, 0] * (E // 2)
    th = prob.model.nominal_theta() * 1.03
    q0 = prob.initial_states(th)
    J, gt, gq = prob.cost(theta_ref=prob.model.nominal_theta()).value_and_grad(th, q0)
    c = backend.build(prob.model, files, measured=prob.measured, Q=prob.Q, R0=0.0,
                      Rbar=prob.Rbar, theta_ref=prob.model.nominal_theta())
    assert c.n_shards == 4 and rel(c.t, prob.t) < 1e-12
    J2, gt2, gq2 = c.value_and_grad(th, q0)
    assert abs(J2 - J) <= 1e-12 * abs(J) and rel(gt2, gt) < 1e-12 and rel(gq2, gq) < 1e-12


def test_identification_reaches_the_same_theta(backend, problem, shift_dir):
    from shiftlab.identify.fit import Variables
    from shiftlab.identify.optimizers import LBFGSB

    th0 = problem.model.nominal_theta()
    q0s = problem.initial_states(th0)
    out = []
    for cost in (problem.cost(theta_ref=th0), build_like(backend, problem, shift_dir)):
        v = Variables(problem, th0, q0s, cost)
        r = LBFGSB(max_iter=6).minimize(v.fun, v.fun_grad, v.pack(th0, q0s),
                                        bounds=v.bounds())
        out.append((v.unpack(r.x)[0], r.fun, r.nit))
    (th_a, f_a, n_a), (th_b, f_b, n_b) = out
    assert n_a == n_b and n_a >= 3
    assert f_a < problem.cost(theta_ref=th0).value(th0, q0s)
    assert rel(th_b, th_a) < 1e-9 and f_b == pytest.approx(f_a, rel=1e-10)


def _kill_one_worker_mid_iteration(client):
    """The next iteration task on one worker calls os._exit: it dies holding shards."""
    w = sorted(client.scheduler_info()["workers"])[0]
    client.run(_shard.set_fault, functools.partial(os._exit, 1), workers=[w])
    return w


def test_worker_killed_mid_iteration_still_exact(backend, problem, point, reference,
                                                 shift_dir):
    _, (J, gt, gq) = reference
    c = build_like(backend, problem, shift_dir)
    c.value_and_grad(*point)
    dead = _kill_one_worker_mid_iteration(backend.client)
    J2, gt2, gq2 = c.value_and_grad(*point)  # lost shards recomputed from their files
    assert dead not in backend.client.scheduler_info()["workers"]
    assert abs(J2 - J) <= 1e-12 * abs(J) and rel(gt2, gt) < 1e-12 and rel(gq2, gq) < 1e-12


@pytest.mark.slow
def test_killed_worker_error_triggers_resubmission(problem, point, reference, shift_dir):
    """With allowed-failures=0 the scheduler gives up on the task (KilledWorker): the
    backend resubmits the lost shards from their file lists and redoes the iteration."""
    import dask

    _, (J, gt, gq) = reference
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), \
            DaskBackend("local:2") as b:
        c = build_like(b, problem, shift_dir)
        c.value_and_grad(*point)
        _kill_one_worker_mid_iteration(b.client)
        J2, gt2, gq2 = c.value_and_grad(*point)
        assert c.recoveries >= 1 and c.last_timing["recoveries"] >= 1
    assert abs(J2 - J) <= 1e-12 * abs(J) and rel(gt2, gt) < 1e-12 and rel(gq2, gq) < 1e-12


@pytest.mark.slow
def test_gpu_benchmark_runs_on_cpu_for_small_E(tmp_path):
    """benchmarks/gpu.py on whatever device JAX sees (here the CPU), chunked path too."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu.py"
    spec = importlib.util.spec_from_file_location("bench_gpu", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "gpu.json"
    rows = mod.main(["--max-E", "1000", "--reps", "1", "--json", str(out)])
    assert [r["E"] for r in rows] == [1000] and rows[0]["grad_s"] > 0
    assert json.loads(out.read_text())["bytes_per_shift"] > 0


def test_identification_problem_runs_unchanged_on_a_backend():
    """The backend hook: the same problem and fit, with the cost built by a backend."""
    import shiftlab.plant
    from shiftlab.distributed import LocalBackend
    from shiftlab.identify import IdentificationProblem
    from shiftlab.models import TorqueConverter

    shifts = shiftlab.plant.ensemble(2, seed=7)
    local = IdentificationProblem(TorqueConverter(), shifts)
    remote = IdentificationProblem(TorqueConverter(), shifts, backend=LocalBackend())
    th = local.model.nominal_theta() if hasattr(local.model, "nominal_theta") else None
    q0 = local.initial_states(th)
    a = local.cost().value_and_grad(th, q0)
    b = remote.cost().value_and_grad(th, q0)
    assert b[0] == pytest.approx(a[0], rel=1e-12)
    np.testing.assert_allclose(b[1], a[1], rtol=1e-10, atol=1e-14 * np.abs(a[1]).max())
