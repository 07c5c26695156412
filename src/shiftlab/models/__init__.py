"""Models of the paper: eq. (2), (3), (4), (3)&(4), and the augmented eq. (11)."""

from shiftlab.models.base import TURBINE_SPEED_EPS, FunctionModel, Model
from shiftlab.models.combined import Combined, combined_options
from shiftlab.models.shift_control import ShiftControl
from shiftlab.models.torque_converter import TorqueConverter
from shiftlab.models.transmission import Transmission
from shiftlab.models.turbine_torque import turbine_torque
from shiftlab.models.user import load_model_file

MODELS = {"torque-converter": TorqueConverter, "transmission": Transmission,
          "combined": Combined}

__all__ = ["MODELS", "TURBINE_SPEED_EPS", "Combined", "FunctionModel", "Model",
           "ShiftControl", "TorqueConverter", "Transmission", "combined_options", "load_model_file",
           "turbine_torque"]
