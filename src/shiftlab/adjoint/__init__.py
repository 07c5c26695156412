"""The paper's cost J and its adjoint gradients (discrete, continuous, reference AD)."""

from shiftlab.adjoint.check import GradientCheck, central_difference, check_gradient, rel_error
from shiftlab.adjoint.cost import (
    AutoDiff,
    ContinuousAdjoint,
    DiscreteAdjoint,
    OutputErrorCost,
    TrajectoryCost,
)
from shiftlab.adjoint.numba_kernel import NumbaAdjoint
from shiftlab.adjoint.terms import trapezoid_weights

__all__ = ["AutoDiff", "ContinuousAdjoint", "DiscreteAdjoint", "GradientCheck", "NumbaAdjoint",
           "OutputErrorCost", "TrajectoryCost", "central_difference", "check_gradient",
           "rel_error", "trapezoid_weights"]
