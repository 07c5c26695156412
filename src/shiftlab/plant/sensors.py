"""Sensor model: sampling, noise, quantisation, delays and ECU torque-estimate bias.

Defaults are plant.md's "Sensors" numbers.  Each channel is the true signal delayed,
sampled instantaneously at ``rate`` (no anti-alias filter, like a CAN copy), scaled by its
gain error, plus white noise, then quantised.  Commands are exact.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from shiftlab.data.experiment import Experiment
from shiftlab.errors import ConfigError, suggest


@dataclass(frozen=True)
class SensorModel:
    """Measurement imperfections (units in the field names; all >= 0)."""

    engine_speed_noise_rpm: float = 3.0          # sigma [rpm]
    turbine_speed_noise_rpm: float = 5.0         # sigma [rpm]
    propshaft_speed_noise_rpm: float = 2.0       # sigma [rpm]
    speed_quantization_rpm: float = 1.0          # step [rpm] (0 = none)
    speed_delay_s: float = 0.0015                # [s] (plant.md: 1-2 ms)
    propshaft_torque_noise_Nm: float = 4.0       # sigma [N*m]
    propshaft_torque_gain_error: float = 0.005   # fixed relative gain error [-]
    engine_torque_bias_sigma: float = 0.05       # sigma of the per-shift ECU bias [-]
    engine_torque_noise_Nm: float = 2.0          # sigma [N*m]
    engine_torque_delay_s: float = 0.010         # [s]
    pressure_noise_bar: float = 0.05             # sigma [bar]
    pressure_ripple_bar: float = 0.05            # amplitude of the pump ripple [bar] [E]
    pressure_ripple_hz: float = 20.0             # ripple frequency [Hz]

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ConfigError(f"SensorModel.{f.name} must be a finite number >= 0, "
                                  f"got {v!r}")

    @classmethod
    def ideal(cls) -> SensorModel:
        """No noise, quantisation, delay, bias or ripple: exact samples."""
        return cls(**{f.name: 0.0 for f in dataclasses.fields(cls)})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SensorModel:
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            k = sorted(unknown)[0]
            raise ConfigError(f"unknown sensor setting `{k}`{suggest(k, cls.__dataclass_fields__)}")
        return cls(**{k: float(v) for k, v in d.items()})


def sample_times(t0: float, t1: float, rate: float) -> np.ndarray:
    """Times j/rate inside [t0, t1] [s] (t = 0 is always a sample)."""
    j0 = int(np.ceil(t0 * rate - 1e-9))
    j1 = int(np.floor(t1 * rate + 1e-9))
    return np.arange(j0, j1 + 1) / rate


def measure(traj, rate: float = 100, sensors: SensorModel | None = None, rng=None,
            name: str = "shift", metadata: dict | None = None) -> Experiment:
    """Turn a PlantTrajectory into an Experiment with the canonical channels.

    sensors None means :meth:`SensorModel.ideal`; ``rng`` (a numpy Generator or a seed)
    draws noise, ripple phase and ECU bias (default seed 0: deterministic).
    Channels: the required ones plus ``engine_torque_request_Nm`` (net request after
    torque reduction), the two pressure commands, ``vehicle_speed_kmh`` and ``gear``
    (1 until the on-coming clutch locks, then 2).
    """
    if not (np.isfinite(rate) and 1 <= rate <= 1.0 / traj.dt + 1e-6):
        raise ConfigError(f"to_experiment: rate must lie in [1, {1 / traj.dt:.0f}] Hz "
                          f"(the simulation step), got {rate}")
    s = SensorModel.ideal() if sensors is None else sensors
    if not isinstance(s, SensorModel):
        raise ConfigError(f"sensors must be a SensorModel, got {type(s).__name__}")
    rng = np.random.default_rng(0 if rng is None else rng)
    t = sample_times(traj.time[0], traj.time[-1], rate)
    n = t.size

    def true(sig, delay=0.0):
        return np.interp(t - delay, traj.time, traj[sig])

    def quant(x):
        q = s.speed_quantization_rpm
        return np.round(x / q) * q if q > 0 else x

    ch = {}
    for sig, sd in (("engine_speed_rpm", s.engine_speed_noise_rpm),
                    ("turbine_speed_rpm", s.turbine_speed_noise_rpm),
                    ("propshaft_speed_rpm", s.propshaft_speed_noise_rpm)):
        ch[sig] = quant(true(sig, s.speed_delay_s) + sd * rng.standard_normal(n))
    ch["propshaft_torque_Nm"] = ((1.0 + s.propshaft_torque_gain_error)
                                 * true("propshaft_torque_Nm")
                                 + s.propshaft_torque_noise_Nm * rng.standard_normal(n))
    bias = float(s.engine_torque_bias_sigma * rng.standard_normal())
    ch["engine_torque_Nm"] = ((1.0 + bias) * true("engine_torque_Nm", s.engine_torque_delay_s)
                              + s.engine_torque_noise_Nm * rng.standard_normal(n))
    for sig in ("offgoing_pressure_bar", "oncoming_pressure_bar"):
        phase = rng.uniform(0, 2 * np.pi)
        ch[sig] = (true(sig) + s.pressure_ripple_bar
                   * np.sin(2 * np.pi * s.pressure_ripple_hz * t + phase)
                   + s.pressure_noise_bar * rng.standard_normal(n))
    cmd = traj.commands.at(t)
    req = true("engine_torque_request_Nm")
    ch["engine_torque_request_Nm"] = req
    ch["offgoing_pressure_cmd_bar"] = cmd["offgoing_pressure_cmd_bar"]
    ch["oncoming_pressure_cmd_bar"] = cmd["oncoming_pressure_cmd_bar"]
    ch["vehicle_speed_kmh"] = true("vehicle_speed_kmh")
    ch["gear"] = traj.at(t)["gear"]
    md = {
        "source": "shiftlab.plant",
        "plant": traj.params.to_dict(),
        "shift_command_time_s": 0.0,
        "phases": dict(traj.phases),
        "rate_hz": float(rate),
        "sensors": s.to_dict(),
        "engine_torque_bias": bias,
        "commands": traj.commands.to_dict(),
        "sim_dt_s": float(traj.dt),
    }
    md.update(metadata or {})
    return Experiment(t, ch, md, name)
