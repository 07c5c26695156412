"""Canonical file format, validation errors, units, channel maps and resampling."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shiftlab.data import (
    ChannelMap,
    Experiment,
    convert,
    plausibility,
    read_experiment,
    read_experiments,
    resample,
    sidecar_path,
    write_ensemble,
    write_experiment,
)
from shiftlab.data.experiment import REQUIRED_COLUMNS
from shiftlab.data.units import canonical_unit
from shiftlab.errors import DataError
from synthetic import synthetic_shift


@pytest.fixture
def shift():
    e = synthetic_shift(noise=1.0, gear=True, seed=3)
    e.metadata.update({"true_params": {"k_s": 2000.0, "c_s": 18.5}, "seed": 3})
    return e


def _assert_same(a: Experiment, b: Experiment):
    assert np.array_equal(a.time, b.time)
    assert set(a.channels) == set(b.channels)
    for k in a.channels:
        assert np.array_equal(a[k], b[k]), k


# --- round trips ------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_round_trip_exact(tmp_path, shift, suffix):
    p = write_experiment(shift, tmp_path / f"s{suffix}")
    back = read_experiment(p)
    _assert_same(shift, back)
    assert back.name == shift.name
    assert back.metadata["true_params"] == {"k_s": 2000.0, "c_s": 18.5}
    assert back.metadata["command_time_s"] == 0.0
    assert back.metadata["source"] == str(p)


def test_sidecar_contents(tmp_path, shift):
    p = write_experiment(shift, tmp_path / "s.csv")
    side = json.loads(sidecar_path(p).read_text())
    assert side["name"] == shift.name
    assert side["units"]["engine_speed_rpm"] == "rpm"
    assert side["units"]["oncoming_pressure_bar"] == "bar"
    assert side["units"]["time_s"] == "s"
    assert side["metadata"]["seed"] == 3
    assert sidecar_path(p).name == "s.csv.json"


def test_sidecar_units_are_applied(tmp_path, shift):
    p = write_experiment(shift, tmp_path / "s.csv")
    side = json.loads(sidecar_path(p).read_text())
    side["units"]["oncoming_pressure_bar"] = "kPa"
    df = pd.read_csv(p)
    df["oncoming_pressure_bar"] *= 100.0
    df.to_csv(p, index=False, float_format="%.17g")
    sidecar_path(p).write_text(json.dumps(side))
    back = read_experiment(p)
    np.testing.assert_allclose(back["oncoming_pressure_bar"], shift["oncoming_pressure_bar"],
                               rtol=1e-12, atol=1e-12)


def test_overwrite_refused_then_allowed(tmp_path, shift):
    p = write_experiment(shift, tmp_path / "s.parquet")
    with pytest.raises(DataError, match="already exists.*overwrite=True"):
        write_experiment(shift, p)
    e2 = Experiment(shift.time, {k: v + 1 for k, v in shift.channels.items()},
                    shift.metadata, "other")
    write_experiment(e2, p, overwrite=True)
    assert read_experiment(p).name == "other"
    # no temporary files are left behind
    assert sorted(q.name for q in tmp_path.iterdir()) == ["s.parquet", "s.parquet.json"]


def test_write_ensemble_and_read_folder_and_glob(tmp_path):
    exps = [synthetic_shift(noise=1.0, seed=i, name=f"shift {i}") for i in range(3)]
    exps.append(synthetic_shift(noise=1.0, seed=9, name="shift 0"))  # duplicate name
    paths = write_ensemble(exps, tmp_path / "ens", format="parquet")
    assert len({p.name for p in paths}) == 4
    back = read_experiments(tmp_path / "ens")
    assert len(back) == 4
    assert len(read_experiments(str(tmp_path / "ens" / "*.parquet"))) == 4
    with pytest.raises(DataError, match="already exists"):
        write_ensemble(exps, tmp_path / "ens", format="parquet")
    by_name = {e.name: e for e in back}
    _assert_same(exps[1], by_name["shift 1"])


def test_format_from_suffix_required(tmp_path, shift):
    with pytest.raises(DataError, match="suffix"):
        write_experiment(shift, tmp_path / "s.txt")
    write_experiment(shift, tmp_path / "s.txt", format="csv")


def test_reading_does_not_modify_input(tmp_path, shift):
    p = write_experiment(shift, tmp_path / "s.csv")
    before = hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns
    read_experiment(p)
    assert (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns) == before


# --- bad inputs -------------------------------------------------------------------
def _csv(tmp_path, df: pd.DataFrame, name="bad.csv"):
    p = tmp_path / name
    df.to_csv(p, index=False, float_format="%.17g")
    return p


def _frame(n=50):
    e = synthetic_shift(noise=0.0)
    return e.to_frame()[list(REQUIRED_COLUMNS)].iloc[:n].copy()


def test_empty_file(tmp_path):
    p = tmp_path / "empty.csv"
    p.write_text("")
    with pytest.raises(DataError, match=r"empty\.csv.*empty"):
        read_experiment(p)


def test_header_only(tmp_path):
    p = tmp_path / "hdr.csv"
    p.write_text(",".join(REQUIRED_COLUMNS) + "\n")
    with pytest.raises(DataError, match=r"hdr\.csv.*no data rows"):
        read_experiment(p)


def test_one_sample(tmp_path):
    p = _csv(tmp_path, _frame(1), "one.csv")
    with pytest.raises(DataError, match=r"one\.csv.*only 1 sample"):
        read_experiment(p)


def test_missing_channel_suggests_closest(tmp_path):
    df = _frame().rename(columns={"turbine_speed_rpm": "turbine_sped_rpm"})
    p = _csv(tmp_path, df)
    with pytest.raises(DataError) as ei:
        read_experiment(p)
    msg = str(ei.value)
    assert "bad.csv" in msg and "`turbine_speed_rpm`" in msg
    assert "did you mean `turbine_sped_rpm`" in msg


def test_text_in_numeric_column(tmp_path):
    df = _frame().astype(object)
    df.loc[7, "propshaft_torque_Nm"] = "12,5"
    p = _csv(tmp_path, df)
    with pytest.raises(DataError) as ei:
        read_experiment(p)
    msg = str(ei.value)
    assert "bad.csv" in msg and "`propshaft_torque_Nm`" in msg
    assert "row 7 (line 9)" in msg and "'12,5'" in msg


@pytest.mark.parametrize("bad, word", [(np.nan, "NaN"), (np.inf, "infinite")])
def test_nan_inf_names_channel_and_rows(tmp_path, bad, word):
    df = _frame()
    df.loc[10:13, "engine_torque_Nm"] = bad
    p = _csv(tmp_path, df)
    with pytest.raises(DataError) as ei:
        read_experiment(p)
    msg = str(ei.value)
    assert "bad.csv" in msg and "`engine_torque_Nm`" in msg and word in msg
    assert "rows 10-13" in msg


@pytest.mark.parametrize("kind", ["duplicate", "backwards"])
def test_bad_timestamps(tmp_path, kind):
    df = _frame()
    df.loc[20, "time_s"] = df.loc[19, "time_s"] if kind == "duplicate" else 0.0 - 5.0
    p = _csv(tmp_path, df)
    with pytest.raises(DataError) as ei:
        read_experiment(p)
    msg = str(ei.value)
    assert "bad.csv" in msg and "`time_s`" in msg and "row 20" in msg
    assert ("repeats" if kind == "duplicate" else "goes back") in msg


def test_negative_pressure(tmp_path):
    df = _frame()
    df.loc[30, "offgoing_pressure_bar"] = -2.5
    p = _csv(tmp_path, df)
    with pytest.raises(DataError) as ei:
        read_experiment(p)
    msg = str(ei.value)
    assert "bad.csv" in msg and "`offgoing_pressure_bar`" in msg and "row 30" in msg
    read_experiment(p, check_plausibility=False)  # the escape hatch works


def test_speed_in_rad_s_declared_rpm(tmp_path):
    df = _frame()
    df["turbine_speed_rpm"] *= 2 * math.pi / 60
    p = _csv(tmp_path, df)
    with pytest.raises(DataError) as ei:
        read_experiment(p)
    msg = str(ei.value)
    assert "bad.csv" in msg and "`turbine_speed_rpm`" in msg and "rad/s" in msg


def test_all_speeds_in_rad_s(tmp_path):
    df = _frame()
    for c in ("engine_speed_rpm", "turbine_speed_rpm", "propshaft_speed_rpm"):
        df[c] *= 2 * math.pi / 60
    probs = plausibility(Experiment.from_frame(df))
    assert any("`engine_speed_rpm`" in p and "rad/s" in p for p in probs)


def test_pressure_in_kpa_declared_bar(tmp_path):
    df = _frame(None)
    df["oncoming_pressure_bar"] *= 100.0
    p = _csv(tmp_path, df)
    with pytest.raises(DataError, match=r"bad\.csv.*`oncoming_pressure_bar`.*kPa"):
        read_experiment(p)


@pytest.mark.parametrize("channel, factor, needles", [
    ("propshaft_torque_Nm", 1e-3, ("never exceeds", "kN*m")),  # kN*m declared N*m
    ("engine_torque_Nm", 1e-3, ("never exceeds", "kN*m")),
    ("propshaft_torque_Nm", 0.01, ("ratio 0.0211", "100x too small")),  # below any gear
    ("offgoing_pressure_bar", 0.1, ("too low", "MPa")),  # MPa declared bar
    ("oncoming_pressure_bar", 0.1, ("too low", "MPa")),
])
def test_unit_slips_below_the_upper_bounds(tmp_path, channel, factor, needles):
    """Values too small (or a ratio off) by a unit slip are named with the likely unit
    and where to declare it (here the canonical file's sidecar)."""
    df = _frame(None)
    df[channel] *= factor
    p = _csv(tmp_path, df)
    with pytest.raises(DataError) as ei:
        read_experiment(p)
    msg = str(ei.value)
    assert "bad.csv" in msg and f"`{channel}`" in msg, msg
    for n in needles:
        assert n in msg, msg
    if "MPa" in needles or "kN*m" in needles:
        assert f'"units": {{"{channel}": "{needles[-1]}"}}' in msg and "bad.csv.json" in msg


def test_pressure_that_does_not_follow_its_command(tmp_path):
    df = synthetic_shift().to_frame()
    df["offgoing_pressure_cmd_bar"] *= 6.0  # both peaks plausible alone (4, 24 bar)
    with pytest.raises(DataError, match=r"`offgoing_pressure_bar` peaks at 4 bar while its "
                       r"command `offgoing_pressure_cmd_bar` peaks at 24 bar \(ratio 0\.167\)"
                       r".*no unit slip explains the ratio"):  # 6x: not a decade
        read_experiment(_csv(tmp_path, df))
    # 3x, a command above what the line pressure delivers: accepted
    df["offgoing_pressure_cmd_bar"] = 3.0 * synthetic_shift().to_frame()["offgoing_pressure_bar"]
    read_experiment(_csv(tmp_path, df))


def test_pressure_floor_skips_an_on_coming_clutch_that_has_not_applied(tmp_path):
    """A window that ends in the torque phase holds no applied on-coming pressure: only
    the off-going clutch's peak is judged (the review's cut at 0.05-0.20 s was refused,
    with the advice to declare MPa)."""
    e = synthetic_shift()
    for end in (0.05, 0.10, 0.20):
        assert plausibility(e.slice(-0.5, end)) == [], end
    cut = e.slice(-0.5, 0.2)
    cut.channels["offgoing_pressure_bar"] = cut["offgoing_pressure_bar"] * 0.1
    assert any("`offgoing_pressure_bar` peaks at 0.4 bar, too low" in p
               for p in plausibility(cut))


def test_constant_torque_channel_is_not_judged():
    e = synthetic_shift()
    e.channels["propshaft_torque_Nm"] = np.zeros(e.time.size)  # no sensor: zero-filled
    assert not any("propshaft_torque_Nm" in p for p in plausibility(e))


def test_clutch_pressure_that_cannot_hold_the_engine_torque():
    e = synthetic_shift()
    e.channels["engine_torque_Nm"] = e["engine_torque_Nm"] * 5  # 925 N*m on a 4 bar peak
    probs = plausibility(e)
    assert any("`offgoing_pressure_bar`" in p and "to transmit" in p for p in probs), probs


def test_mapped_channel_unit_slip_names_the_file_channel():
    """A mapped file's problem names its channel and the [data] units line that fixes it:
    hPa declared as Pa (the walkthrough's MDF) reads the pressure 100x too small."""
    e = synthetic_shift(commands=False)
    e.channels["oncoming_pressure_bar"] = e["oncoming_pressure_bar"] * 0.01
    e.metadata["channel_sources"] = {"oncoming_pressure_bar": ["P_On", "Pa"]}
    (msg,) = plausibility(e)
    assert "100x too small" in msg and '`[data] units = { P_On = "hPa" }`' in msg, msg


def test_plant_data_keeps_a_margin_to_the_lower_bounds():
    """The plant's shifts (seeds, throttles 12-100 %, excited calibrations) and the test
    fixtures pass, each quantity at least 2x inside its bound (measured: torque ratio
    >= 1.6 against 0.1, engine peak >= 47 N*m against 1, pressure peak >= 10.9 bar
    (fixtures 4.0) against 2, engine torque / pressure peak <= 37 N*m/bar (fixtures 48)
    against 200, measured / command peak within 1.15 against 5)."""
    from shiftlab import plant
    from shiftlab.control.excitation import excited_ensemble
    from shiftlab.data import validate as v
    from synthetic import drive_log

    exps = [*plant.ensemble(3, seed=1), *excited_ensemble(6, seed=2, spread=1.0),
            synthetic_shift(noise=1.0, seed=3), drive_log()]
    for thr in (12.0, 100.0):
        exps += plant.ensemble(2, seed=4, params=plant.PlantParams(throttle_pct=thr))
    for e in exps:
        assert plausibility(e) == [], e.name
        eng = np.abs(e["engine_torque_Nm"]).max()
        ratio = np.abs(e["propshaft_torque_Nm"]).max() / eng
        assert ratio >= 2 * v.MIN_OUTPUT_TORQUE_RATIO and eng >= 2 * v.NEAR_ZERO_NM, e.name
        top = {c: e[c].max() for c in v.PRESSURE_COLUMNS if c in e and np.ptp(e[c]) > 0}
        for c, p in top.items():
            assert p >= 2 * v.MIN_APPLIED_PRESSURE_BAR, (e.name, c)
            assert eng / p <= v.MAX_CLUTCH_NM_PER_BAR / 2, (e.name, c)
        for m, c in zip(v.PRESSURE_COLUMNS[:2], v.PRESSURE_COLUMNS[2:], strict=True):
            if m in top and c in top:
                r = top[m] / top[c]
                assert max(r, 1 / r) <= v.PRESSURE_COMMAND_FACTOR / 2, (e.name, m)


def test_plausible_data_has_no_problems(shift):
    assert plausibility(shift) == []


def test_truncated_parquet(tmp_path, shift):
    p = write_experiment(shift, tmp_path / "t.parquet")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"t\.parquet.*truncated or corrupt"):
        read_experiment(p)


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match=r"nope\.csv: no such file"):
        read_experiment(tmp_path / "nope.csv")


def test_bad_sidecar(tmp_path, shift):
    p = write_experiment(shift, tmp_path / "s.csv")
    sidecar_path(p).write_text("{not json")
    with pytest.raises(DataError, match=r"s\.csv\.json.*not valid JSON"):
        read_experiment(p)


def test_write_refuses_non_finite(tmp_path, shift):
    shift.channels["engine_torque_Nm"][5] = np.nan
    with pytest.raises(DataError, match="`engine_torque_Nm`.*row 5"):
        write_experiment(shift, tmp_path / "s.csv")
    assert not (tmp_path / "s.csv").exists()


# --- units ------------------------------------------------------------------------
@pytest.mark.parametrize("value, unit, canon, expected", [
    (1.0, "rpm", "rpm", 1.0),
    (1.0, "1/min", "rpm", 1.0),
    (2 * math.pi, "rad/s", "rpm", 60.0),
    (1.0, "rev/s", "rpm", 60.0),
    (1.0, "Nm", "N*m", 1.0),
    (1.0, "N.m", "N*m", 1.0),
    (1.0, "N·m", "N*m", 1.0),
    (1.0, "lbf*ft", "N*m", 1.3558179483314004),
    (100.0, "kPa", "bar", 1.0),
    (1000.0, "hPa", "bar", 1.0),
    (1000.0, "mbar", "bar", 1.0),
    (1e5, "Pa", "bar", 1.0),
    (1.0, "MPa", "bar", 10.0),
    (14.503773773020923, "psi", "bar", 1.0),
    (1500.0, "ms", "s", 1.5),
    (1.0, "m/s", "km/h", 3.6),
    (1.0, "mph", "km/h", 1.609344),
])
def test_unit_table(value, unit, canon, expected):
    assert canonical_unit(unit) == canon
    assert convert(value, unit, canon) == pytest.approx(expected, rel=1e-12)
    assert convert(convert(value, unit, canon), canon, unit) == pytest.approx(value, rel=1e-12)


def test_percent_torque_needs_reference():
    assert convert(50.0, "%", "N*m", reference=400.0) == pytest.approx(200.0)
    assert convert(200.0, "N*m", "%", reference=400.0) == pytest.approx(50.0)
    with pytest.raises(DataError, match="reference"):
        convert(50.0, "%", "N*m")


def test_unknown_and_incompatible_units():
    with pytest.raises(DataError, match=r"unknown unit `kpaa`.*did you mean `kpa`"):
        convert(1.0, "kpaa", "bar")
    with pytest.raises(DataError, match="cannot convert `rpm`"):
        convert(1.0, "rpm", "bar")


@pytest.mark.parametrize("unit, needles", [
    # a known unit with a prefix added is *not* that unit: the hint says so and how far off
    ("kbar", ("not `bar`", "1000x too small")),
    ("daN*m", ("not `n*m`", "10x too small")),
    ("N*mm", ("not `n*m`", "1000x too large")),
    ("kpsi", ("not `psi`", "1000x too small")),
    # another close name: offered with its scale, never as if it were the same unit
    ("kgf*m", ("did you mean `kn*m`, 1 kn*m = 1000 N*m", "only if")),
    ("kpaa", ("did you mean `kpa`, 1 kpa = 0.01 bar", "only if")),
    ("barr", ("did you mean `bar`, the canonical unit", "only if")),
])
def test_unit_hints_say_the_scale(unit, needles):
    """A unit suggestion never proposes a unit of another scale unsaid (`hPa` was once
    answered with `pa`, which read the pressure 100x too small)."""
    with pytest.raises(DataError) as ei:
        convert(1.0, unit, "bar")
    for n in needles:
        assert n in str(ei.value), str(ei.value)
    with pytest.raises(DataError) as ei:  # so does a file's unit (as an MDF declares it)
        ChannelMap({"P_On": "oncoming_pressure_bar"}).apply(
            {"P_On": np.ones(3)}, {"P_On": unit}, source="log.mf4")
    assert "log.mf4" in str(ei.value) and needles[0] in str(ei.value)
    assert "did you mean `pa`" not in str(ei.value)


# --- channel map ------------------------------------------------------------------
def test_channel_map_aliases_and_units():
    n = 5
    chans = {
        "EngSpeed": np.full(n, 2000.0),
        "TransInputShaftSpeed": np.full(n, 200.0),  # rad/s (given in the map)
        "n_out": np.full(n, 15.0),  # rev/s (from the file unit)
        "PropShaftTorque [lbf*ft]": np.full(n, 100.0),  # unit in the header
        "ClutchPressure_Oncoming": np.full(n, 300.0),  # kPa from the file
        "Whatever": np.zeros(n),
    }
    cmap = ChannelMap({"TransInputShaftSpeed": ("turbine_speed_rpm", "rad/s")})
    m = cmap.apply(chans, {"n_out": "rev/s", "ClutchPressure_Oncoming": "kPa"})
    np.testing.assert_allclose(m.channels["engine_speed_rpm"], 2000.0)
    np.testing.assert_allclose(m.channels["turbine_speed_rpm"], 200.0 * 60 / (2 * math.pi))
    np.testing.assert_allclose(m.channels["propshaft_speed_rpm"], 900.0)
    np.testing.assert_allclose(m.channels["propshaft_torque_Nm"], 135.58179483314004)
    np.testing.assert_allclose(m.channels["oncoming_pressure_bar"], 3.0)
    assert m.unmapped == ["Whatever"]
    assert m.sources["turbine_speed_rpm"] == ("TransInputShaftSpeed", "rad/s")
    assert "engine_speed_rpm" in m.assumed  # no unit anywhere: rpm assumed


@pytest.mark.parametrize("name, canon", [
    ("EngSpeed", "engine_speed_rpm"), ("n_eng", "engine_speed_rpm"),
    ("TurbineSpeed", "turbine_speed_rpm"), ("OutputShaftSpeed", "propshaft_speed_rpm"),
    ("PropShaftTorque", "propshaft_torque_Nm"), ("EngTorque", "engine_torque_Nm"),
    ("ClutchPressure_Offgoing", "offgoing_pressure_bar"), ("engine speed", "engine_speed_rpm"),
    ("WheelSpeedFL", None),
    ("eng_speed", "engine_speed_rpm"), ("GEAR", "gear"), ("time", "time_s"),
])
def test_alias_resolution(name, canon):
    hit = ChannelMap().resolve(name)
    if canon is None:
        assert hit is None
    else:
        assert hit[0] == canon


def test_channel_map_errors():
    with pytest.raises(DataError, match=r"unknown channel `turbine_speed`.*did you mean"):
        ChannelMap({"X": ("turbine_speed", "rpm")})
    with pytest.raises(DataError, match="cannot convert"):
        ChannelMap({"X": ("turbine_speed_rpm", "bar")})
    with pytest.raises(DataError, match="both map to `engine_speed_rpm`"):
        ChannelMap().apply({"EngSpeed": np.ones(2), "n_eng": np.ones(2)})
    # an explicit entry wins over an alias
    m = ChannelMap({"n_eng": "engine_speed_rpm"}).apply(
        {"EngSpeed": np.ones(2), "n_eng": 2 * np.ones(2)})
    assert m.channels["engine_speed_rpm"][0] == 2.0 and "EngSpeed" in m.unmapped


def test_channel_map_dict_round_trip():
    cmap = ChannelMap({"A": ("engine_speed_rpm", "rad/s"), "B": "gear"},
                      reference_torque_Nm=450.0)
    assert ChannelMap.from_dict(cmap.to_dict()) == cmap


# --- resampling -------------------------------------------------------------------
def test_mixed_rate_resampling_antialias():
    t_fast = np.arange(0, 2001) / 1000.0
    t_slow = np.arange(0, 101) / 50.0
    low = np.sin(2 * np.pi * 2.0 * t_fast)
    tone = np.sin(2 * np.pi * 2.0 * t_fast) + np.cos(2 * np.pi * 200.0 * t_fast)
    slow = np.cos(2 * np.pi * 1.0 * t_slow)
    gear_t = np.array([0.0, 0.7, 1.3, 2.0])
    out = resample({
        "low": (t_fast, low), "tone": (t_fast, tone), "slow": (t_slow, slow),
        "gear": (gear_t, np.array([1.0, 2.0, 3.0, 3.0])),
    }, rate=100.0)
    g = out.time
    assert g[0] == 0.0 and g[-1] == 2.0 and g.size == 201
    inner = (g > 0.1) & (g < 1.9)
    np.testing.assert_allclose(out["low"][inner], np.sin(2 * np.pi * 2 * g[inner]), atol=1e-3)
    # the 200 Hz tone would alias onto 0 Hz at 100 Hz; after filtering it is gone
    np.testing.assert_allclose(out["tone"][inner], np.sin(2 * np.pi * 2 * g[inner]),
                               atol=1e-3)
    naive = np.interp(g, t_fast, tone)
    assert np.max(np.abs(naive - np.sin(2 * np.pi * 2 * g))) > 0.5  # why filtering matters
    np.testing.assert_allclose(out["slow"], np.cos(2 * np.pi * g), atol=3e-3)
    # gear: previous value, never interpolated
    assert set(np.unique(out["gear"])) == {1.0, 2.0, 3.0}
    assert out["gear"][np.searchsorted(g, 0.69)] == 1.0
    assert out["gear"][np.searchsorted(g, 0.7)] == 2.0


def test_commands_resampled_without_ringing():
    """A pressure command's steps come through a 200 -> 100 Hz resampling as steps: no
    filter overshoot (it read 1.36 bar before a 0 -> 4.5 bar fill step, 15.7 bar on a
    15 bar line), and a threshold crossing at the logged time; measurements are still
    anti-aliased."""
    t = np.arange(0, 401) / 200.0
    cmd = np.where(t < 1.005, 0.0, np.where(t < 1.1, 4.5, 1.2))
    off = np.where(t < 1.2, 15.0, 6.0)
    tone = np.cos(2 * np.pi * 90.0 * t)  # would alias at 100 Hz
    out = resample({"oncoming_pressure_cmd_bar": (t, cmd), "offgoing_pressure_cmd_bar": (t, off),
                    "engine_speed_rpm": (t, tone)}, rate=100.0)
    g = out.time
    on, of = out["oncoming_pressure_cmd_bar"], out["offgoing_pressure_cmd_bar"]
    assert on.min() >= 0.0 and on.max() <= 4.5 and of.min() >= 6.0 and of.max() <= 15.0
    np.testing.assert_array_equal(on[g < 1.0], 0.0)
    assert g[np.argmax(on > 1.0)] == pytest.approx(1.01)  # the first grid time after 1.005
    np.testing.assert_allclose(on, np.interp(g, t, cmd))
    assert np.max(np.abs(out["engine_speed_rpm"][10:-10])) < 0.05  # filtered, not aliased


def test_resample_experiment_keeps_metadata(shift):
    out = resample(shift, rate=50.0)
    assert out.is_uniform() and out.dt == pytest.approx(0.02)
    assert out.metadata["command_time_s"] == 0.0 and out.metadata["resample_rate_Hz"] == 50.0
    assert set(out["gear"]) <= {1.0, 2.0}


def test_resample_bad_rate(shift):
    with pytest.raises(DataError, match="`rate`"):
        resample(shift, rate=0.0)


@settings(max_examples=40, deadline=None)
@given(
    value=st.floats(-1e6, 1e6, allow_nan=False),
    n=st.integers(3, 400),
    fs=st.floats(5.0, 2000.0),
    rate=st.floats(5.0, 500.0),
    t0=st.floats(-10.0, 10.0),
)
def test_resample_properties(value, n, fs, rate, t0):
    t = t0 + np.arange(n) / fs
    if (t[-1] - t[0]) * rate < 2:
        return
    out = resample({"x": (t, np.full(n, value)), "gear": (t, np.full(n, 2.0))}, rate=rate)
    np.testing.assert_allclose(out["x"], value, rtol=1e-9, atol=1e-9)
    assert np.all(out["gear"] == 2.0)
    d = np.diff(out.time)
    np.testing.assert_allclose(d, 1.0 / rate, rtol=1e-9)
    assert out.time[0] >= t[0] - 1e-9 and out.time[-1] <= t[-1] + 1e-9


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data(), n=st.integers(2, 30), suffix=st.sampled_from([".csv", ".parquet"]))
def test_loader_round_trip_random(tmp_path, data, n, suffix):
    steps = data.draw(st.lists(st.floats(1e-6, 1e3), min_size=n - 1, max_size=n - 1))
    t = np.concatenate([[data.draw(st.floats(-1e6, 1e6))], steps]).cumsum()
    if not np.all(np.diff(t) > 0):
        return
    chans = {c: np.array(data.draw(st.lists(finite, min_size=n, max_size=n)))
             for c in REQUIRED_COLUMNS if c != "time_s"}
    e = Experiment(t, chans, {"x": data.draw(finite)}, "rnd")
    p = write_experiment(e, tmp_path / f"r{suffix}", overwrite=True)
    back = read_experiment(p, check_plausibility=False)
    _assert_same(e, back)
    assert back.metadata["x"] == e.metadata["x"]


# --- a shift file that gives no command time -------------------------------------------
def _table_without_command_time(tmp_path, exp, name="log.csv", clock_offset_s=0.5):
    """exp's channels as a plain table (no sidecar), its clock moved by clock_offset_s."""
    df = pd.DataFrame({"time_s": exp.time + clock_offset_s, **exp.channels})
    p = tmp_path / name
    df.to_csv(p, index=False)
    return p


@pytest.mark.parametrize("commands", [True, False])
def test_command_located_when_the_file_gives_none(tmp_path, commands):
    """A per-shift log whose clock starts at 0 (here: command at 0.5 s) and that has no
    sidecar got its command at t = 0 silently (no pre-command window); it is now placed at
    the fill start, from the pressure command or else the measured pressure, and said."""
    from shiftlab.data import load_shift_file

    exp = synthetic_shift(commands=commands, seed=1)
    p = _table_without_command_time(tmp_path, exp)
    with pytest.warns(UserWarning, match=r"log\.csv: no `command_time_s`.*placed at t = 0\.4"):
        got = load_shift_file(p)
    # the command's step lies between two samples; the measured pressure here is an ideal
    # step, which the rise rule's 10 Hz smoothing moves 40 ms early (on plant shifts,
    # whose pressure lags the command, it lands 18-22 ms late)
    assert got.command_time == pytest.approx(0.5, abs=0.011 if commands else 0.05)
    assert got.metadata["command_time_located"] and "command_time_source" in got.metadata
    assert got.time_from_command[0] == -got.command_time


def test_measured_pressure_noise_does_not_place_the_command(tmp_path):
    """With measured pressures only, noise around a residual pressure near the rise
    threshold crossed it early: the measured rise is the last one (the review's repro:
    0.28 bar residual, sigma 0.04 bar, fill at 0.8 s)."""
    from shiftlab.data import load_shift_file

    exp = synthetic_shift(commands=False, seed=4, t0=-0.8)
    rng = np.random.default_rng(0)
    ch = dict(exp.channels)
    pre = exp.time < 0
    ch["oncoming_pressure_bar"] = np.where(pre, 0.28 + 0.04 * rng.standard_normal(pre.size),
                                           ch["oncoming_pressure_bar"])
    p = _table_without_command_time(tmp_path, Experiment(exp.time, ch, {}, "x"), "noisy.csv",
                                    clock_offset_s=0.8)
    with pytest.warns(UserWarning, match="measured"):
        got = load_shift_file(p, check_plausibility=False)
    assert got.command_time == pytest.approx(0.8, abs=0.05)


def test_command_time_convention_and_sidecar_kept(tmp_path):
    """Time since the command (from before 0) and a sidecar's command time are kept as
    they are, with no warning; a drive log to be segmented is not located."""
    import warnings

    from shiftlab.data import load_shift_file

    exp = synthetic_shift(seed=2)
    p0 = _table_without_command_time(tmp_path, exp, "since.csv", clock_offset_s=0.0)
    p1 = tmp_path / "canon.csv"
    e1 = Experiment(exp.time + 7.0, exp.channels, {"command_time_s": 7.0}, "canon")
    write_experiment(e1, p1)
    p2 = _table_without_command_time(tmp_path, exp, "drive.csv", clock_offset_s=100.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_shift_file(p0).command_time == 0.0
        assert load_shift_file(p1).command_time == 7.0
        assert "command_time_s" not in load_shift_file(p2, locate=False).metadata


def test_record_without_a_fill_keeps_its_time_axis(tmp_path):
    """No on-coming pressure rise (model-simulated data, a step test): t = 0, with a
    warning that the command then has no samples before it."""
    from shiftlab.data import load_shift_file

    exp = synthetic_shift(seed=3)
    ch = dict(exp.channels)
    ch["oncoming_pressure_cmd_bar"] = np.zeros(exp.time.size)
    ch["oncoming_pressure_bar"] = np.full(exp.time.size, 0.1)
    p = _table_without_command_time(tmp_path, Experiment(exp.time, ch, {}, "x"), "flat.csv")
    with pytest.warns(UserWarning, match=r"flat\.csv: .*no on-coming fill was found.*t = 0"):
        got = load_shift_file(p, check_plausibility=False)
    assert got.command_time == 0.0 and "command_time_s" not in got.metadata


def test_a_map_of_a_canonical_files_column_is_refused_not_ignored(tmp_path):
    """`[data] units = { turbine_speed_rpm = "rad/s" }` on a file in the canonical format
    was ignored (rad/s values stored as rpm once plausibility was off): it is refused and
    says where the unit goes - the sidecar, whose unit is applied."""
    from shiftlab.data import load_shift_file, write_experiment
    from shiftlab.errors import ConfigError, DataError
    from shiftlab.plant import ensemble

    exp = ensemble(1, seed=0)[0]
    p = write_experiment(exp, tmp_path / "s.csv")
    df = pd.read_csv(p)
    df["turbine_speed_rpm"] *= 2 * np.pi / 60
    df.to_csv(p, index=False, float_format="%.17g")
    with pytest.raises(ConfigError, match="turbine_speed_rpm.*sidecar"):
        load_shift_file(p, channel_map={"turbine_speed_rpm": ["turbine_speed_rpm", "rad/s"]})
    with pytest.raises(DataError, match="canonical format.*sidecar"):
        load_shift_file(p)  # the plausibility hint points to the sidecar, not to [data]
    side = json.loads((tmp_path / "s.csv.json").read_text())
    side["units"] = {**side.get("units", {}), "turbine_speed_rpm": "rad/s"}
    (tmp_path / "s.csv.json").write_text(json.dumps(side))
    back = load_shift_file(p)
    np.testing.assert_allclose(back["turbine_speed_rpm"], exp["turbine_speed_rpm"], rtol=1e-6)


def test_canonical_files_accept_the_same_unit_spelled_otherwise_and_null_sidecar_fields(
        tmp_path):
    """`1/min` for an rpm column (or `Nm` for N*m) is the same unit: not a clash; a
    sidecar's null field is as if absent (it was a bare TypeError, a name "None")."""
    from shiftlab.data import load_shift_file, write_experiment
    from shiftlab.plant import ensemble

    exp = ensemble(1, seed=0)[0]
    p = write_experiment(exp, tmp_path / "s.csv")
    same = {"engine_speed_rpm": ["engine_speed_rpm", "1/min"],
            "engine_torque_Nm": ["engine_torque_Nm", "Nm"]}
    back = load_shift_file(p, channel_map=same)
    np.testing.assert_array_equal(back["engine_speed_rpm"], load_shift_file(p)["engine_speed_rpm"])
    side = json.loads((tmp_path / "s.csv.json").read_text())
    side.update(name=None, units=None)
    (tmp_path / "s.csv.json").write_text(json.dumps(side))
    assert load_shift_file(p).name == "s"


@pytest.mark.parametrize("rate", [20, 100, 1000])
def test_no_logging_glitch_in_plant_shifts(rate):
    """The glitch check (a run of up to 3 samples leaving both neighbours and coming
    back) never fires on the truth plant's shifts at 20-1000 Hz: its floors are 3x or
    more what the plant's sharpest features (the torque-phase V, the shaft mode) give."""
    from shiftlab.data.validate import GLITCH_FLOOR, GLITCH_MAX_RUN, glitch_floor, glitch_rows
    from shiftlab.plant import ensemble

    for e in ensemble(8, seed=21, rate=rate):
        for c in GLITCH_FLOOR:
            f = glitch_floor(c, e.dt) / 3
            assert glitch_rows(e[c], f, GLITCH_MAX_RUN[c]).size == 0, (rate, e.name, c)


def test_logging_glitches_are_refused_by_row(tmp_path):
    """A "not available" frame (8191.875 rpm) or a lost one read as 0 N*m, one or two
    samples long, wrecked a fit silently (engine-speed fit 90 -> 1 %); now named with
    the channel, row and time, in a table and in an MDF4 log (on the log's own samples:
    resampling smears them)."""
    from shiftlab.data import read_mdf, write_mdf

    exp = synthetic_shift()
    bad = exp.slice(-np.inf, np.inf)
    bad.channels["engine_speed_rpm"] = exp["engine_speed_rpm"].copy()
    bad.channels["engine_speed_rpm"][[40, 65]] = 8191.875
    f = write_experiment(bad, tmp_path / "na.csv")
    with pytest.raises(DataError, match=r"`engine_speed_rpm` jumps from .* to 8191\.88 and "
                                        r"back at row 40 \(line 42\).*\(and 1 more\)"):
        read_experiment(f)
    assert read_experiment(f, check_plausibility=False)["engine_speed_rpm"][40] == 8191.875
    lost = exp.slice(-np.inf, np.inf)
    lost.channels["propshaft_torque_Nm"] = exp["propshaft_torque_Nm"].copy()
    lost.channels["propshaft_torque_Nm"][50:52] = 0.0
    sigs = {c: (lost.time, lost[c], "") for c in lost.channels}
    with pytest.raises(DataError, match=r"lost\.mf4: channel `propshaft_torque_Nm` jumps "
                                        r"from .* to 0 and back at sample 50"):
        read_mdf(write_mdf(sigs, tmp_path / "lost.mf4"))


def test_glitch_rule_on_edge_cases():
    """Runs counted once each, with the normal samples between two glitches not taken for
    one; a fast-fill pulse on a measured pressure (3 samples) and a 20 ms engine-torque
    cut are physics, not glitches; a lost frame read as 0 is one at any level above a
    quarter of the floor."""
    from shiftlab.data.validate import glitch_problem, glitch_rows

    x = np.full(20, 100.0)
    x[[5, 6, 9]] = 1000.0
    assert glitch_rows(x, 300.0).tolist() == [5, 9]
    x = np.full(20, 100.0)
    x[[5, 7]] = 1000.0
    assert glitch_rows(x, 300.0).tolist() == [5, 7]
    t = np.arange(40) * 0.01
    fill = np.r_[np.zeros(10), [9.0, 9.0, 9.0], np.full(27, 2.0)]
    assert glitch_problem("oncoming_pressure_bar", fill, t) is None
    cut = np.full(40, 250.0)
    cut[10:12] = 20.0
    assert glitch_problem("engine_torque_Nm", cut, t) is None
    lost = np.full(40, 120.0)
    lost[10:12] = 0.0
    assert "jumps from 120 to 0 and back at row 10" in glitch_problem("engine_torque_Nm", lost, t)
