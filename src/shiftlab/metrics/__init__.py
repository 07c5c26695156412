"""Shift-quality metrics: shift time and phases, torque dip, overshoot, jerk, VDV,
clutch energy, flare and tie-up."""

from shiftlab.metrics.shift_quality import (
    METRIC_NAMES,
    ShiftQuality,
    detect_command_time,
    resolve_command_time,
    shift_quality,
    speed_derivatives,
    summarize,
    vehicle_motion,
    wd_sos,
)

__all__ = [
    "METRIC_NAMES",
    "ShiftQuality",
    "detect_command_time",
    "resolve_command_time",
    "shift_quality",
    "speed_derivatives",
    "summarize",
    "vehicle_motion",
    "wd_sos",
]
