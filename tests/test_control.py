"""Control optimization (paper §4): gradients, cost reduction, bounds, exports, CLI."""

from __future__ import annotations

import copy
import json
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import knot_gradient_error
from shiftlab import plant
from shiftlab.adjoint import AutoDiff, central_difference, rel_error
from shiftlab.control import ControlOptions, ShiftControlProblem
from shiftlab.control.export import calibration_table, read_dcm, write_dcm
from shiftlab.control.optimize import ControlResult, line_minimization, optimize_control
from shiftlab.control.plant_eval import EVAL_METRICS, evaluate_result, to_commands
from shiftlab.models import Combined


@pytest.fixture(scope="module")
def shift():
    return plant.ensemble(1, seed=3)[0]


@pytest.fixture(scope="module")
def problem(shift):
    opts = ControlOptions(knot_spacing_s=0.05, max_iter=40, plant_robust=False)
    return ShiftControlProblem(Combined().nominal_theta(), shift, opts)


@pytest.fixture(scope="module")
def result(problem):
    return optimize_control(problem)


def test_gradient_knots_vs_fd(problem):
    _, J, err = knot_gradient_error(problem)
    assert np.isfinite(J)
    assert err <= 1e-6


def test_gradient_every_sample_vs_jax_grad(problem):
    rate, clutch = problem.initial_profiles()
    g_adj = problem.grad_inputs(rate, clutch)
    cost = problem.cost.with_adjoint(AutoDiff())
    u = problem._inputs_from_profiles(rate, clutch)
    g_ad = cost.grad_inputs(problem.theta, problem.q0, u=u).sum(0)[:, :2]
    g_ad = g_ad / problem.cost.n_experiments
    g_ad[:, 1] += problem._tracking_penalty(clutch)[1]
    assert rel_error(g_adj, g_ad) <= 1e-9
    # and DJ/Dx = Bᵀ DJ/Du against jax.grad through the knot basis
    x = problem.x_from_profiles(rate, clutch)
    B0, B1 = (jnp.asarray(b) for b in problem.B)
    n0 = problem.n_knots[0]
    inside0, inside1 = (jnp.asarray(b.sum(1) > 0) for b in problem.B)
    r0, c0 = jnp.asarray(rate), jnp.asarray(clutch)
    from shiftlab.adjoint.cost import _value

    def J(xx):
        r = jnp.where(inside0, B0 @ xx[:n0], r0)
        c = jnp.where(inside1, B1 @ xx[n0:], c0)
        uu = jnp.stack([r, c, jnp.asarray(problem.measured_inputs[0, :, 2])], -1)[None]
        th, q0, d = problem.cost._args(problem.theta, problem.q0, uu)
        return _value(problem.cost.spec, th, q0, d)

    gj = np.asarray(jax.grad(J)(jnp.asarray(x)))
    _, g = problem.value_and_grad(x)
    gt = np.concatenate([np.zeros(n0), problem.B[1].T @ problem._tracking_penalty(clutch)[1]])
    assert rel_error(g - gt, gj) <= 1e-8


def test_cost_reduction_and_bounds(problem, result):
    # nominal (not identified) θ and 40 iterations; the 0.3 goal is shown with a fit
    assert result.cost_final <= 0.5 * result.cost_initial
    assert np.all(np.diff(result.cost_history) <= 1e-12 * result.cost_initial + 0)
    win = result.time >= problem.knots[1][0]  # before the fill end: the measured input
    c = result.profiles["oncoming_clutch"][win]
    assert c.min() >= -1e-12 and c.max() <= problem.options.clutch_max + 1e-12
    assert result.status in ("converged", "max_iter")


def test_line_minimization_generic():
    A = np.diag([1.0, 10.0])
    r = line_minimization(lambda x: (0.5 * x @ A @ x, A @ x), [1.0, 1.0],
                          bounds=[(0.2, None), (None, None)], max_iter=200)
    assert np.allclose(r["x"], [0.2, 0.0], atol=1e-6)


def test_result_json_csv_round_trip(result, tmp_path):
    pj, pc = result.save(tmp_path)
    back = ControlResult.load(pj)
    assert back.cost_final == result.cost_final and back.status == result.status
    for k, v in result.profiles.items():
        assert np.allclose(back.profiles[k], v)
    assert np.allclose(back.outputs, result.outputs)
    import pandas as pd

    df = pd.read_csv(pc)
    assert np.allclose(df["oncoming_clutch"], result.profiles["oncoming_clutch"], rtol=1e-8)
    T, S = result.scales["torque_Nm"], result.scales["speed_rpm"]  # and in physical units
    assert np.allclose(df["engine_torque_Nm"], T * result.profiles["engine_torque"], rtol=1e-8)
    assert np.allclose(df["model_engine_speed_rpm"],
                       S * result.profiles["model_engine_speed"], rtol=1e-8)
    assert np.allclose(df["output_propshaft_torque_Nm"], T * result.outputs[:, 0], rtol=1e-8)
    assert "output_speed_ratio_Nm" not in df and "output_speed_ratio" in df


def test_result_round_trip_keeps_inf_and_nan(result, tmp_path):
    """control.json is strict JSON (its NaN / Infinity tokens broke jq, JavaScript and
    MATLAB readers): non-finite numbers are null there and listed under `nonfinite`, so a
    diverged cost or metric loads as the float it was, not None."""
    import dataclasses
    import json

    inf, nan = float("inf"), float("nan")
    r = dataclasses.replace(result, cost_final=inf, cost_history=[1.0, inf, nan],
                            breakdown={"dip": -inf, "jerk": nan}, theta=[1.0, nan])
    pj = r.save(tmp_path)[0]

    def refuse(token):
        raise AssertionError(f"non-standard JSON token {token}")

    raw = json.loads(pj.read_text(), parse_constant=refuse)
    assert raw["cost_final"] is None and raw["nonfinite"]["values"][0] == "inf"
    back = ControlResult.load(pj)
    assert back.cost_final == inf and back.breakdown["dip"] == -inf
    assert np.isnan(back.breakdown["jerk"]) and np.isnan(back.theta[1])
    assert back.cost_history[:2] == [1.0, inf] and np.isnan(back.cost_history[2])


def test_export_formats_parse_back(result, tmp_path):
    tab = calibration_table(result)
    p = write_dcm(tab, tmp_path / "cal.dcm")
    curves = read_dcm(p)
    c = curves["SHIFT12_ONC_PRES_CMD"]
    assert c["unit"] == "bar"
    assert np.allclose(c["x"], tab["time_since_shift_command_s"], atol=1e-6)
    assert np.allclose(c["values"], tab["oncoming_pressure_cmd_bar"], rtol=1e-5, atol=1e-6)
    cmds = to_commands(result)
    assert np.all(cmds.torque_reduction >= 0) and np.all(cmds.oncoming_pressure_cmd_bar >= 0)


def test_map_target_is_one_at_the_command_for_an_unchanged_torque(result):
    """The torque target is relative to the map just before the command: a shift whose
    engine speed climbs 150 rpm before its command, with the torque left as it was, is
    neither a raise nor a cut at τ = 0 (the pre-command mean speed read it as +4.5 %)."""
    from shiftlab.control.plant_eval import CommandMapping, map_target

    r = ControlResult.from_dict(result.to_dict())
    t = np.asarray(r.time)
    m = CommandMapping.for_result(r)
    r.profiles["engine_torque"] = np.full(t.shape, 0.33)
    rpm = np.where(t < 0, 2291.0 + 500.0 * t, 2291.0)  # 2141 -> 2291 rpm before τ = 0
    r.profiles["model_engine_speed"] = rpm / m.speed_scale_rpm
    _, _, target = map_target(r, m)
    assert np.interp(0.0, t, target) == pytest.approx(1.0, abs=5e-3)  # 10 ms of climb
    assert np.allclose(target[t >= 0], target[np.searchsorted(t, 0.0)])
    c = to_commands(r)
    assert c.engine_torque_request_Nm is None  # no raise
    assert np.allclose(c.at(np.linspace(0.0, 0.5, 26))["torque_reduction"], 0.0, atol=3e-3)


def test_command_grid_has_no_near_duplicate_times(result, tmp_path):
    """A log on a real clock puts the fill's end at 0.15000000000009 s next to the
    baseline's 0.15 s: one time once printed, so the table's axis repeated and read_dcm
    refused the file shiftlab had written.  Near-equal grid times are one."""
    r = ControlResult.from_dict(result.to_dict())
    knots = np.asarray(r.knots["oncoming_clutch"], float).copy()
    knots[0] = 0.15 + 9.1e-14
    r.knots["oncoming_clutch"] = knots
    c = to_commands(r)
    assert np.all(np.diff(c.time) >= 1e-4)
    curves = read_dcm(write_dcm(calibration_table(r), tmp_path / "cal.dcm"))
    assert np.all(np.diff(curves["SHIFT12_ONC_PRES_CMD"]["x"]) > 0)


def test_calibration_axis_reduced_for_a_controller(result, tmp_path):
    """[control] calibration_points: at most that many axis points (a TCU curve holds
    8-32), the table's own values at them, every curve's linear interpolation within its
    tolerance where the count allows, and the DCM says how far it strays."""
    from shiftlab.control.export import AXIS_TOLERANCE, export_calibration, reduce_axis

    full = calibration_table(result)
    x = np.asarray(full["time_since_shift_command_s"])
    small, dev = reduce_axis(full, 24)
    assert 2 < len(small) <= 24 < len(full)
    xs = np.asarray(small["time_since_shift_command_s"])
    assert np.all(np.isin(xs, x)) and xs[0] == x[0] and xs[-1] == x[-1]
    for col in AXIS_TOLERANCE:
        back = np.interp(x, xs, np.asarray(small[col]))
        assert np.max(np.abs(back - np.asarray(full[col]))) == pytest.approx(dev[col])
    loose, dev_all = reduce_axis(full, len(full))  # no count limit: the tolerances decide
    assert len(loose) < len(full)
    assert all(dev_all[c] <= AXIS_TOLERANCE[c] + 1e-12 for c in dev_all)
    pc, pd_ = export_calibration(result, tmp_path, max_points=16)
    curves = read_dcm(pd_)
    assert all(c["x"].size <= 16 for c in curves.values())
    assert "axis: " in pd_.read_text() and "strays from the full curves" in pd_.read_text()
    with pytest.raises(Exception, match="calibration_points"):
        ControlOptions(calibration_points=2)


def test_calibration_sidecar_describes_every_column(result, tmp_path):
    """calibration.json beside the CSV: every column with its unit, DCM curve and the
    lead already in it (the model optimum's reduction 25 ms, on-coming 32 ms; the
    plant-tuned feedforward's request 50 ms and nothing else), the axis as written
    (thinned: from how many points, how far it strays), and the command mapping."""
    import pandas as pd

    from shiftlab.control import plant_tune as pt
    from shiftlab.control.export import export_calibration

    files = export_calibration(result, tmp_path, max_points=16)
    pc, pd_ = files  # still unpacks as (csv, dcm)
    side = json.loads(files.sidecar.read_text())
    tab = pd.read_csv(pc)
    assert side["format"] == "shiftlab-calibration" and side["table"] == pc.name
    assert list(side["columns"]) == list(tab.columns)
    assert side["axis"]["points"] == len(tab) <= 16
    assert side["axis"]["reduced_from"] > 16
    assert set(side["axis"]["max_deviation"]) <= set(tab.columns)
    assert side["axis"]["last_s"] == pytest.approx(tab["time_since_shift_command_s"].iloc[-1])
    curves = read_dcm(pd_)
    for d in side["columns"].values():
        if d["dcm_curve"] is not None:  # the DCM has it, with the same unit
            unit = curves[d["dcm_curve"]]["unit"]
            assert {"Nm": "N*m"}.get(unit, unit) == d["unit"]
    assert {d["dcm_curve"] for d in side["columns"].values()} - {None} == set(curves)
    leads = {c: d["lead_s"] for c, d in side["columns"].items()}
    assert leads["engine_torque_reduction"] == pytest.approx(0.025)
    assert leads["oncoming_pressure_cmd_bar"] == pytest.approx(0.032)
    assert leads["engine_torque_Nm"] == 0.0 and leads["offgoing_pressure_cmd_bar"] == 0.0
    assert "after the fill's end" in side["columns"]["oncoming_pressure_cmd_bar"]["lead_applies"]
    assert side["source"]["kind"] == "model optimum"
    assert side["mapping"]["throttle_pct"] == pytest.approx(30.0)
    r = copy.copy(result)
    r.feedforward = pt.FeedforwardParams(**pt.PRETUNED).to_dict()
    side = json.loads(export_calibration(r, tmp_path / "ff").sidecar.read_text())
    assert side["source"]["kind"] == "plant-tuned feedforward"
    assert side["axis"]["reduced_from"] is None
    leads = {c: d["lead_s"] for c, d in side["columns"].items()}
    assert leads["engine_torque_request_Nm"] == pytest.approx(0.05)
    assert "boost's timing only" in side["columns"]["engine_torque_Nm"]["lead_applies"]
    assert leads["oncoming_pressure_cmd_bar"] == 0.0
    assert side["columns"]["engine_torque_raise"]["dcm_curve"] == "SHIFT12_ENG_TQ_RAISE"


def test_damaged_dcm_files_are_refused_by_line(result, tmp_path):
    """A truncated file, a block without END, an axis that does not increase: errors
    that name the line (a truncated file used to come back with a curve missing)."""
    from shiftlab.errors import DataError

    p = write_dcm(calibration_table(result), tmp_path / "cal.dcm")
    good = p.read_text().splitlines()
    assert read_dcm(p)["SHIFT12_ONC_PRES_CMD"]["x_unit"] == "s"
    bad = tmp_path / "bad.dcm"
    bad.write_text("\n".join(good[:-3]))
    with pytest.raises(DataError, match=r"bad.dcm:\d+: the file ends inside SHIFT12_"):
        read_dcm(bad)
    i = good.index("END")
    bad.write_text("\n".join(good[:i] + good[i + 2:]))  # the first END gone
    with pytest.raises(DataError, match="KENNLINIE inside SHIFT12_ENG_TQ"):
        read_dcm(bad)
    j = next(k for k, ln in enumerate(good) if ln.strip().startswith("ST/X"))
    tok = good[j].split()
    tok[2], tok[3] = tok[3], tok[2]
    bad.write_text("\n".join(good[:j] + ["  " + " ".join(tok)] + good[j + 1:]))
    with pytest.raises(DataError, match="does not increase"):
        read_dcm(bad)


def test_commands_keep_the_baseline_fill_to_its_end(result):
    """The on-coming command at the fill's end is the baseline's (the grid has a sample
    there), and the exported table has no interpolation residue."""
    from shiftlab.control.plant_eval import baseline_commands

    fill_end = float(result.knots["oncoming_clutch"][0])
    c = to_commands(result)
    b = baseline_commands(result)
    assert fill_end in c.time
    assert c.at([fill_end])["oncoming_pressure_cmd_bar"][0] == pytest.approx(
        b.at([fill_end])["oncoming_pressure_cmd_bar"][0])
    tab = calibration_table(result)
    for col in ("engine_torque_reduction", "oncoming_pressure_cmd_bar",
                "offgoing_pressure_cmd_bar"):
        v = np.abs(np.asarray(tab[col]))
        assert not np.any((v > 0) & (v < 1e-6)), col


def test_exported_engine_torque_is_the_optimum_before_the_fill_ends(result):
    """Every model sample of the window is an axis point, those before the fill's end
    too (the grid had only the fill's 4 points there: the exported torque strayed up to
    5 N*m from control.json's between them)."""
    from shiftlab.control.plant_eval import window_end

    t = np.asarray(result.time, float)
    T = float(result.scales.get("torque_Nm", 500.0))
    tab = calibration_table(result)
    x = tab["time_since_shift_command_s"].to_numpy()
    inside = t[(t >= 0) & (t <= window_end(result))]
    assert np.all(np.min(np.abs(x[:, None] - inside[None]), axis=0) < 1e-9)
    want = np.interp(inside, t, np.asarray(result.profiles["engine_torque"])) * T
    got = np.interp(inside, x, tab["engine_torque_Nm"].to_numpy())
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


def test_engine_torque_raise_maps_to_a_capped_request(result):
    """A fill-in (engine torque above the map) needs a request; a cut only a reduction."""
    from shiftlab.control import plant_tune as pt
    from shiftlab.plant.tables import engine_torque

    r = ControlResult.from_dict(result.to_dict())
    t = np.asarray(r.time)
    pre = float(np.mean(np.asarray(r.profiles["engine_torque"])[t < 0]))
    yf = np.where(t >= 0, 0.5 * pre, pre)  # a 50 % cut: below the map all along
    r.profiles["engine_torque"] = yf
    c0 = to_commands(r)
    assert c0.engine_torque_request_Nm is None and c0.torque_reduction.max() > 0.05
    yf2 = np.where((t > 0.15) & (t < 0.3), 1.6 * pre, pre)  # +60 % fill-in
    r.profiles["engine_torque"] = yf2
    c = to_commands(r)
    req = c.engine_torque_request_Nm
    assert req is not None and np.nanmax(req[c.time >= 0]) <= engine_torque(6000.0, 100.0)
    before = c.time < 0  # the driver's map, looked up by the plant as in the baseline
    assert before.sum() > 10 and np.all(np.isnan(req[before]))
    # where the profile does not raise the torque above the map (at the command, where
    # its target is at most 1): the live map too, not a request made from the model's speed
    from shiftlab.control.plant_eval import CommandMapping, map_target

    m = CommandMapping.for_result(r)
    tt, _, target = map_target(r, m)
    flat = (c.time >= 0) & (np.interp(c.time + m.request_lead_s, tt, target) <= 1.0)
    assert flat[c.time == 0].all() and np.all(np.isnan(req[flat]))
    boost = (c.time > 0.15) & (c.time < 0.22)
    assert np.all(req[boost] > 1.3 * engine_torque(2500.0, 30.0))
    ne0 = np.interp(0.0, *pt.pre_shift_engine_speed())  # the request's speed is the plant's
    k = np.flatnonzero(boost)[0]  # measured one at the command, continued by the model's
    assert req[k] < 1.7 * engine_torque(ne0 - 400.0, 30.0)
    assert np.allclose(c.torque_reduction[boost], 0.0)
    # the exported files carry the request the evaluation sends (empty/0: the map)
    tab = calibration_table(r)
    tq = np.asarray(tab["engine_torque_request_Nm"])
    tb = np.asarray(tab["time_since_shift_command_s"])
    np.testing.assert_allclose(tq, c.at(tb)["engine_torque_request_Nm"])
    assert np.isfinite(tq).any() and np.isnan(tq).any()
    import tempfile

    # and as a factor over the map (1 where the map applies, so it interpolates: a 0 for
    # "the map" inside a linear curve would ramp the torque from 0)
    g = np.asarray(tab["engine_torque_raise"])
    assert np.all(g >= 1.0) and g.max() > 1.3 and np.all(g[np.isnan(tq)] == 1.0)
    with tempfile.TemporaryDirectory() as d:
        back = read_dcm(write_dcm(tab, f"{d}/cal.dcm"))["SHIFT12_ENG_TQ_RAISE"]
    np.testing.assert_allclose(back["values"], g, rtol=1e-5)
    r.profiles["engine_torque"] = yf  # the 50 % cut: no request, no raise curve
    cut = calibration_table(r)
    assert np.isnan(np.asarray(cut["engine_torque_request_Nm"])).all()
    assert np.all(np.asarray(cut["engine_torque_raise"]) == 1.0)
    with tempfile.TemporaryDirectory() as d:
        assert "SHIFT12_ENG_TQ_RAISE" not in read_dcm(write_dcm(cut, f"{d}/cut.dcm"))
    r.profiles["engine_torque"] = yf2
    # pressures are the ones of the same profile without the raise
    tt = np.linspace(0, 1.0, 50)
    assert np.allclose(c.at(tt)["oncoming_pressure_cmd_bar"],
                       c0.at(tt)["oncoming_pressure_cmd_bar"])


def test_calibration_engine_torque_is_the_optimum_at_the_shifts_level(result, tmp_path):
    """A model optimum's table holds control.json's engine torque in N*m at the same
    times; it held the plant's 30 % map request (176.8 N*m on a 400 N*m shift at 60 %
    throttle) whenever the profile rose above the map.  The DCM states every mapping."""
    r = ControlResult.from_dict(result.to_dict())
    t = np.asarray(r.time)
    pre = float(np.mean(np.asarray(r.profiles["engine_torque"])[t < 0]))
    T = float(r.scales["torque_Nm"])
    for yf in (np.full(t.size, 2.0 * pre),  # a high-load shift, no change
               np.where((t > 0.15) & (t < 0.3), 3.2 * pre, 2.0 * pre)):  # with a fill-in
        r.profiles["engine_torque"] = yf
        tab = calibration_table(r)
        tau = tab["time_since_shift_command_s"].to_numpy()
        win = tau <= t[-1]  # (after the window: the hand-back)
        np.testing.assert_allclose(tab["engine_torque_Nm"][win], np.interp(tau[win], t, yf) * T,
                                   rtol=1e-12)
    from shiftlab.control.export import export_calibration

    text = export_calibration(r, tmp_path)[1].read_text()
    assert "SHIFT12_ENG_TQ: the optimized engine torque of control.json" in text
    assert "SHIFT12_ONC_PRES_CMD:" in text and "32 ms early" in text
    from shiftlab.control import plant_tune as pt

    r.feedforward = pt.FeedforwardParams(**pt.PRETUNED).to_dict()  # a plant-tuned one
    text = export_calibration(r, tmp_path / "ff")[1].read_text()
    assert "raised 93 % at 0.202-0.270 s, sent 50 ms early" in text
    assert "the feedforward's reduction, 34 %" in text and "model clutch torque" not in text


def test_model_optimum_hands_back_after_its_window(result):
    """A model optimum's commands return to the baseline calibration over HANDBACK_S after
    its window; they held the window's last values to the end of the record (a 26 %
    reduction kept through the next gear).  The table ends there, its engine torque back
    at the unreduced level."""
    from shiftlab.control.plant_eval import HANDBACK_S, baseline_commands

    r = ControlResult.from_dict(result.to_dict())
    t = np.asarray(r.time)
    pre = float(np.mean(np.asarray(r.profiles["engine_torque"])[t < 0]))
    r.profiles["engine_torque"] = np.where(t > 0.3, 0.4 * pre, pre)  # cut to the end
    c = to_commands(r)
    t_end = float(t[-1])
    late = c.time >= t_end + HANDBACK_S
    base = baseline_commands(r).at(c.time[late])
    np.testing.assert_allclose(c.torque_reduction[late], base["torque_reduction"])
    np.testing.assert_allclose(c.oncoming_pressure_cmd_bar[late],
                               base["oncoming_pressure_cmd_bar"])
    tab = calibration_table(r)
    tau = tab["time_since_shift_command_s"].to_numpy()
    assert tau[-1] == pytest.approx(t_end + HANDBACK_S)
    eng = tab["engine_torque_Nm"].to_numpy()
    T = r.scales["torque_Nm"]
    assert eng[tau <= t_end][-1] == pytest.approx(0.4 * pre * T, rel=1e-6)
    r_end = float(np.interp(t_end, tau, tab["engine_torque_reduction"]))
    assert r_end > 0.1 and tab["engine_torque_reduction"].iloc[-1] == pytest.approx(
        base["torque_reduction"][-1])  # the map-level torque at the window's end speed:
    assert eng[-1] == pytest.approx(0.4 * pre * T / (1 - r_end), rel=1e-6)


def test_table_and_evaluation_map_with_the_recorded_map_row(result):
    """The table's reduction and the commands evaluate runs use one mapping (the recorded
    engine-map row): the export used the configured row, evaluate the 30 % one."""
    from shiftlab.control.plant_eval import CommandMapping

    r = ControlResult.from_dict(result.to_dict())
    t = np.asarray(r.time)
    pre = float(np.mean(np.asarray(r.profiles["engine_torque"])[t < 0]))
    r.profiles["engine_torque"] = np.where(t > 0.3, 0.6 * pre, pre)  # a cut: a reduction
    thirty = ControlResult.from_dict(r.to_dict())
    r.command_mapping = {"throttle_pct": 60.0}
    back = ControlResult.from_dict(r.to_dict())
    assert CommandMapping.for_result(back).throttle_pct == 60.0
    tab = calibration_table(back)
    tau = tab["time_since_shift_command_s"].to_numpy()
    np.testing.assert_allclose(tab["engine_torque_reduction"],
                               to_commands(back).at(tau)["torque_reduction"])
    red30 = to_commands(thirty).at(tau)["torque_reduction"]
    assert np.max(np.abs(tab["engine_torque_reduction"] - red30)) > 1e-3


def test_a_raise_hands_back_too(result):
    """A raised engine torque returns to the map after the window in the table and in the
    commands (the table held the raised torque; the request stayed absolute to the end)."""
    from shiftlab.control.plant_eval import HANDBACK_S

    r = ControlResult.from_dict(result.to_dict())
    t = np.asarray(r.time)
    pre = float(np.mean(np.asarray(r.profiles["engine_torque"])[t < 0]))
    r.profiles["engine_torque"] = np.where(t > 0.15, 1.6 * pre, pre)  # raised to the end
    c = to_commands(r)
    req = c.engine_torque_request_Nm
    assert np.all(np.isnan(req[c.time >= t[-1] + HANDBACK_S]))  # the driver's map again
    assert np.all(np.isfinite(req[(c.time > 0) & (c.time <= t[-1])]))
    tab = calibration_table(r)
    eng = tab["engine_torque_Nm"].to_numpy()
    assert eng[-1] < 0.8 * eng[tab["time_since_shift_command_s"].to_numpy() <= t[-1]][-1]


def test_window_end_is_the_last_knot(result):
    from shiftlab.control.plant_eval import window_end

    r = ControlResult.from_dict(result.to_dict())
    assert window_end(r) == pytest.approx(float(np.asarray(r.time)[-1]))
    r.knots = {k: np.asarray(v)[np.asarray(v) <= 0.6] for k, v in r.knots.items()}
    assert window_end(r) <= 0.6
    tab = calibration_table(r)
    assert tab["time_since_shift_command_s"].iloc[-1] <= 0.8 + 1e-9


def test_evaluation_runs_at_the_shifts_operating_point(result):
    """A profile optimized on a 20 % throttle shift is evaluated on plant variations at
    20 % (they were always at the plant's 30 %: an 85 N*m shift judged on a 175 N*m
    plant); near the defaults the defaults stay (the documented numbers)."""
    from shiftlab.control.plant_eval import operating_point
    from shiftlab.data import Experiment
    from shiftlab.errors import DataError
    from shiftlab.plant import PlantParams, ensemble

    r = ControlResult.from_dict(result.to_dict())
    lo = ensemble(1, seed=3, params=PlantParams(throttle_pct=20.0))[0]
    bare = Experiment(lo.time, lo.channels, {k: v for k, v in lo.metadata.items()
                                             if k != "plant"}, "vehicle")
    op = operating_point(bare)  # no plant metadata: the engine map's equivalent row
    assert op["throttle_pct"] == pytest.approx(20.0, abs=1.0) and "engine-map" in op["source"]
    r.operating_point = op
    ev = evaluate_result(r, n_shifts=2, seed=1)
    assert ev["operating_point"]["recorded"] == op
    assert ev["operating_point"]["throttle_pct"] == op["throttle_pct"]
    ev30 = evaluate_result(result, n_shifts=2, seed=1)
    assert ev["baseline"]["mean"]["torque_dip_Nm"] < 0.8 * ev30["baseline"]["mean"][
        "torque_dip_Nm"]  # a lighter load: a smaller dip
    r.operating_point = {"throttle_pct": 30.5, "source": "x"}  # within the variation
    near = evaluate_result(r, n_shifts=2, seed=1)
    assert near["baseline"]["mean"] == ev30["baseline"]["mean"]
    assert near["operating_point"]["throttle_pct"] == 30.0  # what was run, and why
    assert "within the plant's own variation" in near["operating_point"]["source"]
    r.status = "invalid_model_trajectory"  # a failed optimization: nothing to evaluate
    with pytest.raises(DataError, match="no commands to evaluate"):
        evaluate_result(r, n_shifts=2, seed=1)


def test_a_shift_cut_before_lock_is_refused(shift):
    """An optimum on a record that ends mid-shift stops mid-shift (a cut at 0.5 s exported
    4.6 bar held to the end, +162 % peak jerk on the plant): refused by name."""
    from shiftlab.errors import DataError

    cut = shift.slice(float(shift.time[0]), 0.5)
    with pytest.raises(DataError, match=r"not complete: its record ends 0\.5 s after the "
                                        r"command.*--after"):
        ShiftControlProblem(Combined().nominal_theta(), cut,
                            ControlOptions(plant_robust=False))


def test_resume_at_the_iteration_limit_runs_no_more(problem):
    """A run resumed from a checkpoint at its last iteration is that iterate (it ran one
    more: "201 iterations" with max_iter 200)."""
    saved = []

    class Keep:
        def save(self, it, x, state):
            saved.append((it, np.array(x), dict(state)))

    r1 = optimize_control(problem, max_iter=3, checkpoint=Keep())
    it, x, state = saved[-1]
    assert it == 3
    r2 = optimize_control(problem, max_iter=3,
                          resume={"iteration": it, "x": x, "state": state})
    assert r2.iterations == 3 and r2.status == "max_iter"
    assert r2.cost_final == pytest.approx(r1.cost_final, rel=1e-12)
    assert r2.cost_history == r1.cost_history


def test_plant_evaluation_keys(result):
    ev = evaluate_result(result, n_shifts=2, seed=1)
    for lab in ("baseline", "optimized"):
        assert len(ev[lab]["per_shift"]) == 2
        for k in EVAL_METRICS:
            assert k in ev[lab]["mean"]


def _app():
    try:
        import shiftlab.cli.demo_cmd  # noqa: F401
    except ImportError:  # another engineer's command, possibly not there yet
        m = types.ModuleType("shiftlab.cli.demo_cmd")
        m.demo = lambda: None
        sys.modules["shiftlab.cli.demo_cmd"] = m
    from shiftlab.cli import app

    return app


def test_cli_optimize_evaluate(tmp_path, shift):
    from typer.testing import CliRunner

    from shiftlab.data import write_experiment

    fit = tmp_path / "fit" / "result.json"
    fit.parent.mkdir()
    fit.write_text(json.dumps({"model": "combined",
                               "theta": Combined().theta_to_dict(Combined().nominal_theta()),
                               "scales": {"speed_rpm": 5000.0, "torque_Nm": 500.0,
                                          "clutch_gain_Nm_per_bar": 45.0}}))
    sf = write_experiment(shift, tmp_path / "shift.csv")
    cfg = tmp_path / "c.toml"
    cfg.write_text("[control]\nmax_iter = 5\nknot_spacing_s = 0.05\nplant_shifts = 2\n"
                   "plant_max_evals = 0\n")
    app, run = _app(), CliRunner()
    r = run.invoke(app, ["optimize", "--fit", str(fit), "--shift", str(tmp_path), "--out",
                         str(tmp_path / "opt"), "--config", str(cfg)])
    assert r.exit_code == 1 and "is a folder; --shift takes one shift file" in r.output
    r = run.invoke(app, ["optimize", "--fit", str(fit.parent), "--shift", str(sf), "--out",
                         str(tmp_path / "opt"), "--config", str(cfg), "--json"])  # its folder
    assert r.exit_code == 0, r.output
    d = json.loads((tmp_path / "opt" / "control.json").read_text())
    for k in ("cost_initial", "cost_final", "iterations", "status", "profiles"):
        assert k in d
    assert "shift.csv (plant metadata)" in d["baseline_source"]  # the model-only default
    r = run.invoke(app, ["evaluate", "--control", str(tmp_path / "opt"),  # the folder
                         "--shifts", "2", "--seed", "0", "--out", str(tmp_path / "ev")])
    assert r.exit_code == 0, r.output
    ev = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    assert set(ev["baseline"]) >= {"per_shift", "mean"} and "optimized" in ev
    assert "trajectories" not in ev["baseline"] and "overshoot_Nm" in ev["change_pct"]
    assert (tmp_path / "ev" / "plant_comparison.png").stat().st_size > 10_000
    from shiftlab.report.html import write_report

    page = write_report(tmp_path / "ev").read_text()  # the evaluate folder alone
    assert "<h3>ev</h3>" in page or ">ev<" in page
    assert "plant_comparison.png" in page
    assert ev["baseline_calibration"] == d["baseline_source"]
    assert f"baseline: {d['baseline_source']}" in r.output
    # flare and tie-up: shares of the variations (0 %, 50 % or 100 % of two), in the output
    share = ev["baseline"]["mean"]["tie_up"]
    assert f"tie-up: baseline {100 * share:.0f} %" in r.output and "shifts with a flare" in r.output
    assert f"{100 * share:.0f} %" in page and " points" in page  # the report: the same rule
    # again without --force: refused, one line
    r = run.invoke(app, ["evaluate", "--control", str(tmp_path / "opt" / "control.json"),
                         "--out", str(tmp_path / "ev")])
    assert r.exit_code != 0


@pytest.mark.parametrize("args", [
    ["optimize", "--fit", "missing.json", "--shift", "x.csv", "--out", "o"],
    ["evaluate", "--control", "missing.json", "--out", "o"],
    ["evaluate", "--control", "missing.json", "--shifts", "0", "--out", "o"],
])
def test_cli_bad_input_one_line(args, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(_app(), args)
    assert r.exit_code != 0
    assert len(r.output.strip().splitlines()) == 1, r.output


def test_bad_config_key(tmp_path, shift):
    from shiftlab.config import load_section
    from shiftlab.errors import ConfigError

    p = tmp_path / "c.toml"
    p.write_text("[control]\nmax_itr = 3\n")
    with pytest.raises(ConfigError, match="max_iter"):
        load_section(p, "control", ControlOptions)


def test_rate_penalty_gradient(problem):
    """The engine-torque smoothness term's gradient (non-zero rate profile) vs FD."""
    rate, clutch = problem.initial_profiles()
    x = problem.x_from_profiles(rate + 0.3 * np.sin(8 * problem.tau), clutch)
    _, g = problem.value_and_grad(x)
    idx = [2, problem.n_knots[0] // 2]
    fd = central_difference(lambda v: problem.value(x + np.eye(x.size)[idx].T @ v),
                            np.zeros(len(idx)), rel_step=1e-4)
    assert rel_error(g[idx], fd) <= 1e-6


def test_invalid_model_trajectory_is_reported(result):
    """NaN model states are never passed on as NaN commands: a clear DataError."""
    from shiftlab.errors import DataError

    bad = ControlResult.from_dict(result.to_dict())
    bad.profiles["model_engine_speed"] = bad.profiles["model_engine_speed"].copy()
    bad.profiles["model_engine_speed"][50:] = np.nan
    with pytest.raises(DataError, match="not finite"):
        to_commands(bad)


def test_cli_optimize_invalid_trajectory_writes_no_calibration(tmp_path, shift, result,
                                                               monkeypatch):
    """Profiles that drive the model out of its valid region: rc 1, one line naming
    control.json (kept, with its status), and no calibration.csv/.dcm to flash."""
    from typer.testing import CliRunner

    import shiftlab.control.api as api
    from shiftlab.data import write_experiment

    bad = ControlResult.from_dict(result.to_dict())
    bad.status, bad.feedforward = "invalid_model_trajectory", {}
    bad.message = ("CONVERGENCE; the model trajectory of the optimized controls is not "
                   "finite from t = 0.300 s")
    monkeypatch.setattr(api, "optimize_control", lambda *a, **k: bad)
    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps({"model": "combined", "theta": Combined().theta_to_dict(
        Combined().nominal_theta())}))
    sf = write_experiment(shift, tmp_path / "shift.csv")
    out = tmp_path / "opt"
    out.mkdir()
    for old in ("calibration.csv", "calibration.dcm", "fig4_inputs.png"):  # an earlier run's
        (out / old).write_text("old")
    r = CliRunner().invoke(_app(), ["optimize", "--fit", str(fit), "--shift", str(sf),
                                    "--out", str(out), "--force"])
    assert r.exit_code == 1, r.output
    assert "control.json" in r.output and "invalid_model_trajectory" in r.output
    assert "(the model trajectory of the optimized controls is not finite from t = 0.300 s)" \
        in r.output and "max_iter" in r.output
    assert "removed the earlier run's calibration.csv, calibration.dcm, fig4_inputs.png" \
        in r.output
    assert len(r.output.strip().splitlines()) == 1
    assert json.loads((out / "control.json").read_text())["status"] == "invalid_model_trajectory"
    assert not (out / "calibration.csv").exists() and not (out / "calibration.dcm").exists()


def _vehicle_shift(shift, offgoing_factor=1.2):
    """``shift`` as a vehicle log: no plant metadata, its off-going pressure command
    changed (another transmission's release profile)."""
    from shiftlab.data import Experiment

    ch = dict(shift.channels)
    ch["offgoing_pressure_cmd_bar"] = ch["offgoing_pressure_cmd_bar"] * offgoing_factor
    md = {"shift_command_time_s": shift.metadata["shift_command_time_s"]}
    return Experiment(shift.time, ch, md, "vehicle")


def _optimize_files(tmp_path, shift, name, extra=""):
    from shiftlab.control.api import optimize_files
    from shiftlab.data import write_experiment

    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps({"model": "combined", "theta": Combined().theta_to_dict(
        Combined().nominal_theta())}))
    cfg = tmp_path / "c.toml"
    cfg.write_text("[control]\nmax_iter = 3\nknot_spacing_s = 0.05\n"
                   + (extra or "plant_robust = false\n"))
    sf = write_experiment(shift, tmp_path / f"{name}.csv")
    return sf, optimize_files(fit, sf, tmp_path / name, cfg, checkpoint=False)[0]


def test_calibration_keeps_the_vehicles_logged_pressures(tmp_path, shift):
    """The exported calibration keeps the optimized shift's own off-going pressure and
    fill (its command channels), not the plant's nominal ones; it says which it kept."""
    from shiftlab.plant import Commands

    veh = _vehicle_shift(shift)
    sf, res = _optimize_files(tmp_path, veh, "veh")
    assert "pressure-command channels" in res.baseline_source and str(sf) in res.baseline_source
    tab = calibration_table(res)
    tau = tab["time_since_shift_command_s"].to_numpy()
    logged = np.interp(tau, veh.time_from_command, veh["offgoing_pressure_cmd_bar"])
    np.testing.assert_allclose(tab["offgoing_pressure_cmd_bar"], logged, rtol=1e-12)
    nominal = Commands.nominal().at(tau)["offgoing_pressure_cmd_bar"]
    assert np.max(np.abs(tab["offgoing_pressure_cmd_bar"] - nominal)) > 0.5  # bar
    fill = tau <= float(res.knots["oncoming_clutch"][0])
    np.testing.assert_allclose(tab["oncoming_pressure_cmd_bar"][fill], np.interp(
        tau[fill], veh.time_from_command, veh["oncoming_pressure_cmd_bar"]), atol=1e-9)
    assert "kept from " + str(sf) in (tmp_path / "veh" / "calibration.dcm").read_text()
    from shiftlab.control.plant_eval import baseline_commands

    base = baseline_commands(res)  # what evaluate replays: the logged calibration
    np.testing.assert_array_equal(base.offgoing_pressure_cmd_bar,
                                  veh["offgoing_pressure_cmd_bar"])
    after = veh.time_from_command >= 0  # before the command: the driver's map (NaN)
    np.testing.assert_array_equal(base.engine_torque_request_Nm[after],
                                  veh["engine_torque_request_Nm"][after])
    assert np.all(np.isnan(base.engine_torque_request_Nm[~after]))
    again = ControlResult.load(tmp_path / "veh" / "control.json")  # the JSON keeps it
    assert again.baseline_source == res.baseline_source
    np.testing.assert_array_equal(to_commands(again).offgoing_pressure_cmd_bar,
                                  to_commands(res).offgoing_pressure_cmd_bar)


def test_calibration_reduction_uses_the_configured_map_row(tmp_path, shift):
    """`[control] engine_map_throttle_pct` (the shift's driver demand) is the map row of
    the exported reduction too; the export used 30 % whatever the config said."""
    veh = _vehicle_shift(shift)
    _optimize_files(tmp_path, veh, "hi", "plant_robust = false\nengine_map_throttle_pct = 60\n")
    assert "map at 60 % driver demand" in (tmp_path / "hi" / "calibration.dcm").read_text()


def test_calibration_without_logged_commands_keeps_the_plant_nominal(tmp_path, shift):
    from shiftlab.data import Experiment
    from shiftlab.errors import DataError
    from shiftlab.plant import Commands

    veh = _vehicle_shift(shift)
    bare = Experiment(veh.time, {k: v for k, v in veh.channels.items() if "_cmd_" not in k},
                      dict(veh.metadata), "bare")
    _, res = _optimize_files(tmp_path, bare, "bare")
    assert res.baseline_commands == {} and res.baseline_source == ""
    said = json.loads((tmp_path / "bare" / "control.json").read_text())["baseline_description"]
    assert said == "the plant's nominal calibration (no logged pressure commands)"
    tab = calibration_table(res)
    tau = tab["time_since_shift_command_s"].to_numpy()
    np.testing.assert_allclose(tab["offgoing_pressure_cmd_bar"],
                               Commands.nominal().at(tau)["offgoing_pressure_cmd_bar"])
    assert "plant's nominal calibration" in (tmp_path / "bare" / "calibration.dcm").read_text()
    from shiftlab.control.api import logged_baseline

    gap = _vehicle_shift(shift)  # a dropout the file loader lets through (API input)
    gap.channels["oncoming_pressure_cmd_bar"] = gap["oncoming_pressure_cmd_bar"].copy()
    gap.channels["oncoming_pressure_cmd_bar"][40] = np.nan
    with pytest.raises(DataError, match=r"gap\.csv: its logged commands are unusable "
                                        r"\(Commands.oncoming_pressure_cmd_bar is not finite "
                                        r"at sample 40\)"):
        logged_baseline(gap, "gap.csv")
    offset = _vehicle_shift(shift)  # a small negative offset commands nothing: clipped
    offset.channels["offgoing_pressure_cmd_bar"] = offset["offgoing_pressure_cmd_bar"] - 0.05
    d, _ = logged_baseline(offset, "offset.csv")
    assert min(d["offgoing_pressure_cmd_bar"]) == 0.0
    sign = _vehicle_shift(shift, offgoing_factor=-1.0)
    with pytest.raises(DataError, match=r"sign\.csv: `offgoing_pressure_cmd_bar` is -\S+ bar "
                                        r"at row \d+; a pressure command is >= 0"):
        logged_baseline(sign, "sign.csv")
    half = Experiment(veh.time, {k: v for k, v in veh.channels.items()
                                 if k != "oncoming_pressure_cmd_bar"}, dict(veh.metadata))
    with pytest.raises(DataError, match=r"half\.csv: has `offgoing_pressure_cmd_bar` but no "
                                        r"`oncoming_pressure_cmd_bar`"):
        logged_baseline(half, "half.csv")
    drop = _vehicle_shift(shift)  # a logged request with a dropout: not "the map" there
    drop.channels["engine_torque_request_Nm"] = drop["engine_torque_request_Nm"].copy()
    drop.channels["engine_torque_request_Nm"][7] = np.nan  # before the command: not replayed
    logged_baseline(drop, "drop.csv")
    k = int(np.flatnonzero(drop.time_from_command >= 0)[5])
    drop.channels["engine_torque_request_Nm"][k] = np.nan
    with pytest.raises(DataError, match=rf"drop\.csv: `engine_torque_request_Nm` is not "
                                        rf"finite at row {k}"):
        logged_baseline(drop, "drop.csv")


def test_plant_shift_baseline_is_its_exact_commands(tmp_path, shift, monkeypatch):
    """A plant file's baseline is its exact commands (the nominal calibration with its
    torque reduction), so evaluate's baseline is unchanged; plant_robust records none;
    unusable logged commands fail before the optimization runs, not after it."""
    import shiftlab.control.api as api
    from shiftlab.control.plant_eval import baseline_commands
    from shiftlab.errors import DataError
    from shiftlab.plant import Commands

    _, res = _optimize_files(tmp_path, shift, "plant")
    assert "plant metadata" in res.baseline_source
    nominal, base = Commands.nominal(), baseline_commands(res)
    for k in ("time", "offgoing_pressure_cmd_bar", "oncoming_pressure_cmd_bar",
              "torque_reduction"):
        np.testing.assert_array_equal(getattr(base, k), getattr(nominal, k))
    from shiftlab.control.plant_eval import baseline_description
    from shiftlab.data import Experiment

    _, tuned = _optimize_files(tmp_path, shift, "tuned", "plant_robust = true\n"
                               "plant_shifts = 1\nplant_max_evals = 0\n")
    assert tuned.feedforward and tuned.baseline_source == "" and not tuned.baseline_commands
    words = baseline_description(tuned)  # the baseline, not the feedforward replacing it
    assert words.startswith("the plant's nominal calibration") and "replaces" in words
    assert json.loads((tmp_path / "tuned" / "control.json").read_text())[
        "baseline_description"] == words  # control.json tells the two "" apart
    veh = _vehicle_shift(shift)
    half = Experiment(veh.time, {k: v for k, v in veh.channels.items()
                                 if k != "oncoming_pressure_cmd_bar"}, dict(veh.metadata))
    monkeypatch.setattr(api, "optimize_control", lambda *a, **k: pytest.fail("optimized"))
    with pytest.raises(DataError, match=r"half\.csv: has `offgoing_pressure_cmd_bar` but no"):
        _optimize_files(tmp_path, half, "half")


def test_no_dip_setpoint(problem):
    """Default setpoints: propshaft torque at its pre-shift level through the torque phase."""
    s = problem.setpoints[:, 0]
    pre = s[problem.tau < 0].mean()
    tp = (problem.tau > problem.fill_end) & (problem.tau < problem.fill_end + 0.1)
    assert np.allclose(s[tp], pre)


def test_plant_feedforward_commands_and_robust_start(result):
    """The plant-tuned path: commands valid, request <= full load, fill = baseline."""
    from shiftlab.control import plant_tune as pt
    from shiftlab.plant import Commands
    from shiftlab.plant.tables import engine_torque

    ff = pt.FeedforwardParams(**pt.PRETUNED)
    c = pt.commands(ff, 30.0)
    base = Commands.nominal()
    tf = np.linspace(0, 0.14, 30)
    assert np.allclose(c.at(tf)["oncoming_pressure_cmd_bar"],
                       base.at(tf)["oncoming_pressure_cmd_bar"])
    req = c.engine_torque_request_Nm
    assert np.all(np.isnan(req[c.time < 0]))  # before the command: the driver's map
    assert np.all(req[c.time >= 0] <= engine_torque(4800, 100) + 1e-9)
    r = ControlResult.from_dict(result.to_dict())
    r.feedforward = ff.to_dict()
    c2 = to_commands(r)
    np.testing.assert_allclose(c2.engine_torque_request_Nm, req)  # NaN where req is
    m = pt.from_model_result(result)
    lo, hi = pt.bounds()
    assert np.all((m.vector() >= lo - 1e-12) & (m.vector() <= hi + 1e-12))


@pytest.mark.slow
def test_robust_feedforward_beats_baseline_on_held_out_plant(result):
    """Issue 5 goal on 20 held-out variations (seed 99): dip and peak jerk >= 25 % lower,
    shift time <= 10 % longer, with the shipped pre-tuned feedforward."""
    r = ControlResult.from_dict(result.to_dict())
    from shiftlab.control import plant_tune as pt

    r.feedforward = pt.FeedforwardParams(**pt.PRETUNED).to_dict()
    ev = evaluate_result(r, n_shifts=20, seed=99)
    ch = ev["change_pct"]
    assert ev["optimized"]["n_ok"] == 20
    assert ch["torque_dip_Nm"] <= -25 and ch["peak_jerk_m_s3"] <= -25
    assert ch["shift_time_s"] <= 10


def test_ensemble_takes_per_shift_commands():
    """plant.ensemble(commands=callable): shift i runs the callable's Commands for its own
    drawn params; a callable returning the nominal equals the default; bad returns are
    refused by shift index."""
    from shiftlab.errors import ConfigError
    from shiftlab.plant import Commands

    seen = []

    def cmds(params, i):
        seen.append((i, params.throttle_pct))
        return Commands.nominal()

    a = plant.ensemble_trajectories(2, seed=4, commands=cmds, t_after=0.3, dt=5e-4)
    b = plant.ensemble_trajectories(2, seed=4, t_after=0.3, dt=5e-4)
    assert [i for i, _ in seen] == [0, 1] and seen[0][1] != seen[1][1]
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x["propshaft_torque_Nm"], y["propshaft_torque_Nm"])
    with pytest.raises(ConfigError, match="shift 0"):
        plant.ensemble_trajectories(1, commands=lambda p, i: None)
    with pytest.raises(ConfigError, match="must be a Commands"):
        plant.ensemble_trajectories(1, commands=3.0)


def test_excitation_designs_span_the_box():
    from shiftlab.control import plant_tune as pt
    from shiftlab.control.excitation import excitation_designs
    from shiftlab.errors import ConfigError

    d = excitation_designs(9, seed=2, spread=0.5)
    assert d[0] == pt.FeedforwardParams()  # the baseline calibration stays in the data
    lo, hi = pt.bounds()
    base = pt.FeedforwardParams().vector()
    X = np.array([v.vector() for v in d[1:]])
    two = (base > lo) & (base < hi)
    assert np.all(X[:, two] >= (base - 0.5 * (base - lo))[two] - 1e-12)
    assert np.all(X[:, two] <= (base + 0.5 * (hi - base))[two] + 1e-12)
    assert np.all(X[:, ~two] <= (lo + 0.5 * (hi - lo))[~two] + 1e-12)  # boost: from 0 up
    # Latin hypercube: each parameter's 8 draws fall in 8 different strata (the one-sided
    # boost over [0, spread], the others over baseline -/+ spread)
    with np.errstate(divide="ignore", invalid="ignore"):  # one-sided rows: replaced below
        span = np.where(X > base, (X - base) / (hi - base), (X - base) / (base - lo)) / 0.5
    span[:, ~two] = 2 * (X[:, ~two] - lo[~two]) / (0.5 * (hi - lo)[~two]) - 1
    strata = np.floor((span + 1) / 2 * 8).clip(0, 7)
    # phase times pushed later by applied() may leave their stratum: compare as drawn
    moved = {pt.NAMES.index(n) for n in ("torque_phase_end_s", "lock_start_s",
                                         "reduction_end_s", "boost_end_s")}
    for k in range(X.shape[1]):
        if k not in moved:
            assert np.unique(strata[:, k]).size == 8, pt.NAMES[k]
    assert (X[:, pt.NAMES.index("boost")] > 0).all()  # every excited shift has a fill-in
    assert [v.vector().tolist() for v in excitation_designs(9, seed=2, spread=0.5)] == \
        [v.vector().tolist() for v in d]
    assert all(v == pt.FeedforwardParams() for v in excitation_designs(4, spread=0.0))
    for v in excitation_designs(40, seed=3, spread=1.0):  # recorded as applied
        assert v == v.applied()
    with pytest.raises(ConfigError, match="spread"):
        excitation_designs(3, spread=1.5)
    with pytest.raises(ConfigError, match="positive integer"):
        excitation_designs(0)


def test_excited_ensemble_records_its_calibrations():
    from shiftlab.control.excitation import excited_ensemble

    ex = excited_ensemble(3, seed=5, spread=0.5, t_after=0.5)
    assert [e.name for e in ex] == ["shift_000", "shift_001", "shift_002"]
    assert ex[0].metadata["excitation"]["baseline"] and ex[0].metadata["excitation"]["boost"] == 0
    assert ex[1].metadata["excitation"]["spread"] == 0.5
    assert ex[1].metadata["excitation"]["design_size"] == 3
    # the baseline shift is exactly plant.ensemble's (its nominal calibration)
    plain = plant.ensemble(1, seed=5, t_after=0.5)[0]
    assert np.array_equal(ex[0]["propshaft_torque_Nm"], plain["propshaft_torque_Nm"])
    assert ex[0].metadata["commands"] == plain.metadata["commands"]
    on = [np.asarray(e.metadata["commands"]["oncoming_pressure_cmd_bar"]) for e in ex]
    assert not np.array_equal(on[1], on[2])
    c1 = ex[1].metadata["commands"]
    req, tc = np.array(c1["engine_torque_request_Nm"], float), np.asarray(c1["time"])
    assert np.all(np.isfinite(req[tc >= 0])) and np.all(np.isnan(req[tc < 0]))  # map before


def test_engine_setpoint_calibration(shift):
    from shiftlab.errors import ConfigError

    th = Combined().nominal_theta()
    drv = ShiftControlProblem(th, shift, ControlOptions(knot_spacing_s=0.05))
    cal = ShiftControlProblem(th, shift, ControlOptions(knot_spacing_s=0.05,
                                                        engine_setpoint="calibration"))
    assert np.ptp(drv.setpoints[:, 1]) == 0.0  # the driver's pre-shift level throughout
    assert np.allclose(cal.setpoints[:, 1], cal.measured_output_mean[:, 1])
    assert np.array_equal(cal.setpoints[:, [0, 2, 3, 4]], drv.setpoints[:, [0, 2, 3, 4]])
    const = ShiftControlProblem(th, shift, ControlOptions(
        knot_spacing_s=0.05, setpoints="constant", engine_setpoint="calibration"))
    assert np.allclose(const.setpoints[:, 1], const.measured_output_mean[:, 1])
    assert np.ptp(const.setpoints[:, 0]) == 0.0  # the other outputs stay constant
    with pytest.raises(ConfigError, match="engine_setpoint"):
        ControlOptions(engine_setpoint="map")


@pytest.mark.slow
def test_model_optimum_from_excited_identification_transfers_for_the_dip():
    """Issue 5, the model-based path (control.excitation.transfer_optimum): 4 quick fits,
    each on 16 shifts of varied calibrations, the mean eq. (12) cost over them with the
    calibration's engine setpoint; mapped to plant commands, on 20 held-out variations
    (seed 99) the dip is >= 25 % lower, the jerk no higher, the shift at most 1 % longer
    (measured +0.3 % since both runs shift from the same pre-shift state; the jerk goal
    of -25 % is not met by this path; numbers in docs/control_results.md)."""
    from shiftlab.control.excitation import transfer_optimum
    from shiftlab.control.plant_eval import change_pct, evaluate_commands
    from shiftlab.plant import Commands

    r = transfer_optimum(design_seeds=(1008, 1009, 1010, 1011))
    assert r.cost_final < 0.7 * r.cost_initial
    ev = evaluate_commands({"baseline": Commands.nominal(),
                            "optimized": to_commands(r, model_mapping=True)}, 20, 99)
    ch = change_pct(ev["baseline"]["mean"], ev["optimized"]["mean"])
    assert ev["optimized"]["n_ok"] == 20
    assert ch["torque_dip_Nm"] <= -25 and ch["peak_jerk_m_s3"] <= 0
    assert ch["shift_time_s"] <= 1


def test_fit_result_with_theta_by_name_is_accepted(shift):
    """A FitResult carries θ by name (a dict): the control problem takes it as is."""
    th = Combined().nominal_theta()
    fr = types.SimpleNamespace(theta=Combined().theta_to_dict(th), model="combined",
                               scales=None)
    P = ShiftControlProblem(fr, shift, ControlOptions(knot_spacing_s=0.05))
    assert np.array_equal(P.theta, th)


def test_fitted_q0_only_for_the_same_shift(shift):
    """The control starts from the fit's q0 of a shift only when it is that shift: a
    shift of the same name with other data (shift_000 of another ensemble) gets the rule;
    a result without digests (older result.json) is matched by name as before."""
    from shiftlab.control.problem import fitted_q0

    other = plant.ensemble(1, seed=4)[0]
    assert other.name == shift.name and other.digest() != shift.digest()
    names = ["engine_speed", "turbine_speed", "propshaft_speed", "propshaft_torque_1",
             "propshaft_torque_2", "propshaft_torque"]
    q = {shift.name: dict(zip(names, [0.4, 0.35, 0.15, 0.8, 0.7, 0.8], strict=True))}
    fit = {"q0": q, "digests": {shift.name: shift.digest()}}
    np.testing.assert_array_equal(fitted_q0(fit, shift), [0.4, 0.35, 0.15, 0.8, 0.7, 0.8])
    assert fitted_q0(fit, other) is None
    assert fitted_q0({"q0": q}, other) is not None  # no digests recorded: by name
    th = Combined().nominal_theta()
    P = ShiftControlProblem({"model": "combined", "theta": th.tolist(), **fit}, other,
                            ControlOptions(knot_spacing_s=0.05))
    assert P.q0_source == ["rule"]


def test_cli_optimize_several_fits_is_the_robust_mean(tmp_path, shift):
    """`shiftlab optimize --fit A B`: one profile for the mean cost over both models; its
    initial cost is the mean of the two single-model initial costs."""
    from typer.testing import CliRunner

    from shiftlab.cli import expand_multi_value
    from shiftlab.data import write_experiment

    m = Combined()
    th = m.nominal_theta()
    fits = []
    for k, scale in enumerate((1.0, 1.03)):
        f = tmp_path / f"fit{k}" / "result.json"
        f.parent.mkdir()
        f.write_text(json.dumps({"model": "combined", "theta": m.theta_to_dict(th * scale)}))
        fits.append(str(f))
    sf = write_experiment(shift, tmp_path / "shift.csv")
    cfg = tmp_path / "c.toml"
    cfg.write_text("[control]\nmax_iter = 3\nknot_spacing_s = 0.05\n")
    app, run = _app(), CliRunner()
    costs = []
    for k, fl in enumerate([fits[:1], fits[1:], fits]):
        r = run.invoke(app, expand_multi_value(
            ["optimize", "--fit", *fl, "--shift", str(sf), "--out", str(tmp_path / f"o{k}"),
             "--config", str(cfg), "--json"]))
        assert r.exit_code == 0, r.output
        d = json.loads((tmp_path / f"o{k}" / "control.json").read_text())
        costs.append(d["cost_initial"])
    assert costs[2] == pytest.approx(0.5 * (costs[0] + costs[1]), rel=1e-12)
    assert d["fit_source"] == fits
    assert [f["source"] for f in d["fits"]] == fits  # every model, not only the first
    assert d["fits"][1]["theta"]["theta1"] == pytest.approx(1.03 * d["fits"][0]["theta"]["theta1"])
    # a checkpoint of --fit A B is not a checkpoint of --fit B (both are result.json)
    from shiftlab.checkpoint import fingerprint

    assert fingerprint("optimize", fits) != fingerprint("optimize", fits[1:])
    assert fingerprint("optimize", fits) != fingerprint("optimize", fits[::-1])
    assert fingerprint("optimize", fits[:1])["files"] == {"result.json": fingerprint(
        "optimize", fits[:1])["files"]["result.json"]}  # one fit: keyed as before


def test_plot_outputs_labels_and_efficiency_note(result, shift):
    """Fig. 5: every row has a y label with its unit, the legend says which lines are the
    model and which the logged shift, the title names the shift, and an efficiency above 1
    gets its η = 1 line, shading and a note on what it means (not left unexplained)."""
    import matplotlib.pyplot as plt

    from shiftlab.control import plots

    mo = plots.measured_outputs(result, shift)
    assert mo.shape == (result.time.size, 5)
    r = ControlResult.from_dict(result.to_dict())
    r.outputs = r.outputs.copy()
    r.outputs[-10:, 4] = 1.3  # an η above 1 at the end of the window
    fig = plots.plot_outputs(r, mo, shift)
    ax = fig.axes[:5]
    assert all("[" in a.get_ylabel() and "]" in a.get_ylabel() for a in ax)
    assert {t.get_text() for t in ax[0].get_legend().get_texts()} == {
        "measured (the logged shift)", "setpoint", "initial guess (model)",
        "optimized (model)"}
    assert shift.name in fig._suptitle.get_text()
    assert any(abs(ln.get_ydata()[0] - 1.0) < 1e-12 for ln in ax[4].lines)  # the η = 1 line
    assert len(ax[4].patches) >= 1  # the shaded η > 1 span
    note = " ".join(t.get_text() for t in fig.texts)
    assert "η > 1" in note and "kinetic energy" in note and "1.30" in note
    plt.close(fig)
    r.outputs[:, 4] = 0.8  # nothing above 1 anywhere: no note
    r.initial_outputs = np.minimum(r.initial_outputs, 0.9)
    fig = plots.plot_outputs(r)
    assert "η > 1" not in " ".join(t.get_text() for t in fig.texts)
    assert not fig.axes[4].patches
    plt.close(fig)


def test_measured_outputs_warns_naming_a_missing_channel(result, shift):
    """Fig. 5 without a channel its dots need: drawn without them, and the warning names
    the channel (it used to drop the dots silently on any error)."""
    import dataclasses

    from shiftlab.control import plots

    channels = {k: v for k, v in shift.channels.items() if k != "engine_torque_Nm"}
    lacking = dataclasses.replace(shift, channels=channels)
    with pytest.warns(UserWarning, match="engine_torque_Nm"):
        assert plots.measured_outputs(result, lacking) is None
    with pytest.raises(AttributeError):  # not a shift at all: a real error, not hidden
        plots.measured_outputs(result, object())


def test_plot_inputs_legend_says_what_was_measured(result, shift):
    """Fig. 4's dots are not all measurements: the rate is a derivative and the clutch
    torque is pressure times gain; the legends say so, the title names the shift."""
    import matplotlib.pyplot as plt

    from shiftlab.control import plots

    fig = plots.plot_inputs(result, shift)
    labels = [[t.get_text() for t in a.get_legend().get_texts()] for a in fig.axes]
    assert labels[0][0] == "measured" and labels[1][0] == "d/dt of measured"
    assert labels[2][0].startswith("measured pressure × 45")
    assert all(lab[1:] == ["initial guess", "optimized"] for lab in labels)
    assert shift.name in fig._suptitle.get_text()
    assert fig.axes[-1].get_xlabel() == "time since shift command [s]"
    plt.close(fig)


def test_plot_plant_comparison_draws_the_shared_start_once():
    """Before the commands differ the baseline and optimized runs are one line; it is
    drawn (and named in the legend) once in grey instead of two blended ones."""
    import matplotlib.pyplot as plt

    from shiftlab.control import plots
    from shiftlab.plant import Commands, simulate_shift

    base = simulate_shift(t_before=0.1, t_after=0.6, dt=5e-4)
    c = Commands.nominal()
    later = Commands(time=c.time, offgoing_pressure_cmd_bar=c.offgoing_pressure_cmd_bar,
                     oncoming_pressure_cmd_bar=c.oncoming_pressure_cmd_bar * np.where(
                         c.time > 0.3, 1.2, 1.0), torque_reduction=c.torque_reduction)
    other = simulate_shift(commands=later, t_before=0.1, t_after=0.6, dt=5e-4)
    fig = plots.plot_plant_comparison([base], [other])
    texts = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert texts == ["both (baseline = optimized)", "baseline", "optimized"]
    assert "one plant shift" in fig._suptitle.get_text()
    plt.close(fig)


def test_evaluation_means_are_paired_over_variations_both_ran():
    """A variation the optimized commands fail on is left out of both means: identical
    commands then compare as identical (unpaired means read as -4.5 % overshoot)."""
    from shiftlab.control.plant_eval import change_pct, evaluate_commands
    from shiftlab.errors import SimulationError
    from shiftlab.plant import Commands

    calls = []

    def flaky(params):
        calls.append(params)
        if len(calls) == 1:
            raise SimulationError("the plant diverged (test)")
        return Commands.nominal()

    ev = evaluate_commands({"baseline": Commands.nominal(), "optimized": flaky}, n_shifts=4,
                           seed=5, sim_kw={"dt": 5e-4})
    assert ev["baseline"]["n_ok"] == 4 and ev["optimized"]["n_ok"] == 3
    assert ev["baseline"]["n_paired"] == ev["optimized"]["n_paired"] == 3
    assert ev["baseline"]["mean"] == ev["optimized"]["mean"]
    ch = change_pct(ev["baseline"]["mean"], ev["optimized"]["mean"])
    assert all(v in (0.0, None) for v in ch.values())
    assert "error" in ev["optimized"]["per_shift"][0]


def test_evaluation_never_reruns_the_plants_of_data_with_its_seed(monkeypatch):
    """`shiftlab plant --seed 0` and `shiftlab evaluate --seed 0` drew the same plant
    variations (the demo evaluated on its identification shifts' plants): evaluation has
    its own random stream."""
    import shiftlab.plant as sp
    from shiftlab.control.plant_eval import evaluate_commands
    from shiftlab.errors import SimulationError
    from shiftlab.plant.ensemble import _rngs

    seen = []

    def capture(params, commands, **kw):
        seen.append(params)
        raise SimulationError("not simulated (test)")

    monkeypatch.setattr(sp, "simulate_shift", capture)
    evaluate_commands({"baseline": sp.Commands.nominal()}, n_shifts=3, seed=0)
    data = [sp.draw_params(_rngs(0, i)[0]) for i in range(3)]
    assert len(seen) == 3
    for a, b in zip(seen, data, strict=True):
        assert a.fill_time_s != b.fill_time_s and a.vehicle_mass_kg != b.vehicle_mass_kg


def test_a_fit_dict_without_every_theta_is_refused_not_filled():
    """The API takes a result.json dict too: a θ missing from it was taken from the
    nominal θ; it is refused, as the CLI refuses the file."""
    from shiftlab.control.problem import theta_and_scales
    from shiftlab.errors import ModelError

    m = Combined()
    full = m.theta_to_dict(m.nominal_theta())
    th, _ = theta_and_scales({"model": "combined", "theta": full})
    assert th.shape == (38,)
    with pytest.raises(ModelError, match="lacks theta38"):
        theta_and_scales({"model": "combined", "theta": {k: v for k, v in full.items()
                                                         if k != "theta38"}})


def test_clutch_rate_limit_penalty_gradient(shift):
    """|ΔῩc1/Δt| ≤ clutch_rate_limit active on a wavy clutch profile: the penalty is
    positive and the knot gradient (model cost + penalty) matches central differences
    on knots where the penalty acts."""
    opts = ControlOptions(knot_spacing_s=0.05, plant_robust=False, clutch_rate_limit=0.5)
    p = ShiftControlProblem(Combined().nominal_theta(), shift, opts)
    x = p.x_from_profiles(*p.initial_profiles())
    n0 = p.n_knots[0]
    x[n0:] = np.clip(x[n0:] + 0.3 * np.sin(np.arange(x.size - n0)), 0, None)
    P, gP = p._clutch_rate_penalty(x)
    assert P > 0 and np.count_nonzero(gP) >= 4
    _, g = p.value_and_grad(x)
    idx = np.flatnonzero(gP)[:4]
    fd = central_difference(lambda v: p.value(x + np.eye(x.size)[idx].T @ v),
                            np.zeros(len(idx)), rel_step=1e-4)
    assert rel_error(g[idx], fd) <= 1e-6


def test_engine_torque_bound_penalty_gradient(problem):
    """A rate profile that drives Ῡf past its map-scaled bounds: cost_breakdown's
    engine_torque_penalty is positive and the knot gradient through the bound-violation
    output rows matches central differences."""
    rate, clutch = problem.initial_profiles()
    x = problem.x_from_profiles(rate + 2.0 * np.sin(8 * problem.tau), clutch)
    assert problem.cost_breakdown(x)["engine_torque_penalty"] > 0
    _, g = problem.value_and_grad(x)
    idx = [2, problem.n_knots[0] // 2, problem.n_knots[0] - 2]
    fd = central_difference(lambda v: problem.value(x + np.eye(x.size)[idx].T @ v),
                            np.zeros(len(idx)), rel_step=1e-4)
    assert rel_error(g[idx], fd) <= 1e-6


def test_two_shift_problem_gradient_knots_vs_fd():
    """A control problem over two shifts (mean cost over the shifts sharing one profile):
    its knot gradient matches central differences."""
    shifts = plant.ensemble(2, seed=3)
    p = ShiftControlProblem(Combined().nominal_theta(), shifts,
                            ControlOptions(knot_spacing_s=0.05, plant_robust=False))
    assert p.cost.n_experiments == 2
    _, J, err = knot_gradient_error(p)
    assert np.isfinite(J)
    assert err <= 1e-6
