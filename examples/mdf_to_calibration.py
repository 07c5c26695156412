"""From an MDF4 drive log to a calibration table, with the Python API.

    python examples/mdf_to_calibration.py [OUT_DIR]

The log here is synthetic (three truth-plant 1-2 upshifts written to MDF4 under vendor
channel names, with turbine speed in rad/s and pressures in kPa, logged as an
event-triggered logger does: a record around each shift, pauses between them) so the
example runs anywhere; replace ``make_log`` with your own file.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

import shiftlab
from shiftlab.control.export import export_calibration
from shiftlab.control.optimize import optimize_control
from shiftlab.control.problem import ControlOptions, ShiftControlProblem
from shiftlab.data import ChannelMap, write_mdf
from shiftlab.data.load import load_log_stretches
from shiftlab.data.segment import segment_stretches
from shiftlab.identify import IdentificationProblem, fit
from shiftlab.models import Combined

VENDOR = {  # vendor channel -> (canonical channel, unit in the file, factor from canonical)
    "EngSpeed": ("engine_speed_rpm", "rpm", 1.0),
    "TransInputShaftSpeed": ("turbine_speed_rpm", "rad/s", 2 * np.pi / 60),
    "OutputShaftSpeed": ("propshaft_speed_rpm", "rpm", 1.0),
    "PropShaftTorque": ("propshaft_torque_Nm", "Nm", 1.0),
    "EngTorque": ("engine_torque_Nm", "Nm", 1.0),
    "ClutchPressure_Offgoing": ("offgoing_pressure_bar", "kPa", 100.0),
    "ClutchPressure_Oncoming": ("oncoming_pressure_bar", "kPa", 100.0),
    "GearActual": ("gear", "", 1.0),
}


def make_log(path: Path, n_shifts: int = 3, spacing_s: float = 4.0) -> Path:
    """Write a synthetic drive log: n plant shifts, `spacing_s` apart (nothing logged
    between their records), as one MDF4 file."""
    # each record 0.5 s before to 1.2 s after its command: room for the windows cut below
    shifts = shiftlab.plant.ensemble(n_shifts, seed=3, rate=1000, t_before=0.5, t_after=1.2)
    t_all, cols = [], {k: [] for k in VENDOR}
    for i, e in enumerate(shifts):
        t_all.append(e.time + 1.0 + i * spacing_s)
        for name, (canon, _unit, factor) in VENDOR.items():
            cols[name].append(e[canon] * factor)
    t = np.concatenate(t_all)
    signals = {name: (t, np.concatenate(v), VENDOR[name][1]) for name, v in cols.items()}
    return write_mdf(signals, path, overwrite=True)


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    log_path = make_log(out / "drive_log.mf4")
    cmap = ChannelMap({k: (c, u or None) for k, (c, u, _f) in VENDOR.items()})
    # the log as its stretches between logging gaps (what `shiftlab import --segment` reads)
    stretches = load_log_stretches(log_path, channel_map=cmap, rate=100.0)
    shifts = segment_stretches(stretches, before=0.3, after=0.9)
    print(f"{log_path.name}: {len(stretches)} logged stretches, {len(shifts)} 1-2 upshifts "
          "found at " + ", ".join(f"{s.metadata['command_time_s']:.2f} s" for s in shifts))

    # identify the 38-parameter model on the first shift, validate on the others
    problem = IdentificationProblem(Combined(), shifts[:1])
    result = fit(problem, validate=shifts[1:])
    result.save(out / "fit")
    for split, per in result.fit.items():
        for name, ch in per.items():
            print(f"{split:9s} {name}: " + ", ".join(f"{c} {v:.1f} %" for c, v in ch.items()))

    # optimize the feedforward on the identified model and export the calibration
    control = optimize_control(ShiftControlProblem(result.to_dict(), shifts[0], ControlOptions()))
    control.save(out / "control")
    csv_path, dcm_path = export_calibration(control, out / "control")
    print(f"J {control.cost_initial:.4g} -> {control.cost_final:.4g}; calibration: {csv_path}, "
          f"{dcm_path}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("mdf-example"))
