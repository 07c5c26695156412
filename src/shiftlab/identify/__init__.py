"""Adjoint-based system identification from an ensemble of shifts (paper §3).

>>> prob = IdentificationProblem(TorqueConverter(), train_experiments)
>>> res = fit(prob, validate=[held_out])          # equation-error start, Gauss-Newton (LM)
>>> res.theta, res.fit["validate"], res.ci
>>> validate_files("fit/result.json", ["later_shift.csv"])   # a saved fit, validated later
"""

from shiftlab.identify.fit import (
    Variables,
    evaluate,
    fit,
    gauss_newton_covariance,
    start_point,
    validation,
)
from shiftlab.identify.heldout import validate_experiments, validate_files
from shiftlab.identify.initial import equation_error
from shiftlab.identify.metrics import autocorrelation, channel_metrics, nrmse_fit, rmse_physical
from shiftlab.identify.nuisance import InputGainModel, calibrate_pre_window
from shiftlab.identify.optimizers import (
    LBFGSB,
    GaussNewton,
    NonlinearCG,
    OptimizeResult,
    Status,
    SteepestDescent,
    brent_line_search,
    make_optimizer,
)
from shiftlab.identify.options import IdentifyOptions
from shiftlab.identify.problem import IdentificationProblem, Roles, first_sample_states
from shiftlab.identify.profile import profile_ci
from shiftlab.identify.result import FitResult

__all__ = [
    "LBFGSB", "FitResult", "GaussNewton", "IdentificationProblem", "IdentifyOptions",
    "NonlinearCG", "OptimizeResult", "Roles", "Status", "SteepestDescent", "Variables",
    "autocorrelation", "brent_line_search", "channel_metrics", "equation_error", "evaluate",
    "first_sample_states", "fit", "gauss_newton_covariance", "make_optimizer", "nrmse_fit",
    "profile_ci", "rmse_physical", "start_point", "validation", "InputGainModel",
    "calibrate_pre_window", "validate_experiments", "validate_files",
]
