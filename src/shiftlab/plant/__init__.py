"""Physics truth plant: a rear-drive car doing a power-on clutch-to-clutch 1-2 upshift.

Rich enough to test identification against (converter lag, slip-dependent friction,
stick/slip lock, shaft compliance, random fill time, sensor delays and noise); see
``plant.md`` for the sources of every number and :data:`PARAM_INFO` for units and tags.

Typical use::

    from shiftlab import plant
    traj = plant.simulate_shift()                    # nominal shift, true signals
    exp = traj.to_experiment(rate=100, sensors=plant.SensorModel())
    exps = plant.ensemble(20, seed=1)                # 20 measured shifts with variability
"""

from shiftlab.plant.commands import Commands
from shiftlab.plant.ensemble import draw_params, ensemble, ensemble_trajectories
from shiftlab.plant.params import PARAM_INFO, PlantParams
from shiftlab.plant.sensors import SensorModel
from shiftlab.plant.simulate import (
    SIGNAL_UNITS,
    PlantTrajectory,
    quasi_static_state,
    shift_phases,
    simulate_shift,
)

__all__ = [
    "PARAM_INFO",
    "SIGNAL_UNITS",
    "Commands",
    "PlantParams",
    "PlantTrajectory",
    "SensorModel",
    "draw_params",
    "ensemble",
    "ensemble_trajectories",
    "quasi_static_state",
    "shift_phases",
    "simulate_shift",
]
