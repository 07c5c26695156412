"""Simulate one 1-2 upshift of the truth plant: initial state, integration, trajectory."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shiftlab.errors import ConfigError, DataError, SimulationError
from shiftlab.plant import dynamics as dyn
from shiftlab.plant.commands import Commands
from shiftlab.plant.params import PlantParams
from shiftlab.plant.tables import (
    RPM_PER_RAD_S,
    engine_map_nodes,
    k_factor_nodes,
    torque_ratio_nodes,
)

_KNODES = k_factor_nodes()
_TRNODES = torque_ratio_nodes()

#: fine-grid signals of a PlantTrajectory -> unit
SIGNAL_UNITS: dict[str, str] = {
    "engine_speed_rpm": "rpm",
    "turbine_speed_rpm": "rpm",
    "output_speed_rpm": "rpm",
    "propshaft_speed_rpm": "rpm",
    "wheel_speed_rpm": "rpm",
    "vehicle_speed_kmh": "km/h",
    "vehicle_accel_m_s2": "m/s^2",
    "propshaft_torque_Nm": "N*m",
    "shaft_twist_rad": "rad",
    "engine_torque_Nm": "N*m",
    "engine_torque_base_Nm": "N*m",
    "engine_map_torque_Nm": "N*m",
    "engine_torque_request_Nm": "N*m",
    "torque_reduction": "-",
    "impeller_torque_Nm": "N*m",
    "impeller_torque_steady_Nm": "N*m",
    "turbine_torque_Nm": "N*m",
    "speed_ratio": "-",
    "offgoing_clutch_torque_Nm": "N*m",
    "oncoming_clutch_torque_Nm": "N*m",
    "offgoing_capacity_Nm": "N*m",
    "oncoming_capacity_Nm": "N*m",
    "offgoing_slip_rad_s": "rad/s",
    "oncoming_slip_rad_s": "rad/s",
    "offgoing_pressure_bar": "bar",
    "oncoming_pressure_bar": "bar",
    "oncoming_fill": "-",
    "offgoing_pressure_cmd_bar": "bar",
    "oncoming_pressure_cmd_bar": "bar",
    "torque_reduction_cmd": "-",
    "offgoing_locked": "-",
    "oncoming_locked": "-",
    "gear": "-",
    "offgoing_clutch_energy_J": "J",
    "oncoming_clutch_energy_J": "J",
    "converter_loss_J": "J",
    "engine_work_J": "J",
    "damper_loss_J": "J",
    "road_work_J": "J",
    "stored_energy_J": "J",
}

_LOG_NAMES = {dyn.LOG_LOCK1: "offgoing_lock", dyn.LOG_LOCK2: "oncoming_lock",
              dyn.LOG_UNLOCK1: "offgoing_unlock", dyn.LOG_UNLOCK2: "oncoming_unlock",
              dyn.LOG_FILL: "fill_end", dyn.LOG_TRIGGER: "trigger",
              dyn.LOG_P1_CROSS: "offgoing_return_spring", dyn.LOG_P2_CROSS:
              "oncoming_return_spring"}
_ERRORS = {dyn.ERR_BOTH_LOCKED: "both clutches locked (kinematically impossible tie-up)",
           dyn.ERR_NONFINITE: "the state became non-finite",
           dyn.ERR_ZENO: "stick/slip chattering (more than 50 events without progress)",
           dyn.ERR_NO_TRIGGER: "the shift speed was never reached",
           dyn.ERR_LOG_FULL: "more than 256 stick/slip events"}


def pack_params(p: PlantParams) -> np.ndarray:
    """Parameter vector of the numba kernel (indices in :mod:`dynamics`)."""
    P = np.zeros(dyn.NP)
    P[dyn.R1] = p.gear_ratio_1
    P[dyn.R2] = p.gear_ratio_2
    P[dyn.IFD] = p.final_drive_ratio
    P[dyn.JE] = p.engine_inertia_kgm2
    P[dyn.JT] = p.turbine_inertia_kgm2
    P[dyn.JO] = p.output_inertia_kgm2
    P[dyn.MASS] = p.vehicle_mass_kg
    P[dyn.RW] = p.wheel_radius_m
    P[dyn.F0] = p.road_load_F0_N
    P[dyn.F2] = p.road_load_F2_Ns2_per_m2
    P[dyn.SGRADE] = np.sin(np.arctan(p.road_grade))
    P[dyn.KS] = p.shaft_stiffness_Nm_per_rad
    P[dyn.CS] = p.shaft_damping_Nms_per_rad
    P[dyn.TAU_E] = p.engine_torque_lag_s
    P[dyn.GAIN_E] = p.engine_torque_gain
    P[dyn.RED_DELAY] = p.reduction_delay_s
    P[dyn.RED_LAG] = p.reduction_lag_s
    P[dyn.RED_DEPTH] = p.reduction_depth_gain
    P[dyn.TAU_TC] = p.converter_lag_s
    P[dyn.LINE] = p.line_pressure_bar
    P[dyn.TAU_OFF] = p.offgoing_lag_s
    P[dyn.WN] = p.oncoming_wn_rad_s
    P[dyn.ZETA] = p.oncoming_zeta
    P[dyn.D_ON] = p.oncoming_delay_s
    P[dyn.VFILL] = p.fill_volume_bar_s
    P[dyn.SG1] = p.offgoing_solenoid_gain
    P[dyn.SG2] = p.oncoming_solenoid_gain
    P[dyn.PRS1] = p.offgoing_return_spring_bar
    P[dyn.PRS2] = p.oncoming_return_spring_bar
    P[dyn.K1] = p.offgoing_clutch_gain_Nm_per_bar
    P[dyn.K2] = p.oncoming_clutch_gain_Nm_per_bar
    P[dyn.MU1] = p.offgoing_mu0_scale
    P[dyn.MU2] = p.oncoming_mu0_scale
    P[dyn.MUG] = p.mu_slip_gain
    P[dyn.MUS] = p.mu_slip_scale_rad_s
    P[dyn.VSHIFT] = p.shift_speed_kmh
    return P


def _cmd_arrays(c: Commands):
    req = c.engine_torque_request_Nm
    return ((c.time, c.offgoing_pressure_cmd_bar, c.oncoming_pressure_cmd_bar,
             np.zeros_like(c.time) if req is None else req, c.torque_reduction),
            req is not None)


def quasi_static_state(p: PlantParams, commands: Commands,
                       speed_kmh: float) -> tuple[np.ndarray, float]:
    """1st-gear state at ``speed_kmh`` [km/h] with the pre-shift commands: clutch 1
    locked, converter and engine-torque lags at their steady values, accelerations
    consistent (engine speed from the converter/engine torque balance including J_e*dw_e).

    Returns (state vector, see ``dynamics.STATE_NAMES``; vehicle acceleration [m/s^2]).
    """
    P = pack_params(p)
    enodes = engine_map_nodes(p.throttle_pct)
    c0 = commands.at(commands.time[0] - 1.0)
    R1, ifd, rw = p.gear_ratio_1, p.final_drive_ratio, p.wheel_radius_m
    ww = speed_kmh / 3.6 / rw
    wo = ifd * ww
    wt = R1 * wo
    J1 = p.output_inertia_kgm2 + p.turbine_inertia_kgm2 * R1**2
    red = min(max(c0["torque_reduction"] * p.reduction_depth_gain, 0.0), 1.0)
    v = ww * rw
    froad = p.road_load_F0_N + p.road_load_F2_Ns2_per_m2 * v * v \
        + p.vehicle_mass_kg * dyn.G * P[dyn.SGRADE]

    def treq(we):
        r = c0.get("engine_torque_request_Nm")
        if commands.engine_torque_request_Nm is None or not np.isfinite(r):  # the map
            return dyn.hermite(we * RPM_PER_RAD_S, enodes)
        return r

    dwe = 0.0
    for _ in range(4):
        def f(we, dwe=dwe):
            tiss, _tr, _sr = dyn.converter_ss(we, wt, _KNODES, _TRNODES)
            return p.engine_torque_gain * treq(we) * (1 - red) - tiss - p.engine_inertia_kgm2 * dwe

        lo, hi = wt * 1.0001, wt * 4.0
        if f(lo) < 0:
            raise SimulationError(f"no 1st-gear equilibrium at {speed_kmh:.3g} km/h: the engine "
                                  "cannot drive the turbine (converter would overrun)")
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if f(mid) > 0 else (lo, mid)
        we = 0.5 * (lo + hi)
        tiss, tr, sr = dyn.converter_ss(we, wt, _KNODES, _TRNODES)
        tt = tr * tiss
        m_eq = p.vehicle_mass_kg * rw**2 + ifd**2 * J1
        dww = (ifd * R1 * tt - rw * froad) / m_eq
        dwe = R1 * ifd * dww / sr  # engine follows the turbine at ~constant speed ratio
    ts = R1 * tt - J1 * ifd * dww
    y = np.zeros(dyn.NY)
    y[dyn.WE], y[dyn.WT], y[dyn.WO], y[dyn.WW] = we, wt, wo, ww
    y[dyn.TH] = ts / p.shaft_stiffness_Nm_per_rad
    y[dyn.TI] = tiss
    y[dyn.TEB] = p.engine_torque_gain * treq(we)
    y[dyn.RD] = red
    y[dyn.P1] = min(max(p.offgoing_solenoid_gain * c0["offgoing_pressure_cmd_bar"], 0.0),
                    p.line_pressure_bar)
    return y, dww * rw


@dataclass
class PlantTrajectory:
    """True continuous plant signals of one shift on a uniform grid.

    time: [s] relative to the shift command (t = 0), negative before.  signals: name ->
    array (units in :data:`SIGNAL_UNITS`, also via ``traj[name]``).  phases: true phase
    times [s] (see :func:`shift_phases`).  events: (time [s], name) of every stick/slip,
    fill and pressure event.  Clutch torques are referred to the turbine shaft.
    """

    time: np.ndarray
    signals: dict[str, np.ndarray]
    params: PlantParams
    commands: Commands
    phases: dict
    events: list = field(default_factory=list)
    dt: float = 1e-4

    def __getitem__(self, name: str) -> np.ndarray:
        if name == "time_s":
            return self.time
        try:
            return self.signals[name]
        except KeyError:
            from shiftlab.errors import suggest
            raise DataError(f"PlantTrajectory has no signal `{name}`"
                            f"{suggest(name, self.signals)}") from None

    def at(self, time) -> dict[str, np.ndarray]:
        """All signals linearly interpolated at ``time`` [s] (flags: previous sample)."""
        time = np.asarray(time, dtype=float)
        out = {}
        for k, v in self.signals.items():
            if k in ("gear", "offgoing_locked", "oncoming_locked"):
                idx = np.clip(np.searchsorted(self.time, time, side="right") - 1, 0,
                              self.time.size - 1)
                out[k] = v[idx]
            else:
                out[k] = np.interp(time, self.time, v)
        return out

    def true_signals(self, time=None) -> dict[str, np.ndarray]:
        """True quantities that are not measured channels (for metrics).

        ``time_s``, clutch torques ``offgoing/oncoming_clutch_torque_Nm`` [N*m, turbine
        shaft], slips ``offgoing/oncoming_slip_rad_s`` [rad/s], clutch powers [W] and
        energies [J], ``vehicle_accel_m_s2``, ``turbine_torque_Nm``, ``propshaft_torque_Nm``.
        """
        keys = ("offgoing_clutch_torque_Nm", "oncoming_clutch_torque_Nm",
                "offgoing_slip_rad_s", "oncoming_slip_rad_s", "offgoing_clutch_energy_J",
                "oncoming_clutch_energy_J", "vehicle_accel_m_s2", "turbine_torque_Nm",
                "propshaft_torque_Nm", "engine_torque_Nm")
        src = self.signals if time is None else self.at(time)
        out = {"time_s": self.time.copy() if time is None else np.asarray(time, float)}
        out.update({k: np.array(src[k]) for k in keys})
        out["offgoing_clutch_power_W"] = np.abs(out["offgoing_clutch_torque_Nm"]
                                                * out["offgoing_slip_rad_s"])
        out["oncoming_clutch_power_W"] = np.abs(out["oncoming_clutch_torque_Nm"]
                                                * out["oncoming_slip_rad_s"])
        return out

    def to_experiment(self, rate: float = 100, sensors=None, rng=None, name: str = "shift",
                      metadata: dict | None = None):
        """Sampled measurement as a :class:`shiftlab.Experiment` (see sensors.measure)."""
        from shiftlab.plant.sensors import measure

        return measure(self, rate=rate, sensors=sensors, rng=rng, name=name,
                       metadata=metadata)

    def energy_balance(self) -> dict[str, float]:
        """Energy bookkeeping over the window [J]: engine work vs stored + dissipated."""
        s = self.signals
        d = {k: float(s[k][-1] - s[k][0]) for k in
             ("engine_work_J", "stored_energy_J", "offgoing_clutch_energy_J",
              "oncoming_clutch_energy_J", "converter_loss_J", "damper_loss_J", "road_work_J")}
        d["residual_J"] = d["engine_work_J"] - sum(
            v for k, v in d.items() if k != "engine_work_J")
        return d


def shift_phases(traj: PlantTrajectory) -> dict:
    """True phase times [s] after the command (None if it did not happen in the window):

    ``fill_end_s`` (on-coming filled), ``torque_phase_start_s`` (on-coming pressure above
    its return spring: it starts carrying torque), ``torque_phase_end_s`` (off-going
    released: it starts slipping, the inertia phase begins), ``sync_s`` (on-coming slip
    reaches 0 and it locks), plus the durations ``torque_phase_s``, ``inertia_phase_s``
    and ``shift_time_s`` (= sync_s, command to synchronisation).
    """
    return dict(traj.phases)


def _phases_from_events(events) -> dict:
    def first(name, after=0.0):
        for t, n in events:
            if n == name and t >= after - 1e-12:
                return t
        return None

    fill = first("fill_end")
    tps = first("oncoming_return_spring", fill if fill is not None else 0.0)
    tpe = first("offgoing_unlock")
    sync = first("oncoming_lock")
    ph = {"fill_end_s": fill, "torque_phase_start_s": tps, "torque_phase_end_s": tpe,
          "sync_s": sync}
    ph["torque_phase_s"] = None if tps is None or tpe is None else tpe - tps
    ph["inertia_phase_s"] = None if tpe is None or sync is None else sync - tpe
    ph["shift_time_s"] = sync
    return ph


def _check_window(t_before, t_after, dt):
    if not (np.isfinite(dt) and 1e-6 <= dt <= 2e-3):
        raise ConfigError(f"simulate_shift: dt must lie in [1e-6, 2e-3] s, got {dt}")
    if not (0 <= t_before <= 5 and 0 < t_after <= 10):
        raise ConfigError("simulate_shift: need 0 <= t_before <= 5 s and 0 < t_after <= 10 s")


def simulate_shift(params: PlantParams | None = None, commands: Commands | None = None,
                   t_before: float = 0.3, t_after: float = 0.9, dt: float = 1e-4,
                   output_time=None, t_settle: float = 0.4) -> PlantTrajectory:
    """Simulate one power-on 1-2 upshift.

    The car accelerates in 1st gear (30 % throttle by default) from a quasi-static state,
    runs ``t_settle`` + ``t_before`` seconds so all transients decay, and the shift command
    (t = 0) is issued when the vehicle speed reaches ``params.shift_speed_kmh``.  Commands
    are applied relative to that instant (pre-shift: their first sample); ``None`` is the
    nominal calibration :meth:`Commands.nominal` (of the nominal plant, not adapted to
    ``params``).  Fixed-step RK4 with step ``dt`` [s] and located stick/slip events.

    Returns a :class:`PlantTrajectory` on the grid k*dt, -t_before <= t <= t_after, or at
    ``output_time`` [s] (linear interpolation) if given.
    """
    p = PlantParams() if params is None else params
    if not isinstance(p, PlantParams):
        raise ConfigError(f"params must be a PlantParams, got {type(p).__name__}")
    c = Commands.nominal() if commands is None else commands
    if not isinstance(c, Commands):
        raise ConfigError(f"commands must be a Commands, got {type(c).__name__}")
    _check_window(t_before, t_after, dt)
    P = pack_params(p)
    tabs = (_KNODES, _TRNODES, engine_map_nodes(p.throttle_pct))
    cmds, has_req = _cmd_arrays(c)
    # --- stage 1: pre-roll until the shift speed (commands held at their first sample) --
    _, acc = quasi_static_state(p, c, p.shift_speed_kmh)
    t_pre = t_settle + t_before
    v0 = p.shift_speed_kmh - 3.6 * max(acc, 0.2) * t_pre
    for _attempt in range(4):
        if v0 <= 2.0:
            raise SimulationError("simulate_shift: the pre-roll would start below 2 km/h; "
                                  "lower t_before/t_settle or raise shift_speed_kmh")
        y0, _ = quasi_static_state(p, c, v0)
        out = dyn.integrate(y0, 0, 1, 0.0, 30.0, dt, 0.0, 1e30, 2**62, 1, True,
                            np.empty(0), P, tabs, cmds, has_req)
        if out[0] != dyn.OK:
            raise SimulationError(f"simulate_shift (pre-roll): {_ERRORS.get(out[0], out[0])}"
                                  f" at t = {out[1]:.4f} s")
        t_cmd = out[1]
        if t_cmd >= t_pre - 0.05:
            break
        v0 -= 3.6 * max(acc, 0.2) * (t_pre - t_cmd + 0.05)
    else:
        raise SimulationError("simulate_shift: could not place the pre-roll")
    # --- stage 2: the window around the shift --------------------------------------------
    n_b = int(round(t_before / dt))
    n_a = int(round(t_after / dt))
    delays = (0.0, p.oncoming_delay_s, p.reduction_delay_s)
    bps = np.unique(np.concatenate([t_cmd + c.time + d for d in delays]))
    bps = bps[bps > 0]
    out = dyn.integrate(y0, 0, 1, 0.0, t_cmd + n_a * dt, dt, t_cmd, t_cmd, -n_b,
                        n_b + n_a + 1, False, bps, P, tabs, cmds, has_req)
    status, t_end, rec_t, rec_y, rec_aux, rec_modes, log_t, log_code, n_log, _ = out
    if status != dyn.OK:
        raise SimulationError(f"simulate_shift: {_ERRORS.get(status, status)} at "
                              f"t = {t_end - t_cmd:.4f} s after the shift command")
    if rec_t.size != n_b + n_a + 1:
        raise SimulationError(f"simulate_shift: recorded {rec_t.size} of {n_b + n_a + 1} "
                              "grid points (internal error)")
    time = np.arange(-n_b, n_a + 1) * dt
    events = [(float(log_t[i] - t_cmd), _LOG_NAMES[int(log_code[i])]) for i in range(n_log)]
    sig = _signals(p, rec_y, rec_aux, rec_modes)
    traj = PlantTrajectory(time, sig, p, c, _phases_from_events(
        [e for e in events if e[0] >= 0]), events, dt)
    if output_time is not None:
        ot = np.asarray(output_time, dtype=float)
        if ot.ndim != 1 or ot.size < 2 or ot[0] < time[0] - 1e-12 or ot[-1] > time[-1] + 1e-12:
            raise DataError("simulate_shift: output_time must be a 1-D array inside "
                            f"[{time[0]:.4g}, {time[-1]:.4g}] s")
        traj = PlantTrajectory(ot, traj.at(ot), p, c, traj.phases, events,
                               float(np.median(np.diff(ot))))
    return traj


def _signals(p: PlantParams, Y, A, M) -> dict[str, np.ndarray]:
    rpm = RPM_PER_RAD_S
    s = {
        "engine_speed_rpm": Y[:, dyn.WE] * rpm,
        "turbine_speed_rpm": Y[:, dyn.WT] * rpm,
        "output_speed_rpm": Y[:, dyn.WO] * rpm,
        "propshaft_speed_rpm": Y[:, dyn.WO] * rpm,
        "wheel_speed_rpm": Y[:, dyn.WW] * rpm,
        "vehicle_speed_kmh": Y[:, dyn.WW] * p.wheel_radius_m * 3.6,
        "vehicle_accel_m_s2": A[:, dyn.A_DWW] * p.wheel_radius_m,
        "propshaft_torque_Nm": A[:, dyn.A_TS],
        "shaft_twist_rad": Y[:, dyn.TH],
        "engine_torque_Nm": A[:, dyn.A_TE],
        "engine_torque_base_Nm": Y[:, dyn.TEB],
        "engine_map_torque_Nm": A[:, dyn.A_TMAP],
        "engine_torque_request_Nm": A[:, dyn.A_TREQ] * (1.0 - A[:, dyn.A_REDC]),
        "torque_reduction": Y[:, dyn.RD],
        "impeller_torque_Nm": A[:, dyn.A_TI],
        "impeller_torque_steady_Nm": A[:, dyn.A_TISS],
        "turbine_torque_Nm": A[:, dyn.A_TT],
        "speed_ratio": A[:, dyn.A_SR],
        "offgoing_clutch_torque_Nm": A[:, dyn.A_TC1],
        "oncoming_clutch_torque_Nm": A[:, dyn.A_TC2],
        "offgoing_capacity_Nm": A[:, dyn.A_CAP1],
        "oncoming_capacity_Nm": A[:, dyn.A_CAP2],
        "offgoing_slip_rad_s": A[:, dyn.A_S1],
        "oncoming_slip_rad_s": A[:, dyn.A_S2],
        "offgoing_pressure_bar": Y[:, dyn.P1],
        "oncoming_pressure_bar": Y[:, dyn.P2],
        "oncoming_fill": Y[:, dyn.XF],
        "offgoing_pressure_cmd_bar": A[:, dyn.A_P1C],
        "oncoming_pressure_cmd_bar": A[:, dyn.A_P2C],
        "torque_reduction_cmd": A[:, dyn.A_REDC],
        "offgoing_locked": (M[:, 0] == 0).astype(float),
        "oncoming_locked": (M[:, 1] == 0).astype(float),
        "gear": np.where(M[:, 1] == 0, 2.0, 1.0),
        "offgoing_clutch_energy_J": Y[:, dyn.E_C1],
        "oncoming_clutch_energy_J": Y[:, dyn.E_C2],
        "converter_loss_J": Y[:, dyn.E_TC],
        "engine_work_J": Y[:, dyn.E_ENG],
        "damper_loss_J": Y[:, dyn.E_DAMP],
        "road_work_J": Y[:, dyn.E_ROAD],
    }
    J = (p.engine_inertia_kgm2, p.turbine_inertia_kgm2, p.output_inertia_kgm2,
         p.vehicle_mass_kg * p.wheel_radius_m**2)
    s["stored_energy_J"] = 0.5 * (J[0] * Y[:, dyn.WE] ** 2 + J[1] * Y[:, dyn.WT] ** 2
                                  + J[2] * Y[:, dyn.WO] ** 2 + J[3] * Y[:, dyn.WW] ** 2
                                  + p.shaft_stiffness_Nm_per_rad * Y[:, dyn.TH] ** 2)
    return s
