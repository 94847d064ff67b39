"""hierlin: exact feedback linearization of a quadrotor with a cable-suspended load by
hierarchical linearization, after the paper "Feedback Control for a Drone with a Suspended Load
via Hierarchical Linearization" (equation, table and figure numbers are the paper's).

State layout x in R^19 (float64): ``[q (4, scalar first), Omega_B (3, body), x_L (3, world),
v_L (3, world), p (3, unit, drone -> load), omega (3, world, (p, omega) = 0)]``;
input u = [f, M1, M2, M3].
"""

from hierlin import _moved
from hierlin.errors import (HierlinError, InvalidInputError, LinearizationError, PlausibilityWarning,
                            SimulationError, SingularStateError)
from hierlin.codegen.build import KernelBuildError
from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.state import (SLICES, StateView, hover_state, paper_initial_state, quat_to_rot,
                    rot_to_quat, validate_state, yaw_of_quat)
from hierlin.quadload.model import QuadLoad
from hierlin.engine.symbolic import ControlAffineSystem, signal
from hierlin.engine.linearization import Layer, Linearization, LinearizedLayer, linearize
from hierlin.engine.gains import LQR, Poles, brunovsky, lqr_gain, pole_gain
from hierlin.references.base import Hover, Reference, Saddle
from hierlin.control.linearizing import Diagnostics, LinearizingController
from hierlin.control.hierarchical import HierarchicalController
from hierlin.control.baselines import GeometricController, HoverLQR, SampledDataController
from hierlin.control.robust import RobustController, RobustDesign, integral_gains, robust_controller
from hierlin.control.supervised import SupervisedController, supervised_controller
from hierlin.sim.api import SimulationResult, Status, fly, simulate
from hierlin.sim.conditions import (ActuatorLimits, Checks, Disturbance, MeasurementNoise, MujocoOptions,
                                    SampleAndHold, Solver)
from hierlin.sim.batch import BatchResult, simulate_batch
from hierlin.quadload.slack import SlackCableQuadLoad
from hierlin.sim.slack import SlackFallback, SlackResult, simulate_slack
from hierlin.references.trajectories import Circle, FigureEight, Step, Waypoints, load_waypoints
from hierlin.studies.certify import Certificate, certify
from hierlin.vehicles.rotors import RotorLayout, RotorLimits, allocation, saturate
from hierlin.vehicles.rotorcraft import RotorQuadLoad
from hierlin.vehicles.wind import Aerodynamics, Dryden, Wind
from hierlin.studies.tune import TuneResult, tune
from hierlin import plots  # plots of your own run: hl.plots.plot_run(result, reference=ref), ...

from hierlin._version import __version__

_moved.install()  # the old import paths (hierlin.state ...) as deprecated aliases

__all__ = [
    "HierlinError", "InvalidInputError", "LinearizationError", "SimulationError",
    "SingularStateError", "KernelBuildError", "PlausibilityWarning",
    "QuadLoadParams", "QuadLoad",
    "SLICES", "StateView", "hover_state", "paper_initial_state", "quat_to_rot", "rot_to_quat",
    "validate_state", "yaw_of_quat",
    "ControlAffineSystem", "signal", "Layer", "Linearization", "LinearizedLayer", "linearize",
    "LQR", "Poles", "brunovsky", "lqr_gain", "pole_gain",
    "Hover", "Reference", "Saddle",
    "Diagnostics", "HierarchicalController", "LinearizingController",
    "SampledDataController", "GeometricController", "HoverLQR",
    "RobustController", "RobustDesign", "integral_gains", "robust_controller",
    "SupervisedController", "supervised_controller",
    "SimulationResult", "Status", "simulate", "fly", "BatchResult", "simulate_batch",
    "SampleAndHold", "Solver", "MujocoOptions", "Checks", "ActuatorLimits", "MeasurementNoise", "Disturbance",
    "SlackCableQuadLoad", "SlackFallback", "SlackResult", "simulate_slack",
    "Circle", "FigureEight", "Step", "Waypoints", "load_waypoints", "Certificate", "certify", "TuneResult", "tune",
    "plots", "__version__",
    "RotorLayout", "RotorLimits", "allocation", "saturate", "RotorQuadLoad", "Aerodynamics", "Dryden", "Wind",
]
