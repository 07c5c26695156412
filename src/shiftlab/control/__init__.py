"""Adjoint-based feedforward control optimization of the 1-2 upshift (paper §4)."""

from shiftlab.control.problem import (
    ControlOptions,
    ControlOutputs,
    ShiftControlProblem,
    hat_matrix,
    initial_state,
    theta_and_scales,
)

__all__ = [
    "ControlOptions",
    "ControlOutputs",
    "ShiftControlProblem",
    "hat_matrix",
    "initial_state",
    "theta_and_scales",
]
