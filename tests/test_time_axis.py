"""Shifts are identified on time since their command: misaligned or short windows, logs
kept on their own clock, and the command found from a measured clutch pressure."""

from __future__ import annotations

import json

import numpy as np
import pytest

from shiftlab import plant
from shiftlab.data import Experiment
from shiftlab.errors import DataError
from shiftlab.identify import GaussNewton, IdentificationProblem, fit, validation
from shiftlab.models import TorqueConverter


@pytest.fixture(scope="module")
def shifts():
    return plant.ensemble(4, seed=2)


def _cut(e: Experiment, keep, name=None) -> Experiment:
    """The samples ``keep`` (a slice or mask) of ``e``, metadata kept."""
    return Experiment(e.time[keep], {k: v[keep] for k, v in e.channels.items()},
                      dict(e.metadata), name or e.name)


def _on_log_clock(e: Experiment, t_cmd: float) -> Experiment:
    """``e`` as ``shiftlab import`` writes it: the log's time, the command in metadata."""
    md = {k: v for k, v in e.metadata.items() if k != "shift_command_time_s"}
    return Experiment(e.time + t_cmd, dict(e.channels), {**md, "command_time_s": t_cmd},
                      e.name)


def test_a_shift_starting_elsewhere_around_its_command_is_refused(shifts):
    late = _cut(shifts[1], shifts[1].time >= -0.1, "late")
    with pytest.raises(DataError, match=r"starts -0\.3 s from its shift command, late -0\.1"):
        IdentificationProblem(TorqueConverter(), [shifts[0], late])


def test_a_short_shift_is_named_in_a_warning_and_in_the_result(shifts):
    short = _cut(shifts[2], slice(0, 80), "short")
    prob = IdentificationProblem(TorqueConverter(), [shifts[0], short])
    assert prob.t.size == 80 and "short ends at" in prob.notes[0]
    with pytest.warns(UserWarning, match="short ends at"):
        r = fit(prob, optimizer=GaussNewton(max_iter=1), covariance=False,
                train_validated=False)
    assert any("short ends at" in w and shifts[0].name in w for w in r.warnings)


def test_commands_between_samples_align_to_the_nearest_sample(shifts):
    """Segments of one log start up to a sample apart from their (interpolated) commands:
    the earlier one gives up its first sample, nothing is refused."""
    a = _on_log_clock(shifts[0], 5.0)
    b = _on_log_clock(shifts[1], 9.0)
    b.metadata["command_time_s"] = 9.0 - 0.007  # b's window starts 0.7 samples later
    prob = IdentificationProblem(TorqueConverter(), [a, b], nuisance=())
    assert prob.first == [1, 0] and prob.t.size == shifts[0].time.size - 1
    alone = IdentificationProblem(TorqueConverter(), [shifts[0]], nuisance=())
    np.testing.assert_array_equal(prob.y[0], alone.y[0][1:])
    np.testing.assert_allclose(prob.t, alone.t[1:], atol=1e-9)


@pytest.mark.parametrize("bad", [float("nan"), True, "soon", None])
def test_a_bad_command_time_is_refused_by_name(shifts, bad):
    e = _on_log_clock(shifts[0], 5.0)
    e.metadata["command_time_s"] = bad
    with pytest.raises(DataError, match=f"{e.name}: metadata `command_time_s` must be a"):
        IdentificationProblem(TorqueConverter(), [e, shifts[1]])


def test_another_segments_sidecar_is_refused_by_name(shifts, tmp_path):
    """Segments of one log keep its clock; a sidecar copied from another segment puts the
    command outside the file's time: refused, naming the sidecar, not fitted misaligned."""
    import shutil

    from shiftlab.data import read_experiment, write_experiment

    a = write_experiment(_on_log_clock(shifts[0], 5.0), tmp_path / "a.csv")
    b = write_experiment(_on_log_clock(shifts[1], 9.0), tmp_path / "b.csv")
    assert read_experiment(a).command_time == 5.0
    shutil.copy(f"{b}.json", f"{a}.json")
    with pytest.raises(DataError, match=r"a\.csv\.json: its command_time_s 9 s lies outside "
                                        r"a\.csv's time 4\.7\.\.5\.9 s"):
        read_experiment(a)


def test_a_log_clock_and_its_command_time_fit_as_time_since_the_command(shifts):
    """command_time_s (import's segments) puts t = 0 at the command, as the plant's."""
    moved = [_on_log_clock(e, 5.0 + 4 * k) for k, e in enumerate(shifts[:2])]
    a = IdentificationProblem(TorqueConverter(), shifts[:2], nuisance=())
    b = IdentificationProblem(TorqueConverter(), moved, nuisance=())
    np.testing.assert_allclose(b.t, a.t, atol=1e-9)
    assert b.check_pre_window() is None  # a pre-command window is found
    th = TorqueConverter().nominal_theta()
    assert b.objective(th, b.initial_states(th)) == pytest.approx(
        a.objective(th, a.initial_states(th)), rel=1e-12)


def test_a_validation_shift_scores_the_same_whatever_is_validated_with_it(shifts):
    prob = IdentificationProblem(TorqueConverter(), shifts[:2])
    th = TorqueConverter().nominal_theta()
    alone = validation(prob, th, [shifts[2]])
    short = _cut(shifts[3], slice(0, 70), "short")
    late = _on_log_clock(shifts[3], 3.0)
    late.name = "late"
    both = validation(prob, th, [short, shifts[2], late])
    assert both["metrics"][shifts[2].name] == alone["metrics"][shifts[2].name]
    assert list(both["metrics"]) == ["short", shifts[2].name, "late"]
    assert both["states"].shape[:2] == (3, shifts[2].time.size)
    assert np.isnan(both["states"][0, 70:]).all()  # padded past the short one's end
    np.testing.assert_array_equal(both["states"][1], alone["states"][0])


def test_the_command_is_found_at_the_measured_pressure_rise_not_the_fill_end():
    """Without a pressure-command channel the on-coming pressure lags the command through
    the fill (1 bar is crossed ~0.16 s late); the rise start is within 30 ms of it."""
    from shiftlab.data.segment import refine_by_pressure

    for e in plant.ensemble(6, seed=7):
        chans = {k: v for k, v in e.channels.items() if not k.endswith("_cmd_bar")}
        log = _on_log_clock(Experiment(e.time, chans, {}, e.name), 2.0)
        tc, moved = refine_by_pressure(log, [2.2])  # located late, e.g. by a gear channel
        assert moved and 0.0 <= tc[0] - 2.0 < 0.03, tc


def test_units_of_channels_recognized_by_name_are_applied_or_refused():
    from shiftlab.config import DataOptions
    from shiftlab.errors import ConfigError

    cmap = DataOptions(units={"PropShaftTorque": "lbf*ft"}).channel_map_object()
    m = cmap.apply({"PropShaftTorque": np.array([100.0])})
    assert m.channels["propshaft_torque_Nm"][0] == pytest.approx(135.582, rel=1e-4)
    with pytest.raises(ConfigError, match="furlongs"):
        DataOptions(units={"EngSpeed": "furlongs"})
    with pytest.raises(ConfigError, match="`Foo`.*channel_map"):
        DataOptions(units={"Foo": "rpm"})


def test_a_control_result_is_not_taken_for_a_fit_nor_the_reverse(tmp_path):
    from shiftlab.control.fits import read_fit_json
    from shiftlab.control.optimize import ControlResult

    ctrl = tmp_path / "control.json"
    ctrl.write_text(json.dumps({"theta": {"theta1": 1.0}, "profiles": {}, "time": []}))
    with pytest.raises(DataError, match="control result"):
        read_fit_json(ctrl)
    res = tmp_path / "result.json"
    res.write_text(json.dumps({"model": "combined", "theta": {}, "fit": {}}))
    with pytest.raises(DataError, match="result.json.*identification result"):
        ControlResult.load(res)


def test_validating_on_a_training_shift_says_it_is_not_held_out(shifts):
    prob = IdentificationProblem(TorqueConverter(), shifts[:2])
    with pytest.warns(UserWarning, match="same data as training shift"):
        r = fit(prob, optimizer=GaussNewton(max_iter=1), covariance=False,
                validate=[shifts[1], shifts[2]], train_validated=False)
    assert sum("is not a held-out score" in w for w in r.warnings) == 1


def test_the_cluster_backend_aligns_starts_as_the_problem_does(shifts):
    """Shards built from Experiments (or files) share the problem's time axis: the shift a
    sample early drops that sample, one more than a sample away is refused by name."""
    from shiftlab.distributed import LocalBackend

    a = _on_log_clock(shifts[0], 5.0)
    b = _on_log_clock(shifts[1], 9.0)
    b.metadata["command_time_s"] = 9.0 - 0.007
    prob = IdentificationProblem(TorqueConverter(), [a, b], nuisance=(), Rbar=1e-2)
    th = prob.model.nominal_theta()
    q0 = prob.initial_states(th)
    ref = prob.cost(theta_ref=th)
    c = LocalBackend().build(prob.model, [a, b], measured=prob.measured, Q=prob.Q,
                             R0=np.asarray(ref.data.R0), Rbar=prob.Rbar, theta_ref=th)
    np.testing.assert_allclose(c.t, prob.t, atol=1e-9)
    np.testing.assert_allclose(c.data.y0, prob.y_smooth[:, 0, :], rtol=1e-13)
    J, gt, gq = ref.value_and_grad(th * 1.01, q0)
    J2, gt2, gq2 = c.value_and_grad(th * 1.01, q0)
    assert J2 == pytest.approx(J, rel=1e-12)
    np.testing.assert_allclose(gt2, gt, rtol=1e-10, atol=1e-12 * np.max(np.abs(gt)))
    late = _cut(shifts[1], shifts[1].time >= -0.1, "late")
    with pytest.raises(DataError, match=r"starts -0\.3 s from its shift command, late -0\.1"):
        LocalBackend().build(prob.model, [shifts[0], late])


def test_shifts_logged_on_an_absolute_clock_share_one_grid(tmp_path):
    """Logs on Unix time (~1.7e9 s) resolve their steps to ~2e-7 s only: read back from
    files, their grids differ by that much and were refused as "sample times differ"
    (the fix it suggested, resampling, gave the same grids)."""
    import warnings

    from shiftlab import plant
    from shiftlab.data import load_shift_files, write_experiment
    from shiftlab.identify import IdentificationProblem
    from shiftlab.models import TorqueConverter

    files = []
    for i, e in enumerate(plant.ensemble(2, seed=0)):
        k0 = 170_000_000_000 + 9713 * i - 30  # a 100 Hz logger's sample count
        t = (k0 + np.arange(e.time.size)) / 100.0  # its clock, as it writes it
        e.metadata = {"command_time_s": float(t[30])}
        e.time = t
        files.append(write_experiment(e, tmp_path / f"s{i}.csv"))
    exps = load_shift_files(files)
    d = [np.diff(x.time_from_command) for x in exps]
    assert np.max(np.abs(d[0] - d[1])) > 1e-8  # the clock's resolution shows
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob = IdentificationProblem(TorqueConverter(), exps)
    assert prob.t.size == exps[0].time.size
