"""Physics sanity, accuracy and API tests of the truth plant (shiftlab.plant)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from shiftlab import ConfigError, DataError, Experiment
from shiftlab.data import REQUIRED_COLUMNS
from shiftlab.plant import (
    PARAM_INFO,
    Commands,
    PlantParams,
    SensorModel,
    draw_params,
    ensemble,
    ensemble_trajectories,
    shift_phases,
    simulate_shift,
)
from shiftlab.plant.tables import FTLB_TO_NM, K_TABLE, SR_TABLE, TR_TABLE


@pytest.fixture(scope="module")
def nom():
    return simulate_shift()


def _at(tr, name, t):
    return float(np.interp(t, tr.time, tr[name]))


def _dip(tr):
    """(pre-shift propshaft torque, torque-phase minimum) [N*m]."""
    t, ts = tr.time, tr["propshaft_torque_Nm"]
    m = (t > 0.1) & (t < tr.phases["torque_phase_end_s"] + 0.03)
    return _at(tr, "propshaft_torque_Nm", -0.05), float(ts[m].min())


# --- parameters ----------------------------------------------------------------------
def test_params_documented_and_roundtrip():
    p = PlantParams()
    assert set(PARAM_INFO) == set(p.to_dict())
    for name, (unit, tag, doc) in PARAM_INFO.items():
        assert unit and doc, name
        assert tag in ("V", "D", "E"), name
    assert PlantParams.from_dict(json.loads(json.dumps(p.to_dict()))) == p
    with pytest.raises(ConfigError, match="did you mean"):
        PlantParams.from_dict({"vehicle_mass": 1500.0})
    with pytest.raises(ConfigError):
        PlantParams(vehicle_mass_kg=-1.0)
    with pytest.raises(ConfigError):
        p.replace(no_such_field=1.0)


# --- physics sanity ------------------------------------------------------------------
def test_in_gear_kinematics(nom):
    t, ph = nom.time, nom.phases
    before = t < -0.01
    after = t > ph["sync_s"] + 0.01
    p = nom.params
    nt, npr = nom["turbine_speed_rpm"], nom["propshaft_speed_rpm"]
    assert np.all(nom["offgoing_locked"][before] == 1)
    assert np.all(nom["oncoming_locked"][after] == 1)
    assert np.max(np.abs(nt[before] - p.gear_ratio_1 * npr[before])) < 1e-6
    assert np.max(np.abs(nt[after] - p.gear_ratio_2 * npr[after])) < 1e-6
    assert np.all(nom["gear"][before] == 1) and np.all(nom["gear"][after] == 2)


def test_converter_torque_balance(nom):
    t = nom.time
    m = (t > -0.25) & (t < -0.02)
    ne = nom["engine_speed_rpm"][m]
    sr = nom["speed_ratio"][m]
    # steady impeller torque against the published table (linear here, PCHIP in the plant)
    k = np.interp(sr, SR_TABLE, K_TABLE)
    tiss = FTLB_TO_NM * (ne / k) ** 2
    np.testing.assert_allclose(nom["impeller_torque_steady_Nm"][m], tiss, rtol=0.016)
    # the lagged impeller torque is close to steady in quasi-steady 1st gear
    tiss = nom["impeller_torque_steady_Nm"][m]
    assert np.max(np.abs(nom["impeller_torque_Nm"][m] - tiss)) < 6.0
    # turbine torque = torque ratio x impeller torque
    tr = np.interp(sr, SR_TABLE, TR_TABLE)
    np.testing.assert_allclose(nom["turbine_torque_Nm"][m], tr * nom["impeller_torque_Nm"][m],
                               rtol=5e-3)
    # engine: J_e dw_e/dt = T_e - T_i
    we = nom["engine_speed_rpm"] * np.pi / 30
    dwe = np.gradient(we, t)
    lhs = nom.params.engine_inertia_kgm2 * dwe
    rhs = nom["engine_torque_Nm"] - nom["impeller_torque_Nm"]
    sel = (t > -0.25) & (t < 0.8)
    assert np.max(np.abs(lhs[sel] - rhs[sel])) < 0.5


def test_torque_phase_dip(nom):
    pre, low = _dip(nom)
    depth = (pre - low) / pre
    print(f"propshaft torque before {pre:.1f}, dip to {low:.1f} N*m ({100 * depth:.1f} %; "
          f"ideal 1 - R2/R1 = {100 * (1 - 1.45 / 2.393):.1f} %)")
    assert 0.30 < depth < 0.55
    assert 190 < low < 250


def test_shift_completes_and_phases_ordered(nom):
    ph = shift_phases(nom)
    print("phases", {k: None if v is None else round(v, 4) for k, v in ph.items()})
    assert 0.4 < ph["shift_time_s"] < 1.2
    assert 0 < ph["fill_end_s"] <= ph["torque_phase_start_s"] < ph["torque_phase_end_s"] \
        < ph["sync_s"]
    assert 0.06 < ph["torque_phase_s"] < 0.2
    assert 0.2 < ph["inertia_phase_s"] < 0.6


def test_expected_ranges(nom):
    ph = nom.phases
    sync, tpe = ph["sync_s"], ph["torque_phase_end_s"]
    t, ts, te = nom.time, nom["propshaft_torque_Nm"], nom["engine_torque_Nm"]
    inertia = (t > tpe + 0.05) & (t < sync - 0.02)
    v = {
        "engine_before": _at(nom, "engine_speed_rpm", 0.0),
        "engine_sync": _at(nom, "engine_speed_rpm", sync),
        "turbine_before": _at(nom, "turbine_speed_rpm", 0.0),
        "turbine_sync": _at(nom, "turbine_speed_rpm", sync),
        "propshaft_before": _at(nom, "propshaft_speed_rpm", 0.0),
        "propshaft_sync": _at(nom, "propshaft_speed_rpm", sync),
        "Ts_before": _at(nom, "propshaft_torque_Nm", -0.05),
        "Ts_dip": _dip(nom)[1],
        "Ts_inertia": float(ts[inertia].mean()),
        "Ts_after": _at(nom, "propshaft_torque_Nm", sync + 0.2),
        "Ts_overshoot": float(ts[t > sync].max() - _at(nom, "propshaft_torque_Nm", sync + 0.2)),
        "Te_before": _at(nom, "engine_torque_Nm", 0.0),
        "Te_reduced": float(te[inertia].min()),
    }
    print({k: round(x, 1) for k, x in v.items()})
    bands = {
        "engine_before": (2200, 2400), "engine_sync": (1700, 1950),
        "turbine_before": (1950, 2150), "turbine_sync": (1380, 1480),
        "propshaft_before": (820, 980), "propshaft_sync": (820, 1050),
        "Ts_before": (360, 420), "Ts_dip": (190, 250), "Ts_inertia": (240, 310),
        "Ts_after": (270, 380), "Ts_overshoot": (0, 80),
        "Te_before": (165, 205), "Te_reduced": (100, 145),
    }
    for k, (lo, hi) in bands.items():
        assert lo < v[k] < hi, (k, v[k])


def test_energy_bookkeeping(nom):
    tru = nom.true_signals()
    t = tru["time_s"]
    for c in ("offgoing", "oncoming"):
        e_state = tru[f"{c}_clutch_energy_J"][-1] - tru[f"{c}_clutch_energy_J"][0]
        e_trapz = np.trapezoid(tru[f"{c}_clutch_power_W"], t)
        assert abs(e_state - e_trapz) <= 1e-3 * max(abs(e_trapz), 1.0), c
    eb = nom.energy_balance()
    print({k: round(x, 3) for k, x in eb.items()})
    assert eb["oncoming_clutch_energy_J"] > 1000  # the on-coming slips through the shift
    assert abs(eb["residual_J"]) < 1e-6 * eb["engine_work_J"]


def test_convergence_with_step():
    ref = simulate_shift(dt=2.5e-5)
    dts = (4e-4, 2e-4, 1e-4)
    errs = []
    for dt in dts:
        tr = simulate_shift(dt=dt)
        step = int(round(dt / 2.5e-5))
        errs.append(max(
            np.max(np.abs(tr["propshaft_torque_Nm"] - ref["propshaft_torque_Nm"][::step])),
            np.max(np.abs(tr["turbine_speed_rpm"] - ref["turbine_speed_rpm"][::step]))))
        assert tr.time.size == ref.time[::step].size
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    print("max errors", errs, "observed orders", orders)
    assert np.all(orders > 3.0)  # RK4 with located stick/slip events
    assert errs[-1] < 1e-4


def test_simulation_is_fast():
    simulate_shift()
    t0 = time.perf_counter()
    simulate_shift()
    wall = time.perf_counter() - t0
    print(f"one shift (pre-roll + 1.2 s window at dt=1e-4): {wall * 1e3:.1f} ms")
    assert wall < 1.0


# --- commands ------------------------------------------------------------------------
def test_commands_change_the_result(nom):
    harder = simulate_shift(commands=Commands.nominal(inertia_bar=5.5))
    assert harder.phases["sync_s"] < nom.phases["sync_s"] - 0.03
    m = (nom.time > 0.35) & (nom.time < 0.5)
    assert harder["propshaft_torque_Nm"][m].mean() > nom["propshaft_torque_Nm"][m].mean() + 20
    no_red = simulate_shift(commands=Commands.nominal(reduction_depth=0.0))
    assert nom["engine_torque_Nm"][m].mean() < 0.8 * no_red["engine_torque_Nm"][m].mean()
    # reduction arrives after its delay: identical engine torque until then
    early = nom.time < 0.27 + nom.params.reduction_delay_s
    np.testing.assert_allclose(nom["engine_torque_Nm"][early],
                               no_red["engine_torque_Nm"][early], atol=1e-9)


def test_explicit_profile_and_torque_request():
    c = Commands.nominal()
    req = np.full(c.time.size, 150.0)
    c2 = Commands.from_arrays(c.time, c.offgoing_pressure_cmd_bar, c.oncoming_pressure_cmd_bar,
                              engine_torque_request_Nm=req, torque_reduction=0.0)
    tr = simulate_shift(commands=c2)
    m = tr.time < 0
    np.testing.assert_allclose(tr["engine_torque_Nm"][m], 150.0, atol=1e-6)
    assert tr.phases["sync_s"] is not None
    # serialization round trip
    c3 = Commands.from_dict(json.loads(json.dumps(c2.to_dict())))
    np.testing.assert_array_equal(c3.engine_torque_request_Nm, req)


def test_a_nan_request_sample_is_the_map():
    """NaN request samples are the engine map at the plant's own speed: a request that is
    NaN everywhere runs exactly as none (pre-roll included); JSON keeps them as null."""
    c = Commands.nominal()
    nan = Commands.from_arrays(c.time, c.offgoing_pressure_cmd_bar,
                               c.oncoming_pressure_cmd_bar, np.full(c.time.size, np.nan),
                               c.torque_reduction)
    a, b = simulate_shift(commands=c), simulate_shift(commands=nan)
    for k in ("engine_speed_rpm", "vehicle_speed_kmh", "propshaft_torque_Nm"):
        np.testing.assert_array_equal(b[k], a[k])
    d = nan.to_dict()
    assert d["engine_torque_request_Nm"][0] is None
    back = Commands.from_dict(json.loads(json.dumps(d, allow_nan=False)))
    assert np.all(np.isnan(back.engine_torque_request_Nm))
    with pytest.raises(DataError, match="engine_torque_request_Nm is not finite at sample 1"):
        Commands.from_arrays([0.0, 1.0], [1, 1], [1, 1], [100.0, np.inf])


def test_a_raised_request_shifts_from_the_baselines_state():
    """The plant-tuned feedforward raises the request only after the command: before it
    (pre-roll and pre-shift window) the run is the baseline's, so both shifts start from
    the same speed and torque (a request array held at its first sample in the pre-roll
    had made the optimized run shift 1.8 km/h and 106 rpm lower)."""
    from shiftlab.control import plant_tune as pt

    ff = pt.commands(pt.FeedforwardParams(**pt.PRETUNED), 30.0, None)
    assert np.nanmax(ff.engine_torque_request_Nm) > 250.0  # the fill-in boost is there
    a, b = simulate_shift(commands=Commands.nominal()), simulate_shift(commands=ff)
    pre = a.time <= 0
    for k in ("engine_speed_rpm", "vehicle_speed_kmh", "engine_torque_Nm",
              "propshaft_torque_Nm"):
        np.testing.assert_allclose(b[k][pre], a[k][pre], rtol=1e-12, atol=1e-9, err_msg=k)


def test_bad_commands_raise():
    with pytest.raises(DataError, match="increasing"):
        Commands.from_arrays([0.0, 0.0], [1, 1], [1, 1])
    with pytest.raises(DataError, match=">= 0"):
        Commands.from_arrays([0.0, 1.0], [1, -1], [1, 1])
    with pytest.raises(DataError, match="shape"):
        Commands.from_arrays([0.0, 1.0], [1, 1, 1], [1, 1])
    with pytest.raises(DataError, match="fraction"):
        Commands.from_arrays([0.0, 1.0], [1, 1], [1, 1], torque_reduction=[0, 2])
    with pytest.raises(ConfigError):
        simulate_shift(dt=0.01)
    with pytest.raises(ConfigError):
        simulate_shift(commands="nominal")


# --- measurement ---------------------------------------------------------------------
def test_to_experiment_channels_and_metadata(nom):
    e = nom.to_experiment(rate=100, sensors=SensorModel(), rng=1, name="nominal")
    assert isinstance(e, Experiment) and e.name == "nominal"
    assert e.missing() == []
    assert np.isclose(e.dt, 0.01) and np.any(np.isclose(e.time, 0.0))
    assert e.time[0] >= nom.time[0] - 1e-12 and e.time[-1] <= nom.time[-1] + 1e-12
    md = json.loads(json.dumps(e.metadata))
    assert md["source"] == "shiftlab.plant" and md["shift_command_time_s"] == 0.0
    assert PlantParams.from_dict(md["plant"]) == nom.params
    assert set(md["phases"]) >= {"fill_end_s", "torque_phase_end_s", "sync_s"}
    assert Commands.from_experiment(e).to_dict() == nom.commands.to_dict()
    # noise present but small
    true = np.interp(e.time, nom.time, nom["turbine_speed_rpm"])
    resid = e["turbine_speed_rpm"] - true
    assert 2 < resid.std() < 15
    # 1 kHz option and ideal sensors = exact samples
    e1k = nom.to_experiment(rate=1000, sensors=SensorModel.ideal())
    assert np.isclose(e1k.dt, 0.001)
    for ch in REQUIRED_COLUMNS:
        if ch == "time_s":
            continue
        np.testing.assert_allclose(e1k[ch], np.interp(e1k.time, nom.time, nom[ch]), atol=1e-9)
    with pytest.raises(ConfigError):
        nom.to_experiment(rate=1e6)


def test_clutch_torques_follow_the_friction_law(nom):
    """On the nominal shift's true signals: a locked clutch has zero slip and carries
    |T| ≤ its capacity; a slipping one carries capacity·μ(s)/μ0·sign(s) (opposing the
    slip, μ(s)/μ0 = 1 + 0.2·tanh(|s|/30 rad/s)); the off-going clutch unlocks before the
    on-coming one locks; every speed stays positive."""
    tru, sig = nom.true_signals(), nom.signals
    t = nom.time
    for c in ("offgoing", "oncoming"):
        T = tru[f"{c}_clutch_torque_Nm"]
        s = tru[f"{c}_slip_rad_s"]
        cap = np.asarray(sig[f"{c}_capacity_Nm"])
        locked = np.asarray(sig[f"{c}_locked"]) == 1
        assert locked.any() and (~locked).any(), c
        assert np.all(s[locked] == 0.0), c
        assert np.all(np.abs(T[locked]) <= cap[locked] * (1 + 1e-9)), c
        mu = 1 + 0.2 * np.tanh(np.abs(s) / 30.0)
        np.testing.assert_allclose(T[~locked], (cap * mu * np.sign(s))[~locked], rtol=1e-9,
                                   atol=1e-9 * cap.max(), err_msg=c)
        assert np.all(T[~locked & (np.abs(s) > 1e-3)] * s[~locked & (np.abs(s) > 1e-3)]
                      >= 0), c
    off_unlocks = t[np.argmax(np.asarray(sig["offgoing_locked"]) == 0)]
    on = np.asarray(sig["oncoming_locked"])
    on_locks = t[np.argmax((on == 1) & (t > t[np.argmax(on == 0)]))]
    assert off_unlocks < on_locks, (off_unlocks, on_locks)
    for k in ("engine_speed_rpm", "turbine_speed_rpm", "propshaft_speed_rpm"):
        assert np.all(np.asarray(sig[k]) > 0), k


def test_true_signals(nom):
    tru = nom.true_signals()
    for k in ("offgoing_clutch_torque_Nm", "oncoming_clutch_torque_Nm", "offgoing_slip_rad_s",
              "oncoming_slip_rad_s", "vehicle_accel_m_s2"):
        assert tru[k].shape == nom.time.shape
    sub = nom.true_signals(time=np.linspace(-0.2, 0.8, 101))
    assert sub["oncoming_slip_rad_s"].shape == (101,)


# --- ensembles -----------------------------------------------------------------------
def test_ensemble_deterministic_and_named():
    a = ensemble(3, seed=7)
    b = ensemble(3, seed=7)
    c = ensemble(2, seed=8)
    assert [e.name for e in a] == ["shift_000", "shift_001", "shift_002"]
    for x, y in zip(a, b, strict=True):
        for ch in x.channels:
            np.testing.assert_array_equal(x[ch], y[ch])
        assert x.metadata == y.metadata
    assert a[0].metadata["plant"] != a[1].metadata["plant"]
    assert a[0].metadata["plant"] != c[0].metadata["plant"]
    assert a[0].metadata["seed"] == 7 and a[2].metadata["index"] == 2
    json.dumps(a[0].metadata)
    # shift i does not depend on n
    np.testing.assert_array_equal(ensemble(1, seed=7)[0]["propshaft_torque_Nm"],
                                  a[0]["propshaft_torque_Nm"])


def test_draw_params_deterministic():
    p1 = draw_params(np.random.default_rng(3))
    p2 = draw_params(np.random.default_rng(3))
    assert p1 == p2 and p1 != PlantParams()
    assert abs(p1.shift_speed_kmh - PlantParams().shift_speed_kmh) <= 1.0


def test_variability_over_100_shifts():
    trs = ensemble_trajectories(100, seed=0)
    st = np.array([tr.phases["shift_time_s"] for tr in trs])
    dips = np.array([np.subtract(*_dip(tr)) for tr in trs])
    print(f"shift time {st.mean():.3f} +- {st.std():.4f} s, torque dip {dips.mean():.1f} "
          f"+- {dips.std():.1f} N*m")
    assert np.all(np.isfinite(st))
    assert 0.004 < st.std() < 0.1
    assert 2.0 < dips.std() < 40.0
