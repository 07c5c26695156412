"""Physical parameters of the truth plant, each with unit, default and source tag.

Source tags (see ``plant.md``): ``V`` published value (MathWorks ``sldemo_autotrans``,
ARCH-COMP automatic-transmission benchmark), ``D`` derived from a published value by unit
conversion, ``E`` engineering estimate.  Estimates are defaults, not truths.

Clutch torques are referred to the turbine shaft (eq. 3 of plant.md): a clutch torque
``T_c`` acts as ``-T_c`` on the turbine and ``+R_i*T_c`` on the transmission output.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from shiftlab.errors import ConfigError, suggest


def _p(default, unit: str, tag: str, doc: str):
    return field(default=default, metadata={"unit": unit, "tag": tag, "doc": doc})


@dataclass(frozen=True)
class PlantParams:
    """All truth-plant parameters (SI units unless the name says otherwise).

    Every field carries ``unit``, ``tag`` (V/D/E) and ``doc`` in its dataclass metadata;
    :data:`PARAM_INFO` collects them.  Use :meth:`replace` to change fields.
    """

    # --- gearbox and driveline -------------------------------------------------------
    gear_ratio_1: float = _p(2.393, "-", "V", "1st-gear ratio R1 (off-going clutch path)")
    gear_ratio_2: float = _p(1.450, "-", "V", "2nd-gear ratio R2 (on-coming clutch path)")
    final_drive_ratio: float = _p(3.23, "-", "V", "final-drive ratio i_fd")
    engine_inertia_kgm2: float = _p(0.2847, "kg*m^2", "D", "engine + impeller inertia J_e")
    turbine_inertia_kgm2: float = _p(0.06, "kg*m^2", "E", "turbine-shaft inertia J_t")
    output_inertia_kgm2: float = _p(0.03, "kg*m^2", "E", "transmission-output inertia J_o")
    shaft_stiffness_Nm_per_rad: float = _p(
        2000.0, "N*m/rad", "E", "propeller-shaft stiffness k_s (1500-3000; 1st-gear mode ~12 Hz)")
    shaft_damping_Nms_per_rad: float = _p(
        20.0, "N*m*s/rad", "E", "propeller-shaft damping c_s (15-25)")
    # --- vehicle ---------------------------------------------------------------------
    vehicle_mass_kg: float = _p(1685.0, "kg", "D", "equivalent vehicle mass m")
    wheel_radius_m: float = _p(0.3048, "m", "D", "wheel radius r_w")
    road_load_F0_N: float = _p(178.0, "N", "D", "constant road-load force F0 (40 ft*lb)")
    road_load_F2_Ns2_per_m2: float = _p(
        0.445, "N*s^2/m^2", "D", "quadratic road-load coefficient F2 (0.02 ft*lb/mph^2)")
    road_grade: float = _p(0.0, "-", "E", "road grade tan(gamma) (rise/run, +uphill)")
    # --- engine ----------------------------------------------------------------------
    throttle_pct: float = _p(30.0, "%", "V", "driver throttle; selects the engine-map row")
    engine_torque_lag_s: float = _p(
        0.05, "s", "E", "lag tau_e of delivered engine torque behind the request (0.03-0.08)")
    engine_torque_gain: float = _p(
        1.0, "-", "E", "delivered / requested engine torque (shift-to-shift sigma 3 %)")
    reduction_delay_s: float = _p(
        0.015, "s", "E", "transport delay of the fast torque-reduction path (spark retard)")
    reduction_lag_s: float = _p(0.010, "s", "E", "lag of the fast torque-reduction path")
    reduction_depth_gain: float = _p(
        1.0, "-", "E", "delivered / commanded reduction depth (sigma 10 %)")
    # --- torque converter ------------------------------------------------------------
    converter_lag_s: float = _p(
        0.03, "s", "E", "first-order lag tau_tc of impeller torque behind the table value")
    # --- hydraulics ------------------------------------------------------------------
    line_pressure_bar: float = _p(15.0, "bar", "E", "line pressure; upper limit of any clutch")
    offgoing_lag_s: float = _p(0.04, "s", "E", "off-going pressure first-order lag tau_off")
    oncoming_wn_rad_s: float = _p(
        2.0 * math.pi * 10.0, "rad/s", "E", "on-coming pressure natural frequency (10 Hz)")
    oncoming_zeta: float = _p(0.7, "-", "E", "on-coming pressure damping ratio")
    oncoming_delay_s: float = _p(0.010, "s", "E", "on-coming command transport delay")
    fill_time_s: float = _p(
        0.15, "s", "E",
        "on-coming fill time from the command under the reference fill profile "
        "(4.5 bar for 40 ms, then 1.2 bar); sets the fill volume")
    offgoing_solenoid_gain: float = _p(
        1.0, "-", "E", "off-going achieved / commanded pressure (sigma 3 %)")
    oncoming_solenoid_gain: float = _p(
        1.0, "-", "E", "on-coming achieved / commanded pressure (sigma 3 %)")
    offgoing_return_spring_bar: float = _p(
        1.0, "bar", "E", "off-going return-spring pressure p_rs (+-10 %)")
    oncoming_return_spring_bar: float = _p(
        1.0, "bar", "E", "on-coming return-spring pressure p_rs (+-10 %)")
    # --- clutch friction -------------------------------------------------------------
    offgoing_clutch_gain_Nm_per_bar: float = _p(
        45.0, "N*m/bar", "E", "off-going torque per bar above p_rs at mu0 (turbine shaft)")
    oncoming_clutch_gain_Nm_per_bar: float = _p(
        45.0, "N*m/bar", "E", "on-coming torque per bar above p_rs at mu0 (turbine shaft)")
    offgoing_mu0_scale: float = _p(1.0, "-", "E", "off-going static friction mu0 / nominal")
    oncoming_mu0_scale: float = _p(1.0, "-", "E", "on-coming static friction mu0 / nominal")
    mu_slip_gain: float = _p(
        0.2, "-", "E", "mu(s)/mu0 = 1 + gain*tanh(|s|/scale): rise of friction with slip")
    mu_slip_scale_rad_s: float = _p(30.0, "rad/s", "E", "slip scale of the friction curve")
    # --- shift schedule --------------------------------------------------------------
    shift_speed_kmh: float = _p(
        30.5, "km/h", "E",
        "vehicle speed at the 1-2 shift command (plant.md: 28-32; 30.5 puts engine, turbine "
        "and propshaft speeds in the middle of plant.md's expected ranges)")

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not math.isfinite(float(v)):
                raise ConfigError(f"PlantParams.{f.name} must be a finite number, got {v!r}")
            object.__setattr__(self, f.name, float(v))
        positive = [f.name for f in dataclasses.fields(self)
                    if f.name not in ("road_grade",) and getattr(self, f.name) <= 0]
        if positive:
            raise ConfigError(f"PlantParams.{positive[0]} must be > 0, got "
                              f"{getattr(self, positive[0])}")
        if self.fill_time_s < self.oncoming_delay_s + 0.045:
            raise ConfigError("PlantParams.fill_time_s must exceed the on-coming delay + 45 ms")
        if self.gear_ratio_1 <= self.gear_ratio_2:
            raise ConfigError("PlantParams.gear_ratio_1 must exceed gear_ratio_2 (upshift)")

    # --- conversion ------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain ``{name: float}`` dict (JSON-serializable)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PlantParams:
        """Inverse of :meth:`to_dict`; unknown keys raise ConfigError with a suggestion."""
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            k = sorted(unknown)[0]
            raise ConfigError(
                f"unknown plant parameter `{k}`{suggest(k, cls.__dataclass_fields__)}")
        return cls(**{k: float(v) for k, v in d.items()})

    def replace(self, **changes) -> PlantParams:
        """A copy with some fields changed (unknown names raise ConfigError)."""
        for k in changes:
            if k not in self.__dataclass_fields__:
                raise ConfigError(
                    f"unknown plant parameter `{k}`{suggest(k, self.__dataclass_fields__)}")
        return dataclasses.replace(self, **changes)

    # --- derived ---------------------------------------------------------------------
    @property
    def fill_volume_bar_s(self) -> float:
        """On-coming fill volume expressed as integral of command pressure [bar*s].

        The clutch fills at a rate proportional to the (delayed) command pressure, so a
        higher fast-fill pressure fills faster; calibrated so the reference fill profile
        (4.5 bar for 40 ms, then 1.2 bar) fills in :attr:`fill_time_s`.
        """
        return 4.5 * 0.04 + 1.2 * (self.fill_time_s - self.oncoming_delay_s - 0.04)


#: parameter name -> (unit, source tag, description)
PARAM_INFO: dict[str, tuple[str, str, str]] = {
    f.name: (f.metadata["unit"], f.metadata["tag"], f.metadata["doc"])
    for f in dataclasses.fields(PlantParams)
}


def _doc_table() -> str:
    rows = [f"    {n:34s} {PlantParams.__dataclass_fields__[n].default!s:>10} {u:11s} [{t}] {d}"
            for n, (u, t, d) in PARAM_INFO.items()]
    return "\n".join(rows)


PlantParams.__doc__ = (PlantParams.__doc__ or "") + "\n    Fields (name, default, unit, tag):\n\n" \
    + _doc_table() + "\n"
