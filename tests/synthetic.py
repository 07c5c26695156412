"""Synthetic 1-2 upshift signals with known phase times (no dependency on shiftlab.plant).

The propshaft torque is piecewise linear: T_pre until the fill end, a linear fall by
``dip`` over the torque phase, ``t_inertia`` during the inertia phase, then ``t_post``
plus an exponentially decaying ``overshoot`` bump from synchronisation on.  The ratio
turbine/propshaft is R1 until the torque-phase end, falls linearly to R2 over the inertia
phase, then stays at R2.  Vehicle acceleration follows the propshaft torque.
"""

from __future__ import annotations

import numpy as np

from shiftlab.data import Experiment

R1, R2 = 2.393, 1.450
FINAL_DRIVE, WHEEL_RADIUS, MASS = 3.23, 0.3048, 1685.0


def shift_profile(t, fill=0.15, torque_phase=0.12, inertia=0.35, t_pre=390.0, dip=160.0,
                  t_inertia=280.0, t_post=300.0, overshoot=40.0, tau=0.05):
    """Propshaft torque [N*m] and ratio of a shift commanded at t = 0."""
    t = np.asarray(t, dtype=float)
    te = fill + torque_phase
    ts_ = te + inertia
    torque = np.full(t.size, t_pre)
    m = (t >= fill) & (t < te)
    torque[m] = t_pre - dip * (t[m] - fill) / torque_phase
    torque[(t >= te) & (t < ts_)] = t_inertia
    after = t >= ts_
    torque[after] = t_post + overshoot * np.exp(-(t[after] - ts_) / tau)
    torque[t == te] = t_pre - dip  # the dip's bottom is exactly on the boundary sample
    ratio = np.full(t.size, R1)
    m = (t >= te) & (t < ts_)
    ratio[m] = R1 - (R1 - R2) * (t[m] - te) / inertia
    ratio[after] = R2
    return torque, ratio


def synthetic_shift(fs=100.0, t0=-0.5, t1=1.5, noise=0.0, seed=0, gear=False,
                    commands=True, flare_rpm=0.0, name="synthetic", **profile):
    """A shift commanded at t = 0 on the grid k/fs in [t0, t1], canonical channels."""
    k0, k1 = int(round(t0 * fs)), int(round(t1 * fs))
    t = np.arange(k0, k1 + 1) / fs
    fill = profile.get("fill", 0.15)
    tp = profile.get("torque_phase", 0.12)
    inertia = profile.get("inertia", 0.35)
    torque, ratio = shift_profile(t, **profile)
    # vehicle: m dv/dt = T_s i_fd / r_w - F_road, propshaft speed from wheel speed
    acc = (torque * FINAL_DRIVE / WHEEL_RADIUS - 900.0) / MASS
    v = 8.0 + np.concatenate([[0.0], np.cumsum(0.5 * (acc[1:] + acc[:-1]) * np.diff(t))])
    n_p = v / WHEEL_RADIUS * FINAL_DRIVE * 60.0 / (2 * np.pi)
    n_t = ratio * n_p
    te = fill + tp
    if flare_rpm:
        bump = (t >= te - 0.05) & (t < te + 0.05)
        n_t = n_t + flare_rpm * bump * np.sin(np.pi * (t - te + 0.05) / 0.1)
    n_e = n_t / 0.92
    eng = np.where((t >= te) & (t < te + inertia), 130.0, 185.0)
    p_on = np.zeros(t.size)
    p_on[(t >= 0) & (t < 0.04)] = 4.5
    p_on[(t >= 0.04) & (t < fill)] = 0.9  # fill plateau below the return spring
    m = (t >= fill) & (t < te)
    p_on[m] = 0.9 + 6.1 * (t[m] - fill) / tp
    p_on[(t >= te) & (t < te + inertia)] = 6.0
    p_on[t >= te + inertia] = 14.0
    p_off = np.where(t < fill, 4.0, np.clip(4.0 - 4.0 * (t - fill) / tp, 0.0, 4.0))
    rng = np.random.default_rng(seed)
    ch = {
        "engine_speed_rpm": n_e + noise * 3 * rng.standard_normal(t.size),
        "turbine_speed_rpm": n_t + noise * 5 * rng.standard_normal(t.size),
        "propshaft_speed_rpm": n_p + noise * 2 * rng.standard_normal(t.size),
        "propshaft_torque_Nm": torque + noise * 4 * rng.standard_normal(t.size),
        "engine_torque_Nm": eng + noise * 2 * rng.standard_normal(t.size),
        "offgoing_pressure_bar": p_off + noise * 0.05 * rng.standard_normal(t.size),
        "oncoming_pressure_bar": p_on + noise * 0.05 * rng.standard_normal(t.size),
    }
    if commands:
        ch["oncoming_pressure_cmd_bar"] = p_on.copy()
        ch["offgoing_pressure_cmd_bar"] = p_off.copy()
        ch["engine_torque_request_Nm"] = eng.copy()
    if gear:
        ch["gear"] = np.where(t >= 0, 2.0, 1.0)
    ch["vehicle_speed_kmh"] = v * 3.6
    return Experiment(t, ch, {"command_time_s": 0.0}, name)


def expected_times(fill=0.15, torque_phase=0.12, inertia=0.35, tol=0.02):
    """Detection-rule answers for the linear-ratio profile: (sync, torque-phase end) [s]."""
    te = fill + torque_phase
    sync = te + inertia * (R1 - (1 + tol) * R2) / (R1 - R2)
    leave = te + inertia * (tol * R1) / (R1 - R2)
    return sync, leave


def drive_log(shift_times=(5.0, 15.0, 25.0), fs=100.0, duration=32.0, noise=1.0, seed=1,
              gear=True, delay=0.27, inertia=0.35):
    """A long log with a 1-2 upshift commanded at each of ``shift_times`` and a 2-1
    downshift 4 s later; the ratio starts to move ``delay`` s after each command."""
    t = np.arange(0, int(round(duration * fs)) + 1) / fs
    ratio = np.full(t.size, R1)
    g = np.ones(t.size)
    for tc in shift_times:
        a = tc + delay
        m = (t >= a) & (t < a + inertia)
        ratio[m] = R1 - (R1 - R2) * (t[m] - a) / inertia
        ratio[(t >= a + inertia) & (t < tc + 4.0)] = R2
        d = tc + 4.0
        m = (t >= d) & (t < d + 0.5)
        ratio[m] = R2 + (R1 - R2) * (t[m] - d) / 0.5
        g[(t >= tc) & (t < d)] = 2.0
    rng = np.random.default_rng(seed)
    n_p = 800.0 + 50.0 * np.sin(2 * np.pi * t / 20.0)
    n_t = ratio * n_p
    ch = {
        "engine_speed_rpm": n_t / 0.92 + noise * 3 * rng.standard_normal(t.size),
        "turbine_speed_rpm": n_t + noise * 5 * rng.standard_normal(t.size),
        "propshaft_speed_rpm": n_p + noise * 2 * rng.standard_normal(t.size),
        "propshaft_torque_Nm": 390.0 / R1 * ratio + noise * 4 * rng.standard_normal(t.size),
        "engine_torque_Nm": np.full(t.size, 180.0),
        "offgoing_pressure_bar": np.full(t.size, 4.0),
        "oncoming_pressure_bar": np.zeros(t.size),
    }
    if gear:
        ch["gear"] = g
    return Experiment(t, ch, {}, "drive")
