"""Measured-log paths: MDF4 with mixed rasters and units, user-named tables, drive-log
segmentation, and the whole chain log -> segments -> metrics."""

from __future__ import annotations

import gc
import json
import math

import numpy as np
import pandas as pd
import pytest

from shiftlab.data import (
    ChannelMap,
    load_shift_files,
    read_mdf,
    segment_upshifts,
    write_experiment,
    write_mdf,
)
from shiftlab.data.experiment import CANONICAL_COLUMNS
from shiftlab.data.segment import detect_upshifts
from shiftlab.errors import DataError
from shiftlab.metrics import shift_quality
from synthetic import drive_log, synthetic_shift

RPM_PER_RAD_S = 60 / (2 * math.pi)


def _vendor_signals(exp, fast=1000.0, slow=50.0):
    """The shift as a vendor logger would store it: own names, rasters and units."""
    tf = np.arange(round(exp.time[0] * fast), round(exp.time[-1] * fast) + 1) / fast
    ts = np.arange(round(exp.time[0] * slow), round(exp.time[-1] * slow) + 1) / slow

    def at(t, c):
        return np.interp(t, exp.time, exp[c])

    return {
        "EngSpeed": (tf, at(tf, "engine_speed_rpm"), "1/min"),
        "TransInputShaftSpeed": (tf, at(tf, "turbine_speed_rpm") / RPM_PER_RAD_S, "rad/s"),
        "OutputShaftSpeed": (tf, at(tf, "propshaft_speed_rpm") / RPM_PER_RAD_S, "rad/s"),
        "PropShaftTorque": (tf, at(tf, "propshaft_torque_Nm"), "Nm"),
        "EngTorque": (ts, at(ts, "engine_torque_Nm"), "N.m"),
        "ClutchPressure_Offgoing": (ts, at(ts, "offgoing_pressure_bar") * 100.0, "kPa"),
        "ClutchPressure_Oncoming": (ts, at(ts, "oncoming_pressure_bar") * 100.0, "kPa"),
        "CoolantTemp": (ts, np.full(ts.size, 90.0), "degC"),
    }


def test_mdf4_round_trip_mixed_rasters_and_units(tmp_path):
    exp = synthetic_shift(fs=1000.0, t0=-0.5, t1=1.5)
    p = write_mdf(_vendor_signals(exp), tmp_path / "log.mf4")
    back = read_mdf(p, rate=100.0)
    assert back.is_uniform() and back.dt == pytest.approx(0.01)
    assert back.time[0] == pytest.approx(-0.5) and back.time[-1] == pytest.approx(1.5)
    assert back.metadata["unmapped_channels"] == ["CoolantTemp"]
    assert back.metadata["channel_sources"]["turbine_speed_rpm"] == [
        "TransInputShaftSpeed", "rad/s"]
    ref = synthetic_shift(fs=100.0)
    inner = (back.time > -0.4) & (back.time < 1.4)
    # smooth channels come back on the 100 Hz grid in canonical units
    # (the ratio's kinks are rounded by the 40 Hz anti-alias filter: a few rpm)
    for c, tol in [("turbine_speed_rpm", 5.0), ("propshaft_speed_rpm", 0.5),
                   ("engine_speed_rpm", 5.0)]:
        np.testing.assert_allclose(back[c][inner], ref[c][inner], atol=tol, err_msg=c)
    # kPa -> bar; pressure steps are smoothed by the anti-alias filter but levels hold
    p_on = back["oncoming_pressure_bar"]
    assert p_on[back.time < -0.1].max() < 0.05
    assert p_on[back.time > 1.0].min() == pytest.approx(14.0, abs=0.05)
    # the metrics survive the trip through the logger format
    q, q_ref = shift_quality(back), shift_quality(ref)
    assert q.shift_time_s == pytest.approx(q_ref.shift_time_s, abs=0.02)
    assert q.torque_dip_Nm == pytest.approx(q_ref.torque_dip_Nm, abs=15.0)


def test_a_multi_raster_csv_reads_each_channel_at_its_own_samples(tmp_path):
    """A CSV export of a multi-raster log (the 50 Hz channels hold a value every 20th row
    of the 1000 Hz table, empty between) is refused with the advice to resample; with a
    rate it reads as the MDF4 log of the same samples does."""
    sig = _vendor_signals(synthetic_shift(fs=1000.0, t0=-0.5, t1=1.5))
    tf = sig["EngSpeed"][0]
    df = pd.DataFrame({"Time [s]": tf})
    for name, (t, x, unit) in sig.items():
        col = np.full(tf.size, np.nan)
        col[np.searchsorted(tf, t - 1e-9)] = x
        df[f"{name} [{unit}]"] = col
    p = tmp_path / "rasters.csv"
    df.to_csv(p, index=False, float_format="%.17g")
    with pytest.raises(DataError, match=r"`EngTorque \[N.m\]` holds a value in every 20th "
                                        r"row only.*`shiftlab import` does"):
        load_shift_files(p)
    [csv] = load_shift_files(p, rate=100.0)
    mdf = read_mdf(write_mdf(sig, tmp_path / "log.mf4"), rate=100.0)
    np.testing.assert_allclose(csv.time, mdf.time, rtol=0, atol=1e-12)
    for c in mdf.channels:
        np.testing.assert_allclose(csv[c], mdf[c], rtol=1e-9, atol=1e-9, err_msg=c)
    assert csv.metadata["raster_rates_Hz"]["EngTorque [N.m]"] == pytest.approx(50.0)
    assert "EngSpeed [1/min]" not in csv.metadata["raster_rates_Hz"]
    wrong = df.rename(columns={"ClutchPressure_Oncoming [kPa]": "ClutchPressure_Oncoming [bar]"})
    wrong.to_csv(p, index=False, float_format="%.17g")  # checked once resampled
    with pytest.raises(DataError, match=r"rasters.csv: `oncoming_pressure_bar` reaches 1400 "
                                        "bar.*look like kPa"):  # (the table, as a whole)
        load_shift_files(p, rate=100.0)
    ms = df.rename(columns={"Time [s]": "Time [ms]"})
    ms.to_csv(p, index=False, float_format="%.17g")  # its time checks see the file's steps
    with pytest.raises(DataError, match="rasters.csv: `time_s` spans 2 ms .*probably in s "
                                        "declared as ms"):
        load_shift_files(p, rate=100.0)
    cmd = df.copy()  # a pressure command logged on change (a value in every row of its
    cmd["p_cmd [bar]"] = np.nan  # ramps, none in its holds): held between its values
    rows = [0, *range(480, 501), *range(900, 906)]
    cmd.loc[rows, "p_cmd [bar]"] = np.r_[0.0, np.linspace(0.0, 5.0, 21), np.linspace(5, 2, 6)]
    cmd.to_csv(p, index=False, float_format="%.17g")
    [held] = load_shift_files(p, ChannelMap({"p_cmd": "oncoming_pressure_cmd_bar"}), rate=100.0)
    own_t, own_v = tf[rows], cmd.loc[rows, "p_cmd [bar]"].to_numpy()
    want = own_v[np.searchsorted(own_t, held.time + 1e-9, side="right") - 1]
    np.testing.assert_array_equal(held["oncoming_pressure_cmd_bar"], want)
    assert held.metadata["logged_on_change"] == ["p_cmd [bar]"]
    ramp = df.copy()  # a command at a steady slower rate (every 20th row): interpolated
    ramp["p_cmd [bar]"] = np.nan
    ramp.loc[::20, "p_cmd [bar]"] = np.linspace(0.0, 10.0, ramp.loc[::20].shape[0])
    ramp.to_csv(p, index=False, float_format="%.17g")
    [lin] = load_shift_files(p, ChannelMap({"p_cmd": "oncoming_pressure_cmd_bar"}), rate=100.0)
    want = np.interp(lin.time, tf[::20], ramp["p_cmd [bar]"].to_numpy()[::20])
    np.testing.assert_allclose(lin["oncoming_pressure_cmd_bar"], want, atol=1e-12)
    assert "p_cmd [bar]" in lin.metadata["raster_rates_Hz"]
    # import --segment: a stretch a slower or held channel has no samples for is left out
    two = pd.concat([df, df.assign(**{"Time [s]": df["Time [s]"] + 5.0})], ignore_index=True)
    two["Gear"] = np.nan
    two.loc[len(df) + 10, "Gear"] = 2.0  # the gear logged only in the second stretch
    two.to_csv(p, index=False, float_format="%.17g")
    from shiftlab.data.load import load_log_stretches

    with pytest.warns(UserWarning, match=r"its stretch -0.5..1.5 s is left out: channel "
                                         "`Gear` has too few samples there"):
        parts = load_log_stretches(p, rate=100.0)
    assert [e.metadata["stretch_s"] for e in parts] == [[4.5, 6.5]]
    df.loc[300:400, "EngTorque [N.m]"] = np.nan  # 0.1 s of one channel lost: not a raster
    df.to_csv(p, index=False, float_format="%.17g")
    with pytest.raises(DataError, match=r"`EngTorque \[N.m\]` \(read as `engine_torque_Nm`\) "
                                        "has a gap of 0.14 s"):
        load_shift_files(p, rate=100.0)


def test_mdf4_exact_for_canonical_experiment(tmp_path):
    exp = synthetic_shift(noise=1.0, gear=True)
    p = write_mdf(exp, tmp_path / "c.mf4")
    back = read_mdf(p, rate=100.0)
    for c in exp.channels:
        np.testing.assert_allclose(back[c], exp[c], rtol=0, atol=1e-9, err_msg=c)


def test_mdf4_channel_map_and_file_units(tmp_path):
    exp = synthetic_shift(fs=1000.0)
    sigs = _vendor_signals(exp)
    sigs["TurbSpd_raw"] = sigs.pop("TransInputShaftSpeed")
    p = write_mdf(sigs, tmp_path / "m.mf4")
    with pytest.raises(DataError) as ei:
        read_mdf(p)
    msg = str(ei.value)
    assert "m.mf4" in msg and "`turbine_speed_rpm`" in msg and "TurbSpd_raw" in msg
    # unit comes from the MDF channel (rad/s) when the map gives none
    back = read_mdf(p, ChannelMap({"TurbSpd_raw": ("turbine_speed_rpm", None)}))
    assert back["turbine_speed_rpm"].max() > 1500.0


def test_config_unit_over_the_files_is_named_when_it_fails(tmp_path):
    """A map unit replaces the unit the MDF declares (the file's can be wrong), on record;
    when the values then look implausible, the message says which unit was replaced."""
    exp = synthetic_shift(fs=1000.0)
    p = write_mdf(_vendor_signals(exp), tmp_path / "o.mf4")  # turbine speed in rad/s
    cmap = ChannelMap({"TransInputShaftSpeed": ("turbine_speed_rpm", "rpm")})
    with pytest.raises(DataError, match=r"the config's units replaced the file's "
                                        r"\(`TransInputShaftSpeed` `rad/s` by `rpm`\)"):
        read_mdf(p, cmap)
    back = read_mdf(p, cmap, check_plausibility=False)
    assert back.metadata["unit_overrides"] == {
        "TransInputShaftSpeed": {"file": "rad/s", "config": "rpm"}}


def test_mdf4_missing_unit_caught_by_plausibility(tmp_path):
    exp = synthetic_shift(fs=1000.0)
    sigs = _vendor_signals(exp)
    t, x, _ = sigs["TransInputShaftSpeed"]
    sigs["TransInputShaftSpeed"] = (t, x, "")  # rad/s values, no unit in the file
    p = write_mdf(sigs, tmp_path / "u.mf4")
    with pytest.raises(DataError, match=r"u\.mf4.*`turbine_speed_rpm`.*rad/s"):
        read_mdf(p)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # asammdf
@pytest.mark.parametrize("how", ["truncated", "garbage", "empty"])
def test_corrupt_mdf(tmp_path, how):
    p = write_mdf(synthetic_shift(), tmp_path / "bad.mf4")
    data = p.read_bytes()
    p.write_bytes({"truncated": data[: len(data) // 3], "garbage": b"not an mdf" * 50,
                   "empty": b""}[how])
    with pytest.raises(DataError, match=r"bad\.mf4"):
        read_mdf(p)
    gc.collect()  # asammdf's half-built reader complains in __del__; let it happen here


def test_mdf_gap_is_refused_not_interpolated(tmp_path):
    """A logging gap in an MDF channel is named (the CSV path refuses it too) instead of
    being resampled into invented samples; the gear, logged on change, may jump."""
    exp = synthetic_shift()
    keep = (exp.time < -0.1) | (exp.time > 0.2)  # 0.3 s lost
    sigs = {c: (exp.time[keep], exp[c][keep], "") for c in exp.channels}
    p = write_mdf(sigs, tmp_path / "gap.mf4")
    with pytest.raises(DataError, match=r"gap\.mf4: channel `engine_speed_rpm` has a gap of "
                                        r"0\.3\d* s at t = -0\.1"):
        read_mdf(p)
    geared = synthetic_shift(gear=True)
    sigs = {c: (geared.time, geared[c], "") for c in geared.channels}
    change = np.r_[0, np.flatnonzero(np.diff(geared["gear"])) + 1, geared.time.size - 1]
    sigs["gear"] = (geared.time[change], geared["gear"][change], "")  # logged on change
    back = read_mdf(write_mdf(sigs, tmp_path / "geared.mf4"))
    assert set(np.unique(back["gear"])) == {1.0, 2.0}


def _with_pauses(log, pauses):
    """``log`` with nothing logged in each (t0, t1) of ``pauses`` (a logger's pauses)."""
    keep = np.ones(log.time.size, bool)
    for a, b in pauses:
        keep &= ~((log.time > a) & (log.time < b))
    return type(log)(
        log.time[keep], {k: v[keep] for k, v in log.channels.items()}, {}, log.name)


def test_a_log_with_logging_gaps_is_segmented_stretch_by_stretch(tmp_path):
    """An event-triggered log (records around the shifts, nothing between): read as its
    stretches between the gaps (MDF4 and CSV alike), segmented and numbered through the
    log, the split said, a too-short stretch dropped by name; read whole, the gap is
    still refused (no samples invented across it)."""
    import json

    from typer.testing import CliRunner

    from shiftlab.cli import app
    from shiftlab.data.load import load_log_stretches
    from shiftlab.data.segment import segment_stretches, stretch_notes

    log = drive_log(shift_times=(5.0, 15.0, 25.0), gear=True, noise=1.0)
    gappy = _with_pauses(log, [(7.0, 13.0), (17.0, 17.05), (17.08, 23.0)])
    sigs = {c: (gappy.time, gappy[c], "") for c in gappy.channels}
    mdf = write_mdf(sigs, tmp_path / "events.mf4")
    with pytest.raises(DataError, match="gap of .* `shiftlab import --segment`"):
        read_mdf(mdf)
    csv = write_experiment(gappy, tmp_path / "events.csv")
    for path in (mdf, csv):
        parts = load_log_stretches(path, rate=100.0)
        spans = [p.metadata["stretch_s"] for p in parts]
        assert len(parts) == 3 and spans[0][0] == pytest.approx(0.0), spans
        assert spans[1] == pytest.approx([13.0, 17.0], abs=0.011)
        assert parts[0].metadata["dropped_stretches_s"] == [pytest.approx([17.05, 17.08],
                                                                          abs=0.011)]
        segs = segment_stretches(parts, before=0.5, after=1.5)
        stem = "events" if path.suffix == ".mf4" else "drive"  # (the CSV's sidecar name)
        assert [s.name for s in segs] == [f"{stem}_12_{k:03d}" for k in range(3)]
        assert [s.metadata["command_time_s"] for s in segs] == pytest.approx(
            [5.0, 15.0, 25.0], abs=1e-9)
        for s, (a, b) in zip(segs, spans, strict=True):  # each inside its own stretch
            assert a <= s.time[0] and s.time[-1] <= b
        note, dropped = stretch_notes(path, parts)
        assert "logging gaps split it into 3 stretches" in note and "dropped 1" in dropped
    r = CliRunner().invoke(app, ["import", str(mdf), "--out", str(tmp_path / "imp"),
                                 "--segment", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["shifts"] == 3 and any("3 stretches" in w for w in out["warnings"])
    side = json.loads((tmp_path / "imp" / "events_12_001.csv.json").read_text())
    assert side["metadata"]["stretch_s"] == pytest.approx([13.0, 17.0], abs=0.011)
    r = CliRunner().invoke(app, ["import", str(mdf), "--out", str(tmp_path / "whole")])
    assert r.exit_code == 1 and "import --segment" in r.stderr  # whole: refused
    # a gear logged on change does not end the last stretch at its last change, and a
    # channel that stops early ends the log there, said (it dropped shifts silently)
    change = np.r_[0, np.flatnonzero(np.diff(gappy["gear"])) + 1]
    onchange = dict(sigs, gear=(gappy.time[change], gappy["gear"][change], ""))
    parts = load_log_stretches(write_mdf(onchange, tmp_path / "onchange.mf4"))
    assert len(segment_stretches(parts, before=0.5, after=1.5)) == 3
    early = dict(sigs)
    keep = gappy.time < 20.0
    early["engine_torque_Nm"] = (gappy.time[keep], gappy["engine_torque_Nm"][keep], "")
    p = write_mdf(early, tmp_path / "early.mf4")
    parts = load_log_stretches(p)
    assert [q.metadata["stretch_s"][1] for q in parts] == pytest.approx([7.0, 17.0])  # not 25
    assert any("`engine_torque_Nm` is logged only from 0.000 to 17.080 s" in n
               for n in stretch_notes(p, parts))


def test_a_drive_log_is_not_taken_as_one_shift(tmp_path):
    """`import` without --segment says that a file holds several upshifts (it wrote one
    file of three); `optimize --shift` refuses it as `identify --train` does (its command
    would have been the last shift's)."""
    import json

    from typer.testing import CliRunner

    from shiftlab.cli import app

    f = write_experiment(drive_log(shift_times=(5.0, 15.0, 25.0), gear=True, noise=1.0),
                         tmp_path / "drive.csv")
    r = CliRunner().invoke(app, ["import", str(f), "--out", str(tmp_path / "imp"), "--json"])
    assert r.exit_code == 0, r.output
    assert any("holds 3 1-2 upshifts" in w and "--segment" in w
               for w in json.loads(r.stdout)["warnings"])
    from shiftlab.models import Combined

    m, fit = Combined(), tmp_path / "result.json"
    fit.write_text(json.dumps({"model": "combined",
                               "theta": m.theta_to_dict(m.nominal_theta())}))
    r = CliRunner().invoke(app, ["optimize", "--fit", str(fit), "--shift", str(f),
                                 "--out", str(tmp_path / "ctrl")])
    assert r.exit_code == 1 and "holds 3 1-2 upshifts" in r.stderr, r.output


def test_resampled_span_is_set_by_the_measured_channels(tmp_path):
    """A gear logged on change holds its last value to the log's end (its last sample,
    the 1->2 change, had ended the whole record there, so no shift was found after it);
    a channel that stops early is named in a warning (it silently cut shifts off a
    drive log); a table with a gap is not resampled across it, plausibility on or off."""
    log = drive_log(shift_times=(5.0, 15.0), gear=True, noise=1.0)
    sigs = {c: (log.time, log[c], "") for c in log.channels}
    change = np.r_[0, np.flatnonzero(np.diff(log["gear"])) + 1]
    sigs["gear"] = (log.time[change], log["gear"][change], "")  # no sample at the end
    back = read_mdf(write_mdf(sigs, tmp_path / "onchange.mf4"))
    assert back.time[-1] == pytest.approx(log.time[-1], abs=0.011)
    assert len(segment_upshifts(back)) == 2
    short = dict(sigs)
    short["vehicle_speed_kmh"] = (log.time[log.time < 8.0], np.full((log.time < 8.0).sum(),
                                                                    30.0), "km/h")
    with pytest.warns(UserWarning, match="channel `vehicle_speed_kmh` ends at t = 7.99"):
        cut = read_mdf(write_mdf(short, tmp_path / "short.mf4"))
    assert cut.time[-1] < 8.0
    import json

    from typer.testing import CliRunner

    from shiftlab.cli import app

    r = CliRunner().invoke(app, ["import", str(tmp_path / "short.mf4"), "--out",
                                 str(tmp_path / "imp"), "--json"])  # said in --json too
    assert r.exit_code == 0, r.output
    assert any("`vehicle_speed_kmh` ends at t = 7.99" in w
               for w in json.loads(r.stdout)["warnings"])
    gappy = _with_pauses(log, [(7.0, 13.0)])
    f = write_experiment(gappy, tmp_path / "gap.csv")
    with pytest.raises(DataError, match="gap of 6.* resampling would invent"):
        load_shift_files(f, rate=100.0, check_plausibility=False)


def test_logger_jitter_is_resampled_not_refused(tmp_path):
    """Time stamps with a CAN logger's jitter: ±2 ms at 100 Hz reads as it is; ±4 ms
    (steps 2-18 ms) is refused at the file's own rate, with the `[data] rate_hz` fix,
    and read when resampled (the fix the message gave was refused the same way)."""
    rng = np.random.default_rng(3)
    exp = synthetic_shift()

    def jittered(ms):
        t = exp.time + 1e-3 * rng.integers(-ms, ms + 1, exp.time.size)
        t[1:] = np.maximum(t[1:], t[:-1] + 1e-3)  # still increasing
        return write_experiment(type(exp)(t, dict(exp.channels), {}, "j"),
                                tmp_path / f"j{ms}.csv", overwrite=True)

    assert load_shift_files(jittered(2))[0].time.size == exp.time.size
    f = jittered(4)
    with pytest.raises(DataError, match=r"jitter by more than half a step.*\[data\] rate_hz"):
        load_shift_files(f)
    back = load_shift_files(f, rate=100.0)[0]
    assert np.allclose(np.diff(back.time), 0.01)


def test_pressure_commands_logged_on_change_are_held(tmp_path):
    """A command logged on change (samples only where it changes: a 0.2 s ramp, then a
    5 s hold) is held between its samples, exactly, in a log read whole and as stretches;
    its holds were taken for logging gaps (refused whole, chopped with --segment)."""
    from shiftlab.data.load import load_log_stretches
    from shiftlab.data.segment import segment_stretches

    log = drive_log(shift_times=(5.0, 15.0, 25.0), gear=True, noise=1.0)
    t = log.time

    def command(tt):
        return 2.0 + 6.0 * np.where(tt % 10 >= 5, np.clip((tt % 10 - 5.0) / 0.2, 0, 1), 0.0)

    c = command(t)
    change = np.r_[0, np.flatnonzero(np.diff(c)) + 1]
    sigs = {k: (t, log[k], "") for k in log.channels}
    sigs["oncoming_pressure_cmd_bar"] = (t[change], c[change], "bar")
    sigs["offgoing_pressure_cmd_bar"] = (t[change], 10.0 - c[change], "bar")
    p = write_mdf(sigs, tmp_path / "onchange_cmd.mf4")
    back = read_mdf(p, check_plausibility=False)
    assert back.time[-1] == pytest.approx(t[-1])
    np.testing.assert_allclose(back["oncoming_pressure_cmd_bar"], command(back.time), atol=1e-12)
    parts = load_log_stretches(p, check_plausibility=False)
    assert len(parts) == 1 and len(segment_stretches(parts)) == 3


def test_write_mdf_refuses_overwrite(tmp_path):
    p = write_mdf(synthetic_shift(), tmp_path / "a.mf4")
    with pytest.raises(DataError, match="already exists"):
        write_mdf(synthetic_shift(), p)


def test_user_csv_with_vendor_names_and_header_units(tmp_path):
    exp = synthetic_shift(noise=1.0)
    df = pd.DataFrame({
        "Time [ms]": exp.time * 1000.0,
        "EngSpeed [rpm]": exp["engine_speed_rpm"],
        "TurbineSpeed [rad/s]": exp["turbine_speed_rpm"] / RPM_PER_RAD_S,
        "n_out": exp["propshaft_speed_rpm"],
        "T_prop [Nm]": exp["propshaft_torque_Nm"],
        "EngTorque [%]": exp["engine_torque_Nm"] / 450.0 * 100.0,
        "p_off [kPa]": exp["offgoing_pressure_bar"] * 100.0,
        "p_on [psi]": exp["oncoming_pressure_bar"] * 14.503773773020923,
        "Comment": np.zeros(exp.time.size),
    })
    p = tmp_path / "vendor.csv"
    df.to_csv(p, index=False, float_format="%.17g")
    with pytest.raises(DataError, match="reference"):
        load_shift_files(p)
    cmap = ChannelMap(reference_torque_Nm=450.0)
    [back] = load_shift_files(p, cmap)
    np.testing.assert_allclose(back.time, exp.time, rtol=1e-12, atol=1e-12)
    for c in exp.channels:
        if c in back:
            np.testing.assert_allclose(back[c], exp[c], rtol=1e-12, atol=1e-9, err_msg=c)
    assert "Comment" in back.metadata["unmapped_channels"]
    [r50] = load_shift_files(p, cmap, rate=50.0)
    assert r50.dt == pytest.approx(0.02)
    assert r50.metadata["source_rate_Hz"] == pytest.approx(100.0)
    with pytest.warns(UserWarning, match="resampled to 400 Hz, but no measured channel is "
                                         "logged faster than 100 Hz"):
        load_shift_files(p, cmap, rate=400.0)


def _with_units_row(df, units, path, **kw):
    """``df`` written as a logger exports it: header, units row, data."""
    head = pd.DataFrame([units], columns=df.columns)
    pd.concat([head.astype(object), df.astype(object)]).to_csv(path, index=False, **kw)


def test_a_units_row_under_the_header_declares_the_units(tmp_path):
    """INCA/CANape-style CSV: a units row under the header converts each channel (the
    lines quoted in messages count it), a `-` cell declares none, a canonical file's
    units row converts like its sidecar and may not contradict it."""
    exp = synthetic_shift(noise=1.0)
    df = pd.DataFrame({
        "Time": exp.time, "EngSpeed": exp["engine_speed_rpm"],
        "TurbineSpeed": exp["turbine_speed_rpm"] / RPM_PER_RAD_S,
        "n_out": exp["propshaft_speed_rpm"], "T_prop": exp["propshaft_torque_Nm"],
        "EngTorque": exp["engine_torque_Nm"], "p_off": exp["offgoing_pressure_bar"] * 100.0,
        "p_on": exp["oncoming_pressure_bar"], "Counter": np.arange(exp.time.size)})
    units = ["s", "1/min", "rad/s", "rpm", "[Nm]", "N.m", "kPa", "bar", "1"]
    for sep, dec in ((",", "."), (";", ",")):
        p = tmp_path / "units_row.csv"
        _with_units_row(df.map(lambda v, d=dec: f"{v:.17g}".replace(".", d)), units, p,
                        sep=sep)
        assert ("0,5" in p.read_text()) == (dec == ",")  # (decimal commas under units)
        [back] = load_shift_files(p)
        for c in exp.channels:
            if c in back:
                np.testing.assert_allclose(back[c], exp[c], rtol=1e-12, atol=1e-9,
                                           err_msg=c)
        assert "turbine_speed_rpm" not in back.metadata.get("assumed_units", {})
    bad = df.astype(object)
    bad.loc[7, "EngSpeed"] = "ERR"
    _with_units_row(bad, units, p)
    with pytest.raises(DataError, match=r"`EngSpeed` has text 'ERR' at row 7 \(line 10\)"):
        load_shift_files(p)
    _with_units_row(df, ["s", "rpm", "rad/s", "rpm", "Nm", "Nm", "kPa", "bar", "sheep"], p)
    [back] = load_shift_files(p)  # an unknown unit on an unmapped channel does not matter
    assert "Counter" in back.metadata["unmapped_channels"]
    _with_units_row(df.rename(columns={"EngSpeed": "EngSpeed [rpm]"}), units, p)
    load_shift_files(p)  # rpm in the header, 1/min in the row: the same unit
    _with_units_row(df.rename(columns={"EngSpeed": "EngSpeed [rad/s]"}), units, p)
    with pytest.raises(DataError, match=r"`EngSpeed \[rad/s\]` is in `rad/s` by its header "
                                        "and in `1/min` by the file's units row"):
        load_shift_files(p)

    can = exp.to_frame()
    cu = ["kPa" if c == "oncoming_pressure_bar" else CANONICAL_COLUMNS.get(c, "-")
          for c in can.columns]
    can["oncoming_pressure_bar"] = can["oncoming_pressure_bar"] * 100.0
    q = tmp_path / "canonical.csv"
    _with_units_row(can, cu, q, float_format="%.17g")
    [back] = load_shift_files(q)
    np.testing.assert_allclose(back["oncoming_pressure_bar"], exp["oncoming_pressure_bar"],
                               rtol=1e-12, atol=1e-12)
    q.with_name(q.name + ".json").write_text(
        json.dumps({"units": {"oncoming_pressure_bar": "bar"}}))
    with pytest.raises(DataError, match="`oncoming_pressure_bar` is in `kPa` by the file's "
                                        "units row and in `bar` by its sidecar"):
        load_shift_files(q)


def test_a_turbine_faster_than_the_engine_is_a_unit_slip(tmp_path):
    """rad/s read as rev/s (2π too fast) is no decade slip, but a turbine 5.8× the
    engine is impossible: refused, naming the file channel to declare."""
    exp = synthetic_shift(noise=1.0)
    df = exp.to_frame().rename(columns={"turbine_speed_rpm": "TurbineSpeed"})
    df["TurbineSpeed"] = exp["turbine_speed_rpm"] / RPM_PER_RAD_S
    p = tmp_path / "revs.csv"
    df.to_csv(p, index=False)
    with pytest.raises(DataError, match=r"`turbine_speed_rpm` peaks at .* x "
                                        r"`engine_speed_rpm`'s .*\{ TurbineSpeed = \"unit\" \}"):
        load_shift_files(p, ChannelMap({"TurbineSpeed": ("turbine_speed_rpm", "rev/s")}))


def test_semicolon_decimal_comma_csv_reads_as_the_comma_one(tmp_path):
    """A CSV exported by a spreadsheet in a decimal-comma locale (';' between columns,
    ',' in the numbers) reads to the same numbers as the comma-separated file."""
    exp = synthetic_shift(noise=1.0)
    df = exp.to_frame()
    a = tmp_path / "comma.csv"
    df.to_csv(a, index=False, float_format="%.10g")
    b = tmp_path / "semicolon.csv"
    df.to_csv(b, index=False, sep=";", decimal=",", float_format="%.10g")
    assert ";" in b.read_text().splitlines()[1] and "," in b.read_text().splitlines()[1]
    [ea], [eb] = load_shift_files(a), load_shift_files(b)
    for c in ea.channels:
        np.testing.assert_array_equal(eb[c], ea[c], err_msg=c)
    np.testing.assert_array_equal(eb.time, ea.time)


def test_implausible_file_hint_is_actionable_from_the_cli(tmp_path):
    """The plausibility refusal names the TOML key that reads the file anyway, and the
    key works for `shiftlab import` (the CLI has no check_plausibility argument)."""
    import json

    from typer.testing import CliRunner

    from shiftlab.cli import app

    exp = synthetic_shift(noise=1.0)
    exp.channels["oncoming_pressure_bar"] = exp["oncoming_pressure_bar"] * 100.0  # kPa
    f = tmp_path / "kpa.csv"
    exp.to_frame().to_csv(f, index=False)
    run = CliRunner()
    r = run.invoke(app, ["import", str(f), "--out", str(tmp_path / "a")])
    assert r.exit_code == 1
    assert "`[data] check_plausibility = false` in the --config TOML" in r.output
    # and how to declare the unit: for a file in the canonical format, in its sidecar
    # (a `[data] units` entry does not apply to canonical columns, and is refused)
    assert "canonical format" in r.output and "kpa.csv.json" in r.output
    assert "[data] units = {" not in r.output
    assert "subtract 1.013" not in r.output  # kPa's negative noise is not a sign error
    cfg = tmp_path / "c.toml"
    cfg.write_text("[data]\ncheck_plausibility = false\n")
    r = run.invoke(app, ["import", str(f), "--out", str(tmp_path / "b"), "--config", str(cfg),
                         "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["shifts"] == 1


def test_missing_channel_hint_never_suggests_a_mapped_one(tmp_path):
    """A missing engine torque does not get 'did you mean PropShaftTorque?' when that
    channel is already the propshaft torque."""
    exp = synthetic_shift(noise=1.0)
    df = pd.DataFrame({"time_s": exp.time, "EngSpeed": exp["engine_speed_rpm"],
                       "TurbineSpeed": exp["turbine_speed_rpm"],
                       "OutputShaftSpeed": exp["propshaft_speed_rpm"],
                       "PropShaftTorque": exp["propshaft_torque_Nm"]})
    p = tmp_path / "no_eng.csv"
    df.to_csv(p, index=False)
    with pytest.raises(DataError, match="engine_torque_Nm") as e:
        load_shift_files(p)
    assert "did you mean `PropShaftTorque`" not in str(e.value)
    assert "[data.channel_map]" in str(e.value)


def test_load_dispatch_over_a_folder(tmp_path):
    exp = synthetic_shift(noise=1.0)
    write_experiment(exp, tmp_path / "a.csv")
    write_experiment(exp, tmp_path / "b.parquet")
    write_mdf(exp, tmp_path / "c.mf4")
    out = load_shift_files(tmp_path)
    assert [e.name for e in out] == ["synthetic", "synthetic", "c"]
    assert np.array_equal(out[0]["turbine_speed_rpm"], exp["turbine_speed_rpm"])
    assert np.array_equal(out[1]["turbine_speed_rpm"], exp["turbine_speed_rpm"])
    (tmp_path / "d.txt").write_text("x")
    with pytest.raises(DataError, match=r"d\.txt.*unsupported"):
        load_shift_files(tmp_path / "d.txt")


@pytest.mark.parametrize("gear", [True, False])
def test_segmentation_finds_three_upshifts(gear):
    log = drive_log(shift_times=(5.0, 15.0, 25.0), gear=gear, noise=1.0)
    segs = segment_upshifts(log, before=0.5, after=1.5)
    assert len(segs) == 3
    tol = 1e-9 if gear else 0.02
    for k, (s, tc) in enumerate(zip(segs, (5.0, 15.0, 25.0), strict=True)):
        assert s.metadata["event_index"] == k
        assert s.metadata["command_time_s"] == pytest.approx(tc, abs=tol)
        assert s.metadata["detection"] == ("gear" if gear else "ratio")
        # absolute time kept, window around the command
        assert s.time[0] == pytest.approx(s.metadata["command_time_s"] - 0.5, abs=0.011)
        assert s.time[-1] == pytest.approx(s.metadata["command_time_s"] + 1.5, abs=0.011)


def test_segmentation_ignores_downshifts_and_other_gears():
    log = drive_log(shift_times=(5.0, 15.0), gear=False, noise=1.0)
    up, how = detect_upshifts(log, 1, 2)
    assert how == "ratio" and up.size == 2  # the 2-1 downshifts are not counted
    down, _ = detect_upshifts(log, 2, 1)  # the same rule finds them when asked
    assert down.size == 2 and np.all(down > up)
    assert detect_upshifts(log, 2, 3)[0].size == 0


def test_overlapping_windows_are_named(tmp_path):
    """A window long enough to hold the next upshift's command says so (metadata, one
    warning line per overlap in `shiftlab import`), instead of passing it on unremarked."""
    import json

    from typer.testing import CliRunner

    from shiftlab.cli import app
    from shiftlab.data import write_experiment
    from shiftlab.data.segment import overlap_warnings

    log = drive_log(shift_times=(5.0, 15.0), gear=True, noise=1.0)
    segs = segment_upshifts(log, before=0.5, after=11.0)
    assert [s.metadata["overlaps"] for s in segs] == [["drive_12_001"], []]
    w, *cut = overlap_warnings(segs)
    assert w.startswith("drive_12_000: its window also holds (part of) the shift of "
                        "drive_12_001, its command +10 s away") and "--before/--after" in w
    assert cut == []
    # a window that runs past the log's start is said too
    early = segment_upshifts(log, before=5.0 - float(log.time[0]) + 0.5, after=1.5)
    assert any(x.startswith("drive_12_000: its window") and "cut by the log" in x
               for x in overlap_warnings(early))
    assert overlap_warnings(segment_upshifts(log, before=0.5, after=1.5)) == []
    # a window that starts within a shift's span after another command holds that
    # shift's inertia phase and sync (identify then finds two upshifts): named as well
    near = segment_upshifts(log, before=10.5, after=1.5)
    assert near[1].metadata["overlaps"] == ["drive_12_000"]
    f = write_experiment(log, tmp_path / "drive.csv")
    r = CliRunner().invoke(app, ["import", str(f), "--out", str(tmp_path / "imp"),
                                 "--segment", "--after", "11", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["warnings"] == [w, *cut]


def test_segments_feed_the_metrics(tmp_path):
    # one long MDF log with three shifts built from the synthetic shift shape
    pieces, t_all = [], []
    for k, tc in enumerate((3.0, 8.0, 13.0)):
        s = synthetic_shift(fs=100.0, t0=-2.0, t1=2.99, noise=1.0, seed=k, gear=True)
        pieces.append(s)
        t_all.append(s.time + tc)
    chans = {c: np.concatenate([p[c] for p in pieces]) for c in pieces[0].channels}
    t = np.concatenate(t_all)
    sigs = {c: (t, v, "") for c, v in chans.items()}
    p = write_mdf(sigs, tmp_path / "drive.mf4")
    log = read_mdf(p, rate=100.0)
    segs = segment_upshifts(log, before=0.5, after=1.5)
    assert [round(s.metadata["command_time_s"], 6) for s in segs] == [3.0, 8.0, 13.0]
    qs = [shift_quality(s) for s in segs]
    for q, tc in zip(qs, (3.0, 8.0, 13.0), strict=True):
        assert q.command_time_s == pytest.approx(tc)
        assert q.shift_time_s == pytest.approx(0.61, abs=0.03)


def test_a_stuck_model_input_is_said(tmp_path):
    """An input logged constant over a shift (a stale engine-torque frame) was fitted
    without a word: the fit's warnings name the input and the shift."""
    import warnings

    from shiftlab import plant
    from shiftlab.identify import IdentificationProblem
    from shiftlab.models import TorqueConverter

    ex = plant.ensemble(2, seed=0)
    ex[1].channels["engine_torque_Nm"] = np.full(ex[1].time.size, 180.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob = IdentificationProblem(TorqueConverter(), ex)
    assert len(prob.notes) == 1 and prob.notes[0].startswith(
        "input `engine_torque` is constant over shift_001 (1 of 2 shifts): a stale frame or a "
        "dead sensor?")
