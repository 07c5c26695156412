"""Shift-quality metrics on synthetic signals with known answers, and the channel plot."""

from __future__ import annotations

import math

import numpy as np
import pytest
from matplotlib.figure import Figure
from scipy import signal

from shiftlab.data import Experiment
from shiftlab.errors import DataError
from shiftlab.metrics import (
    METRIC_NAMES,
    ShiftQuality,
    resolve_command_time,
    shift_quality,
    summarize,
    vehicle_motion,
    wd_sos,
)
from shiftlab.report.figures import plot_experiment
from synthetic import FINAL_DRIVE, R1, R2, WHEEL_RADIUS, expected_times, synthetic_shift


def test_metric_names_are_stable():
    for k in ("torque_dip_Nm", "peak_jerk_m_s3", "rms_jerk_m_s3", "vdv_m_s175",
              "shift_time_s", "clutch_energy_J"):
        assert k in METRIC_NAMES
    q = shift_quality(synthetic_shift())
    d = q.to_dict()
    assert set(METRIC_NAMES) <= set(d) and "command_time_s" in d
    assert isinstance(d["notes"], str)


@pytest.mark.parametrize("dip", [120.0, 160.0, 230.0])
def test_torque_dip_known_depth(dip):
    q = shift_quality(synthetic_shift(fs=1000.0, dip=dip))
    assert q.torque_dip_Nm == pytest.approx(dip, abs=1e-9)
    assert q.torque_pre_Nm == pytest.approx(390.0)


def test_overshoot_known():
    q = shift_quality(synthetic_shift(fs=1000.0, overshoot=55.0, t1=2.5))
    assert q.overshoot_Nm == pytest.approx(55.0, abs=0.01)
    assert q.torque_post_Nm == pytest.approx(300.0, abs=0.01)


def test_phase_times_follow_the_rules():
    fs = 1000.0
    q = shift_quality(synthetic_shift(fs=fs, fill=0.17, torque_phase=0.10, inertia=0.40))
    sync, leave = expected_times(0.17, 0.10, 0.40)
    dt = 1 / fs
    assert q.shift_time_s == pytest.approx(sync, abs=2 * dt)
    assert q.torque_phase_end_s == pytest.approx(leave, abs=2 * dt)
    # on-coming ramp 0.9 -> 7 bar over the torque phase crosses 1.0 bar 0.1/6.1 of the way
    # (the zero-phase 10 Hz low-pass rounds the ramp's corner, a little earlier)
    assert q.fill_time_s == pytest.approx(0.17 + 0.10 * 0.1 / 6.1, abs=0.015)
    total = q.fill_time_s + q.torque_phase_s + q.inertia_phase_s
    assert total == pytest.approx(q.shift_time_s, abs=1e-12)
    assert not q.flare and not q.tie_up


def test_noise_does_not_move_the_phases_much():
    clean = shift_quality(synthetic_shift())
    noisy = shift_quality(synthetic_shift(noise=1.0, seed=5))
    assert noisy.shift_time_s == pytest.approx(clean.shift_time_s, abs=0.03)
    assert noisy.fill_time_s == pytest.approx(clean.fill_time_s, abs=0.02)
    assert noisy.torque_dip_Nm == pytest.approx(clean.torque_dip_Nm, abs=20.0)


def test_fill_end_from_torque_when_no_pressure():
    e = synthetic_shift(fs=1000.0)
    del e.channels["oncoming_pressure_bar"]
    q = shift_quality(e)
    # torque falls 5 % of 390 N*m = 19.5 N*m of the 160 N*m dip: 0.12 * 19.5 / 160 s late
    assert q.fill_time_s == pytest.approx(0.15 + 0.12 * 19.5 / 160, abs=0.005)
    assert any("propshaft-torque fall" in n for n in q.notes)


def test_jerk_of_known_acceleration_ramp():
    fs = 100.0
    t = np.arange(0, 301) / fs
    j0 = 4.0  # m/s^3 between 1 s and 2 s, constant acceleration elsewhere
    a = 0.5 + j0 * np.clip(t - 1.0, 0.0, 1.0)
    v = 8.0 + np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) / fs)])
    n_p = v / WHEEL_RADIUS * FINAL_DRIVE * 60 / (2 * np.pi)
    v_out, a_out, j_out = vehicle_motion(t, n_p, FINAL_DRIVE, WHEEL_RADIUS, filter_hz=10.0)
    mid = (t > 1.3) & (t < 1.7)
    np.testing.assert_allclose(j_out[mid], j0, rtol=1e-3)
    np.testing.assert_allclose(a_out[mid], a[mid], rtol=1e-3)
    flat = (t > 0.3) & (t < 0.7)
    np.testing.assert_allclose(j_out[flat], 0.0, atol=1e-2)
    assert np.max(np.abs(j_out[(t > 0.2) & (t < 2.8)])) == pytest.approx(j0, rel=0.1)


def test_shift_quality_jerk_matches_torque_ramp():
    # vehicle acceleration follows T_s: jerk in the torque phase = dT/dt i_fd / (r_w m)
    fs = 1000.0
    q = shift_quality(synthetic_shift(fs=fs, dip=160.0, overshoot=0.0), filter_hz=10.0)
    slope = 160.0 / 0.12 * FINAL_DRIVE / (WHEEL_RADIUS * 1685.0)
    assert q.peak_jerk_m_s3 == pytest.approx(slope, rel=0.25)
    assert 0 < q.rms_jerk_m_s3 < q.peak_jerk_m_s3


def test_jerk_from_vehicle_speed_channel():
    e = synthetic_shift(fs=1000.0, overshoot=0.0)
    qp = shift_quality(e)
    qv = shift_quality(e, jerk_source="vehicle_speed")
    # the synthetic propshaft speed is the vehicle speed times a constant: same answer
    assert qv.peak_jerk_m_s3 == pytest.approx(qp.peak_jerk_m_s3, rel=1e-6)
    with pytest.raises(DataError, match="jerk_source"):
        shift_quality(e, jerk_source="wheel")


def test_wd_weighting_matches_iso_table():
    # ISO 2631-1 Table 3, Wd: 0.5 Hz 0.853, 1 Hz 1.011, 2 Hz 0.890, 4 Hz 0.512, 8 Hz 0.253
    f = np.array([0.5, 1.0, 2.0, 4.0, 8.0])
    _, h = signal.sosfreqz(wd_sos(1000.0), worN=f, fs=1000.0)
    np.testing.assert_allclose(np.abs(h), [0.853, 1.011, 0.890, 0.512, 0.253], atol=0.005)


def test_vdv_scales_with_amplitude_and_is_zero_without_change():
    base = shift_quality(synthetic_shift(dip=100.0, overshoot=0.0, t_inertia=290.0,
                                         t_post=290.0))
    big = shift_quality(synthetic_shift(dip=200.0, overshoot=0.0, t_inertia=180.0,
                                        t_post=180.0, t_pre=490.0))
    assert 0 < base.vdv_m_s175 < big.vdv_m_s175
    flat = shift_quality(synthetic_shift(dip=0.0, overshoot=0.0, t_inertia=390.0,
                                         t_post=390.0))
    assert flat.vdv_m_s175 == pytest.approx(0.0, abs=1e-3)
    assert flat.torque_dip_Nm == pytest.approx(0.0, abs=1e-9)


def test_clutch_energy_from_true_signals():
    e = synthetic_shift(fs=1000.0)
    t = e.time
    on = (t >= 0.3) & (t < 0.6)
    ts = {
        "clutch1_torque_Nm": np.where(t < 0.27, 100.0, 0.0),
        "clutch1_slip_rad_s": np.zeros(t.size),
        "clutch2_torque_Nm": np.where(on, 200.0, 0.0),
        "clutch2_slip_rad_s": np.where(on, -50.0, 0.0),  # sign does not matter
    }
    q = shift_quality(e, true_signals=ts)
    assert q.clutch_energy_J == pytest.approx(200.0 * 50.0 * 0.3, rel=0.01)
    assert q.clutch1_energy_J == 0.0
    # the truth plant's names, on a finer grid of its own
    tf = np.arange(0, 20001) * 1e-4 - 0.5
    onf = (tf >= 0.3) & (tf < 0.6)
    plant_style = {
        "time_s": tf,
        "offgoing_clutch_torque_Nm": np.zeros(tf.size),
        "offgoing_slip_rad_s": np.zeros(tf.size),
        "oncoming_clutch_torque_Nm": np.where(onf, 200.0, 0.0),
        "oncoming_slip_rad_s": np.where(onf, 50.0, 0.0),
        "turbine_torque_Nm": np.full(tf.size, 390.0 / R1),
    }
    qp = shift_quality(e, true_signals=plant_style)
    assert qp.clutch_energy_J == pytest.approx(3000.0, rel=1e-3)
    q0 = shift_quality(e)
    assert math.isnan(q0.clutch_energy_J) and any("clutch energy" in n for n in q0.notes)


def test_flare_and_tie_up_flags():
    assert shift_quality(synthetic_shift(flare_rpm=150.0)).flare
    assert not shift_quality(synthetic_shift(flare_rpm=20.0)).flare
    # torque falls below R2 * T_t: clutches fight each other (tie-up)
    tied = shift_quality(synthetic_shift(dip=390.0 * (1 - R2 / R1) + 60.0))
    assert tied.tie_up
    ideal = shift_quality(synthetic_shift(dip=390.0 * (1 - R2 / R1) - 5.0))
    assert not ideal.tie_up


def test_command_time_resolution():
    e = synthetic_shift()
    assert resolve_command_time(e) == 0.0
    e.metadata.pop("command_time_s")
    assert resolve_command_time(e) == 0.0  # time axis contains 0
    shifted = Experiment(e.time + 10.0, e.channels, {}, "late")
    # the loader's rule (the pressure command's 1 bar crossing, interpolated between the
    # samples around its step at 10.0 s), within a sample
    with pytest.warns(UserWarning, match="placed at t = 9.99"):
        assert resolve_command_time(shifted) == pytest.approx(10.0, abs=0.01)
    assert resolve_command_time(shifted, 10.5) == 10.5
    with pytest.raises(DataError, match="outside the record"):
        resolve_command_time(shifted, 99.0)
    with pytest.warns(UserWarning):
        q = shift_quality(shifted)
    assert q.command_time_s == pytest.approx(10.0, abs=0.01)
    assert q.shift_time_s == pytest.approx(shift_quality(e).shift_time_s, abs=0.01)


def test_no_sync_gives_nan_and_a_note():
    e = synthetic_shift(t1=0.4)  # ends inside the inertia phase
    q = shift_quality(e)
    assert math.isnan(q.shift_time_s) and math.isnan(q.overshoot_Nm)
    assert any("no synchronisation" in n for n in q.notes)
    assert np.isfinite(q.torque_dip_Nm)


def test_summarize():
    qs = [shift_quality(synthetic_shift(dip=d)) for d in (120.0, 160.0, 200.0)]
    s = summarize(qs)
    assert s["torque_dip_Nm"]["mean"] == pytest.approx(160.0)
    assert s["torque_dip_Nm"]["std"] == pytest.approx(40.0)
    assert s["torque_dip_Nm"]["n"] == 3
    assert s["clutch_energy_J"]["n"] == 0 and math.isnan(s["clutch_energy_J"]["mean"])
    assert s["flare"]["mean"] == 0.0
    assert isinstance(qs[0], ShiftQuality)


def test_plot_experiment_overlay():
    a = synthetic_shift(name="a")
    b = synthetic_shift(noise=1.0, name="b")
    fig = plot_experiment([a, b], labels=["train", "validation"],
                          styles=[{"linestyle": ":"}, {"linestyle": "-"}])
    assert isinstance(fig, Figure)
    axes = fig.axes
    assert len(axes) == 3
    assert [ax.get_ylabel() for ax in axes] == ["speed [rpm]", "torque [N·m]",
                                                "pressure [bar]"]
    assert len(axes[0].lines) == 6  # 3 speeds x 2 experiments
    fig.canvas.draw()  # renders with the Agg canvas, no pyplot needed


def test_plot_experiment_subset_and_errors():
    e = synthetic_shift()
    fig = plot_experiment(e, channels=["turbine_speed_rpm", "propshaft_torque_Nm"])
    assert len(fig.axes) == 2
    with pytest.raises(DataError, match="did you mean `turbine_speed_rpm`"):
        plot_experiment(e, channels=["turbine_sped_rpm"])
    with pytest.raises(DataError, match="labels"):
        plot_experiment([e, e], labels=["only one"])


def test_plot_experiment_ensemble_axis_and_styles():
    """An ensemble (more than 4 shifts) is drawn solid throughout: its legend has one entry
    per channel, so line styles cycling per shift would be unexplained; the time axis
    says it is time from the shift command (what is plotted), for one shift too."""
    exps = [synthetic_shift(noise=0.5, seed=i, name=f"s{i}") for i in range(5)]
    fig = plot_experiment(exps)
    assert {ln.get_linestyle() for a in fig.axes for ln in a.lines} == {"-"}
    assert fig.axes[-1].get_xlabel() == "time since shift command [s]"
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == [
        "engine_speed_rpm", "turbine_speed_rpm", "propshaft_speed_rpm"]
    fig = plot_experiment(exps[:2])  # up to 4: one style each, named in the legend
    assert {ln.get_linestyle() for ln in fig.axes[0].lines} == {"-", ":"}
    assert "engine_speed_rpm (s1)" in [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
