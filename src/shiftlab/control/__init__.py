"""Adjoint-based feedforward control optimization of the 1-2 upshift (paper §4)."""

from shiftlab.control.export import calibration_table, export_calibration, read_dcm, write_dcm
from shiftlab.control.optimize import ControlResult, optimize_control
from shiftlab.control.plant_eval import (
    CommandMapping,
    evaluate_commands,
    evaluate_result,
    to_commands,
)
from shiftlab.control.problem import (
    ControlOptions,
    ControlOutputs,
    ShiftControlProblem,
    hat_matrix,
    initial_state,
    theta_and_scales,
)

__all__ = [
    "CommandMapping",
    "ControlOptions",
    "ControlOutputs",
    "ControlResult",
    "ShiftControlProblem",
    "calibration_table",
    "evaluate_commands",
    "evaluate_result",
    "export_calibration",
    "hat_matrix",
    "initial_state",
    "optimize_control",
    "read_dcm",
    "theta_and_scales",
    "to_commands",
    "write_dcm",
]
