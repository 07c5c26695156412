"""Time-varying command trajectories applied to the plant (the feedforward profile).

Time ``tau`` is relative to the shift command (tau = 0).  Values are interpolated linearly
between samples and held beyond the ends; before the shift command the plant holds the
values of the first sample (the pre-shift state), so the first sample should describe
1st gear (off-going at line pressure, on-coming empty, no torque reduction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shiftlab.errors import DataError
from shiftlab.plant.params import PlantParams

_FIELDS = ("offgoing_pressure_cmd_bar", "oncoming_pressure_cmd_bar",
           "engine_torque_request_Nm", "torque_reduction")


def _arr(name, v, n, allow_nan: bool = False):
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise DataError(f"Commands.{name} has shape {a.shape}, expected ({n},) like `time`")
    ok = np.isfinite(a) | (np.isnan(a) if allow_nan else False)
    if not np.all(ok):
        bad = int(np.argmax(~ok))
        raise DataError(f"Commands.{name} is not finite at sample {bad}")
    return a


@dataclass(frozen=True, eq=False)
class Commands:
    """Command trajectories of one shift.

    time: sample times tau [s] relative to the shift command, strictly increasing.
    offgoing_pressure_cmd_bar / oncoming_pressure_cmd_bar: clutch pressure commands [bar]
    (>= 0; the plant clips at line pressure).
    engine_torque_request_Nm: engine torque request [N*m], or None for the engine map at
    the plant's throttle and the current engine speed; a NaN sample is the map there
    (a raised request after the command keeps the driver's map before it, so its
    pre-roll is the baseline's).
    torque_reduction: fraction 0..1 of fast torque reduction (spark retard), delivered
    through the plant's reduction delay and lag; None means zero.
    """

    time: np.ndarray
    offgoing_pressure_cmd_bar: np.ndarray
    oncoming_pressure_cmd_bar: np.ndarray
    engine_torque_request_Nm: np.ndarray | None = None
    torque_reduction: np.ndarray | None = None

    def __post_init__(self):
        t = np.asarray(self.time, dtype=float)
        if t.ndim != 1 or t.size < 1:
            raise DataError("Commands.time must be a 1-D array with at least one sample")
        if not np.all(np.isfinite(t)):
            raise DataError("Commands.time is not finite")
        if np.any(np.diff(t) <= 0):
            row = int(np.argmax(np.diff(t) <= 0)) + 1
            raise DataError(f"Commands.time must be strictly increasing; sample {row} "
                            f"({t[row]:.6g} s) does not follow {t[row - 1]:.6g} s")
        object.__setattr__(self, "time", t)
        for name in _FIELDS:
            v = getattr(self, name)
            if v is None and name == "engine_torque_request_Nm":
                continue
            if v is None:
                v = np.zeros(t.size)
            object.__setattr__(self, name, _arr(name, v, t.size,
                                                allow_nan=name == "engine_torque_request_Nm"))
        for name in _FIELDS[:2]:
            a = getattr(self, name)
            if np.any(a < 0):
                raise DataError(f"Commands.{name} must be >= 0 bar; sample "
                                f"{int(np.argmax(a < 0))} is {a[a < 0][0]:.4g}")
        r = self.torque_reduction
        if np.any((r < 0) | (r > 1)):
            raise DataError("Commands.torque_reduction must lie in [0, 1] (a fraction)")

    # --- evaluation ------------------------------------------------------------------
    def at(self, tau) -> dict[str, np.ndarray]:
        """Command values at times ``tau`` [s] (linear interpolation, held at the ends).

        ``engine_torque_request_Nm`` is NaN where the request comes from the engine map.
        """
        tau = np.asarray(tau, dtype=float)
        out = {}
        for name in _FIELDS:
            v = getattr(self, name)
            out[name] = (np.full(tau.shape, np.nan) if v is None
                         else np.interp(tau, self.time, v))
        return out

    # --- constructors ----------------------------------------------------------------
    @classmethod
    def from_arrays(cls, time, offgoing_pressure_cmd_bar, oncoming_pressure_cmd_bar,
                    engine_torque_request_Nm=None, torque_reduction=None) -> Commands:
        """Any profile sampled at ``time`` [s]; scalars are broadcast."""
        return cls(time, offgoing_pressure_cmd_bar, oncoming_pressure_cmd_bar,
                   engine_torque_request_Nm, torque_reduction)

    @classmethod
    def from_phases(
        cls,
        *,
        offgoing_initial_bar: float = 15.0,
        offgoing_hold_bar: float = 6.0,
        fast_fill_bar: float = 4.5,
        fast_fill_end_s: float = 0.04,
        fill_hold_bar: float = 1.2,
        torque_phase_start_s: float = 0.15,
        torque_phase_end_s: float = 0.27,
        oncoming_torque_phase_end_bar: float = 4.6,
        offgoing_torque_phase_end_bar: float = 0.0,
        inertia_bar: float = 4.6,
        inertia_ramp_s: float = 0.02,
        lock_start_s: float = 0.60,
        lock_end_s: float = 0.70,
        lock_bar: float = 14.0,
        reduction_depth: float = 0.30,
        reduction_start_s: float = 0.27,
        reduction_ramp_in_s: float = 0.02,
        reduction_end_s: float = 0.61,
        reduction_ramp_out_s: float = 0.05,
        end_s: float = 3.0,
        edge_s: float = 0.001,
    ) -> Commands:
        """The phase-based clutch-to-clutch profile of plant.md (all times tau [s]).

        Fast fill (``fast_fill_bar`` until ``fast_fill_end_s``), fill hold, torque phase
        (on-coming ramps to ``oncoming_torque_phase_end_bar`` while the off-going ramps
        from ``offgoing_hold_bar`` to ``offgoing_torque_phase_end_bar``), inertia phase at
        ``inertia_bar`` with ``reduction_depth`` torque reduction, lock ramp to
        ``lock_bar``.  Steps take ``edge_s``.
        """
        if not (0 < fast_fill_end_s < torque_phase_start_s < torque_phase_end_s
                < lock_start_s < lock_end_s < end_s):
            raise DataError("Commands.from_phases: phase times must satisfy 0 < fast_fill_end"
                            " < torque_phase_start < torque_phase_end < lock_start < lock_end"
                            " < end")
        if not (reduction_start_s + reduction_ramp_in_s <= reduction_end_s < end_s):
            raise DataError("Commands.from_phases: reduction must ramp in before "
                            "reduction_end_s")
        t_ip = torque_phase_end_s + inertia_ramp_s
        on = [(0.0, 0.0), (edge_s, fast_fill_bar), (fast_fill_end_s, fast_fill_bar),
              (fast_fill_end_s + edge_s, fill_hold_bar), (torque_phase_start_s, fill_hold_bar),
              (torque_phase_end_s, oncoming_torque_phase_end_bar), (t_ip, inertia_bar),
              (lock_start_s, inertia_bar), (lock_end_s, lock_bar), (end_s, lock_bar)]
        off = [(0.0, offgoing_initial_bar), (edge_s, offgoing_hold_bar),
               (torque_phase_start_s, offgoing_hold_bar),
               (torque_phase_end_s, offgoing_torque_phase_end_bar),
               (end_s, offgoing_torque_phase_end_bar)]
        red = [(0.0, 0.0), (reduction_start_s, 0.0),
               (reduction_start_s + reduction_ramp_in_s, reduction_depth),
               (reduction_end_s, reduction_depth),
               (reduction_end_s + reduction_ramp_out_s, 0.0), (end_s, 0.0)]
        grid = np.unique(np.round([p[0] for p in on + off + red], 9))
        f = {k: np.interp(grid, *np.array(sorted(set(v))).T)
             for k, v in (("on", on), ("off", off), ("red", red))}
        return cls(grid, f["off"], f["on"], None, f["red"])

    @classmethod
    def nominal(cls, params: PlantParams | None = None, **overrides) -> Commands:
        """The nominal calibration (plant.md's phase-based profile, tuned to this plant).

        Pressures above the return spring scale with the nominal clutch gain (45 N*m/bar)
        over ``params``' gains, so a recalibrated plant keeps the same clutch torques;
        ``overrides`` go to :meth:`from_phases`.  Differences to plant.md's text: the
        off-going holds 6 bar (4 bar cannot carry the 1st-gear turbine torque with 45
        N*m/bar), and the on-coming reaches 4.6 bar (not 7/6 bar), which gives plant.md's
        inertia-phase propshaft torque of 250-300 N*m.
        """
        kw = {}
        if params is not None:
            def scale(p_nom, prs, gain):
                return prs + (p_nom - 1.0) * 45.0 / gain

            d = dict(cls.from_phases.__func__.__kwdefaults__)
            prs_on, k_on = params.oncoming_return_spring_bar, params.oncoming_clutch_gain_Nm_per_bar
            prs_off, k_off = (params.offgoing_return_spring_bar,
                              params.offgoing_clutch_gain_Nm_per_bar)
            for k in ("oncoming_torque_phase_end_bar", "inertia_bar"):
                kw[k] = scale(d[k], prs_on, k_on)
            kw["offgoing_hold_bar"] = scale(d["offgoing_hold_bar"], prs_off, k_off)
            kw["offgoing_initial_bar"] = params.line_pressure_bar
            kw["lock_bar"] = min(d["lock_bar"], params.line_pressure_bar)
        kw.update(overrides)
        return cls.from_phases(**kw)

    # --- serialization ---------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-serializable dict of lists (None kept as None)."""
        d = {"time": self.time.tolist()}
        for name in _FIELDS:
            v = getattr(self, name)  # a NaN request sample (the map) as null: strict JSON
            d[name] = None if v is None else [None if np.isnan(x) else x for x in v.tolist()]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Commands:
        missing = [k for k in ("time", *_FIELDS[:2]) if k not in d]
        if missing:
            raise DataError(f"Commands.from_dict: missing key `{missing[0]}`")
        req = d.get("engine_torque_request_Nm")  # null samples: the map (NaN)
        req = None if req is None else np.array(req, dtype=float)
        return cls(d["time"], d["offgoing_pressure_cmd_bar"], d["oncoming_pressure_cmd_bar"],
                   req, d.get("torque_reduction"))

    @classmethod
    def from_experiment(cls, exp) -> Commands:
        """Commands of an Experiment: exact from ``metadata['commands']`` (plant data), else
        from the command channels (the request channel is used as the request, no
        separate reduction)."""
        if "commands" in exp.metadata:
            return cls.from_dict(exp.metadata["commands"])
        need = ("offgoing_pressure_cmd_bar", "oncoming_pressure_cmd_bar")
        for c in need:
            if c not in exp:
                raise DataError(f"{exp.name}: no `{c}` channel and no metadata['commands']")
        req = exp["engine_torque_request_Nm"] if "engine_torque_request_Nm" in exp else None
        return cls(exp.time_from_command, exp[need[0]], exp[need[1]], req, None)

    def __repr__(self) -> str:
        req = "map" if self.engine_torque_request_Nm is None else "given"
        return (f"Commands({self.time.size} samples, tau {self.time[0]:.3g}..{self.time[-1]:.3g}"
                f" s, torque request {req})")
