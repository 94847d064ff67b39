"""hierlin: exact feedback linearization of a quadrotor with a cable-suspended load by
hierarchical linearization (paper in ``shared/paper.md``).

State layout x in R^19 (float64): ``[q (4, scalar first), Omega_B (3, body), x_L (3, world),
v_L (3, world), p (3, unit, drone -> load), omega (3, world, (p, omega) = 0)]``;
input u = [f, M1, M2, M3].
"""

from .errors import (HierlinError, InvalidInputError, LinearizationError, SimulationError,
                     SingularStateError)
from .params import QuadLoadParams
from .state import (SLICES, StateView, hover_state, paper_initial_state, quat_to_rot,
                    rot_to_quat, validate_state, yaw_of_quat)
from .model import QuadLoad
from .symbolic import ControlAffineSystem, signal
from .linearization import Layer, Linearization, LinearizedLayer, linearize
from .gains import LQR, Poles, brunovsky, lqr_gain, pole_gain
from .references import Hover, Reference, Saddle
from .controller import Diagnostics, HierarchicalController, LinearizingController
from .simulate import SimulationResult, Status, simulate
from .trajectories import Circle, FigureEight, Step, Waypoints, load_waypoints
from .certify import Certificate, certify

__version__ = "0.1.0"

__all__ = [
    "HierlinError", "InvalidInputError", "LinearizationError", "SimulationError",
    "SingularStateError",
    "QuadLoadParams", "QuadLoad",
    "SLICES", "StateView", "hover_state", "paper_initial_state", "quat_to_rot", "rot_to_quat",
    "validate_state", "yaw_of_quat",
    "ControlAffineSystem", "signal", "Layer", "Linearization", "LinearizedLayer", "linearize",
    "LQR", "Poles", "brunovsky", "lqr_gain", "pole_gain",
    "Hover", "Reference", "Saddle",
    "Diagnostics", "HierarchicalController", "LinearizingController",
    "SimulationResult", "Status", "simulate",
    "Circle", "FigureEight", "Step", "Waypoints", "load_waypoints", "Certificate", "certify",
    "__version__",
]
