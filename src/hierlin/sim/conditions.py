"""Options of the simulation loops, as data: the ODE solver (:class:`Solver`), sample-and-hold
control (:class:`SampleAndHold`: rate, delay, actuator limits, seeded measurement noise,
external forces on the load and the drone: constant, gust, seeded random), the MuJoCo plant
(:class:`MujocoOptions`). Model mismatch needs no option: pass a plant whose parameters differ
from the controller's.

With a :class:`SampleAndHold`, the run is integrated interval by interval between control
instants with classical RK4 substeps (:mod:`hierlin.sim.sampled`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from hierlin._util import positive_number
from hierlin.errors import InvalidInputError
from hierlin.quadload.actuation import ActuatorLimits
from hierlin.quadload.model import STATE_NAMES
from hierlin.quadload.state import CABLE, F_DRONE, F_LOAD, OMEGA, OMEGA_B, QUAT, STATE_DIM, V_L, X_L
from hierlin.vehicles.wind import Aerodynamics

__all__ = ["check_law_for_loop", "ActuatorLimits", "MeasurementNoise", "Disturbance", "Solver", "SampleAndHold",
           "MujocoOptions", "Checks", "MAX_SAMPLES", "MAX_SUBSTEPS", "check_held_work"]


def _seed(name, v):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
        raise InvalidInputError(f"{name} must be a nonnegative integer (NumPy's SeedSequence entropy); "
                                f"got {name} = {v!r}")


@dataclass(frozen=True)
class MeasurementNoise:
    """Gaussian noise on the measured state (standard deviations per block), seeded; the noisy
    state is put back on the manifold (unit q and p, omega ⟂ p) before the controller sees it.

    Parameters
    ----------
    position : float
        On x_L, m.
    velocity : float
        On v_L, m/s.
    attitude : float
        On the quaternion components (before normalization).
    rate : float
        On Omega_B, rad/s.
    cable : float
        On p (before normalization).
    cable_rate : float
        On omega, rad/s.
    seed : int
    """

    position: float = 0.0
    velocity: float = 0.0
    attitude: float = 0.0
    rate: float = 0.0
    cable: float = 0.0
    cable_rate: float = 0.0
    seed: int = 0

    def __post_init__(self):
        self.std()
        _seed("seed", self.seed)

    def std_for(self, plant) -> np.ndarray:
        """The per-state standard deviations for ``plant``: the blocks above for the quad-load
        layout (``plant.state_names`` of :class:`~hierlin.quadload.model.QuadLoad`)."""
        names = tuple(getattr(plant, "state_names", ()))
        if names[:19] == STATE_NAMES and len(names) > 19 and hasattr(plant, "controller_state"):
            return np.concatenate([self.std(), np.zeros(len(names) - 19)])  # noise on what is measured
        if names != STATE_NAMES:
            raise InvalidInputError(
                f"MeasurementNoise is defined on the quad-load state blocks; {type(plant).__name__} has "
                "another state layout (add the noise in your own controller wrapper)")
        return self.std()

    def std(self) -> np.ndarray:
        s = np.zeros(STATE_DIM)
        s[QUAT], s[OMEGA_B], s[X_L], s[V_L] = self.attitude, self.rate, self.position, self.velocity
        s[CABLE], s[OMEGA] = self.cable, self.cable_rate
        if np.any(s < 0) or not np.all(np.isfinite(s)):
            raise InvalidInputError(f"noise standard deviations must be finite and nonnegative; got {self!r}")
        return s


@dataclass(frozen=True)
class Disturbance:
    """External forces (N, world frame) on the load and on the drone.

    Parameters
    ----------
    load, drone : tuple of 3 floats
        Constant forces.
    gust_load, gust_drone : tuple of 3 floats
        Amplitude of a (1 - cos) gust on [gust_start, gust_start + gust_duration].
    gust_start, gust_duration : float
        In s.
    random_load, random_drone : float
        Standard deviation of a seeded random force, piecewise constant over ``random_hold`` s.
    random_hold : float
        In s: each random value holds this long. The held loops do not end a substep at its
        jumps, so a run with a random force is first-order accurate in the substep (measured in
        docs/vehicle.md, "Random forces and the substep"): compare loops on smooth forces, or
        shorten ``max_substep``.
    seed : int
    """

    load: tuple = (0.0, 0.0, 0.0)
    drone: tuple = (0.0, 0.0, 0.0)
    gust_load: tuple = (0.0, 0.0, 0.0)
    gust_drone: tuple = (0.0, 0.0, 0.0)
    gust_start: float = 0.0
    gust_duration: float = 1.0
    random_load: float = 0.0
    random_drone: float = 0.0
    random_hold: float = 0.1
    seed: int = 0
    # the draws by row, filled as the run reads them; not an init field, so that
    # dataclasses.replace (a new seed) starts an empty table instead of sharing this one
    _table: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        for name in ("load", "drone", "gust_load", "gust_drone"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise InvalidInputError(f"{name} must be 3 finite forces in N (world frame); got {getattr(self, name)!r}")
        for name in ("gust_start", "random_load", "random_drone"):
            v = getattr(self, name)
            if not np.isfinite(v) or (name != "gust_start" and v < 0):
                raise InvalidInputError(f"{name} must be finite{'' if name == 'gust_start' else ' and nonnegative'}; "
                                        f"got {name} = {v!r}")
        for name in ("gust_duration", "random_hold"):
            positive_number(name, getattr(self, name))
        _seed("seed", self.seed)

    def forces(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        F_L = np.array(self.load, dtype=float)
        F_B = np.array(self.drone, dtype=float)
        if self.gust_duration > 0 and self.gust_start <= t <= self.gust_start + self.gust_duration:
            s = 0.5 * (1 - np.cos(2 * np.pi * (t - self.gust_start) / self.gust_duration))
            F_L = F_L + s * np.asarray(self.gust_load)
            F_B = F_B + s * np.asarray(self.gust_drone)
        if self.random_load or self.random_drone:
            k = int(np.floor(t / self.random_hold))
            if k not in self._table:
                rng = np.random.default_rng(np.random.SeedSequence([self.seed, k]))
                self._table[k] = rng.normal(size=6)
            r = self._table[k]
            F_L = F_L + self.random_load * r[F_LOAD]
            F_B = F_B + self.random_drone * r[F_DRONE]
        return F_L, F_B


@dataclass(frozen=True)
class Solver:
    """The ODE loops' solver: a SciPy ``OdeSolver`` name and its tolerances.

    Parameters
    ----------
    method : str
        "DOP853" (default), "RK45", "RK23", "Radau", "BDF", "LSODA".
    rtol, atol : float
        Tolerances (defaults 1e-10, 1e-12).
    max_step : float
        Largest step in s (default inf).
    dt : float or None
        Spacing of the samples a run returns where ``t_eval`` is not given (None: 0.01 s).
    """

    method: str = "DOP853"
    rtol: float = 1e-10
    atol: float = 1e-12
    max_step: float = np.inf
    dt: float | None = None

    def __post_init__(self):
        methods = ("DOP853", "RK45", "RK23", "Radau", "BDF", "LSODA")
        if self.method not in methods:
            raise InvalidInputError(f"method must be one of {sorted(methods)}; got {self.method!r}")
        object.__setattr__(self, "rtol", positive_number("rtol", self.rtol))
        object.__setattr__(self, "atol", positive_number("atol", self.atol))
        object.__setattr__(self, "max_step", positive_number("max_step", self.max_step, allow_inf=True))
        if self.dt is not None:
            object.__setattr__(self, "dt", positive_number("dt", self.dt))


@dataclass(frozen=True)
class SampleAndHold:
    """Sample-and-hold control and the realistic conditions that come with it.

    Parameters
    ----------
    control_rate : float
        Hz; the input is held over 1 / control_rate s.
    delay : float
        Measurement delay in s, rounded to the nearest whole number of control periods
        (halves up; :attr:`delay_periods`; the result's settings record the delay applied).
    limits : ActuatorLimits, optional
    noise : MeasurementNoise, optional
    disturbance : Disturbance, optional
    max_substep : float
        Largest RK4 substep in s (default 1 ms).
    aero : Aerodynamics, optional
        Drag and wind (:class:`hierlin.vehicles.wind.Aerodynamics`): forces on the load and
        the drone that depend on the state (their airspeeds); the Python hold only.
    """

    control_rate: float
    delay: float = 0.0
    limits: ActuatorLimits | None = None
    noise: MeasurementNoise | None = None
    disturbance: Disturbance | None = None
    max_substep: float = 1e-3
    aero: Aerodynamics | None = None

    def __post_init__(self):
        object.__setattr__(self, "control_rate", positive_number("control_rate", self.control_rate))
        d = self.delay
        if isinstance(d, bool) or not isinstance(d, (int, float, np.floating, np.integer)) \
                or not np.isfinite(d) or d < 0:
            raise InvalidInputError(f"delay must be a nonnegative number of s; got delay = {d!r}")
        object.__setattr__(self, "delay", float(d))
        object.__setattr__(self, "max_substep", positive_number("max_substep", self.max_substep))
        if isinstance(self.noise, MeasurementNoise):
            self.noise.std()  # its values are checked here, not in the middle of a run
        hints = {"limits": " (on [f, M]; per-rotor limits belong to the plant: RotorQuadLoad(limits=RotorLimits(...)), "
                           "None there: unlimited rotors)", "aero": " (hierlin.vehicles.wind)"}
        for name, cls in (("limits", ActuatorLimits), ("noise", MeasurementNoise),
                          ("disturbance", Disturbance), ("aero", Aerodynamics)):
            v = getattr(self, name)
            if v is not None and not isinstance(v, cls):
                raise InvalidInputError(f"{name} must be of type {cls.__name__}{hints.get(name, '')} or None; "
                                        f"got {v!r}")


    @property
    def delay_periods(self) -> int:
        """The delay in whole control periods (rounded to the nearest, halves up)."""
        return int(np.floor(self.delay * self.control_rate + 0.5))


#: Largest number of samples a run may record (about 150 MB of states for n = 19).
MAX_SAMPLES = 1_000_000
#: Largest number of RK4 substeps of a sample-and-hold run (hours of work).
MAX_SUBSTEPS = 1e8


def check_held_work(sampling: SampleAndHold, t_end: float, what: str = "sample-and-hold") -> None:
    """Refuse a sample-and-hold run of length t_end that would record more than
    :data:`MAX_SAMPLES` instants or take more than :data:`MAX_SUBSTEPS` RK4 substeps, or whose
    Dryden turbulence is generated over less than the run (before any work or allocation, in
    every held loop: the Python and the compiled hold, MuJoCo, the slack cable's), naming the
    numbers and the fix.

    Parameters
    ----------
    sampling : SampleAndHold
    t_end : float
        The run's length in s.
    what : str
        How the message names the run.
    """
    instants = t_end * sampling.control_rate
    if instants + 1 > MAX_SAMPLES:
        raise InvalidInputError(
            f"{what} over t_end = {t_end:g} s at control_rate = {sampling.control_rate:g} Hz records "
            f"{instants:.3g} samples (one per control instant), more than {MAX_SAMPLES:,}: shorten t_end or "
            "lower control_rate")
    work = t_end / min(1.0 / sampling.control_rate, sampling.max_substep)
    if work > MAX_SUBSTEPS:
        raise InvalidInputError(
            f"{what} over t_end = {t_end:g} s needs about {work:.3g} RK4 substeps (at most max_substep = "
            f"{sampling.max_substep:g} s each), more than {MAX_SUBSTEPS:.0e}: shorten t_end or raise max_substep")
    turbulence = getattr(getattr(sampling.aero, "wind", None), "turbulence", None)
    if turbulence is not None:
        turbulence.velocity(np.array([t_end]))  # refused past its duration, by name


@dataclass(frozen=True)
class Checks:
    """When every loop ends a run early (the shared :class:`~hierlin.sim.events.Watch`).

    Parameters
    ----------
    norm_tol : float
        The run ends with ``Status.NORM_DRIFT`` when a constraint the plant declares (unit
        norms, orthogonality) is violated by more than this (default 1e-6).
    singular_margin : float
        The run also ends, with the status of that monitor, when a monitor (beta1, det beta2,
        R(3,3), N1, the tension) falls below ``singular_margin`` times its initial magnitude
        without changing sign: some conditions are approached asymptotically (default 1e-6;
        0 disables it).
    """

    norm_tol: float = 1e-6
    singular_margin: float = 1e-6

    def __post_init__(self):
        object.__setattr__(self, "norm_tol", positive_number("norm_tol", self.norm_tol))
        m = self.singular_margin
        if isinstance(m, bool) or not isinstance(m, (int, float, np.floating)) or not 0 <= m < 1:
            raise InvalidInputError(f"singular_margin must be in [0, 1); got singular_margin = {m!r}")
        object.__setattr__(self, "singular_margin", float(m))


@dataclass(frozen=True)
class MujocoOptions:
    """The MuJoCo plant (:mod:`hierlin.sim.mujoco`): its RK4 step.

    Parameters
    ----------
    timestep : float
        MuJoCo's step in s (default 1 ms; the control period must be a multiple).
    """

    timestep: float = 1e-3

    def __post_init__(self):
        object.__setattr__(self, "timestep", positive_number("timestep", self.timestep))


def check_law_for_loop(controller, declared, sampling):
    """Refuse a sampled-data law at another rate than the loop's and warn where a robust law is
    built for other limits or another delay than the loop applies, or where the loop's delay
    is not a whole number of periods (every held loop: the rigid plant's and the slack
    cable's); ``declared`` is the law's :class:`~hierlin.control.protocols.Sampling` (or None);
    the law's rate (or None)."""
    law_rate = None if declared is None else declared.rate
    if law_rate is not None and sampling is not None and sampling.control_rate != law_rate:
        name = type(controller).__name__
        fix = declared.rebuild or "the law for rate="
        rebuilt = f"{fix}{sampling.control_rate:g}" + ")" * max(0, fix.count("(") - fix.count(")"))
        how = "predicts over its own period" if declared.predicts else "acts once a period"
        raise InvalidInputError(
            f"the {name} is built for rate = {law_rate:g} Hz (it {how}); the loop holds its "
            f"input at control_rate = {sampling.control_rate:g} Hz: pass control_rate={law_rate:g} (hl.fly) or "
            f"sampling=SampleAndHold({law_rate:g}) (hl.simulate, simulate_batch), or build the law "
            f"for the loop's rate: {rebuilt}")
    if sampling is not None and sampling.delay > 0:
        periods = sampling.delay * sampling.control_rate
        if abs(periods - sampling.delay_periods) > 1e-6:
            warnings.warn(f"delay = {sampling.delay:g} s is {periods:g} control periods at {sampling.control_rate:g} "
                          f"Hz; the loop delays the measurement by whole periods: {sampling.delay_periods} "
                          f"({sampling.delay_periods / sampling.control_rate:g} s)", RuntimeWarning, stacklevel=3)
    if declared is not None and declared.predicts and sampling is not None:
        loop_limits, law_limits = sampling.limits, declared.limits
        name = type(controller).__name__
        if loop_limits != law_limits:
            design = getattr(controller, "design", None)
            why = ("its estimate then reads the saturation as a disturbance"
                   if getattr(design, "observer_bandwidth", None) else
                   "its averaging prediction then holds another input than the loop")
            if loop_limits is None:
                text = (f"the {name} predicts with limits ({law_limits!r}) the loop does not apply "
                        f"(limits=None): {why}; pass the same limits= to simulate, or build the law without them")
            else:
                text = (f"the loop limits the input (limits=) but the {name} predicts with other limits "
                        f"({law_limits!r}): {why}; build it with robust_controller(..., limits=the same "
                        f"ActuatorLimits)")
            warnings.warn(text, RuntimeWarning, stacklevel=3)
        if sampling.delay_periods != declared.delay_periods:
            warnings.warn(f"the loop delays the measurement by {sampling.delay_periods} control period(s) but the "
                          f"{name} is built for {declared.delay_periods}: its predictions compare "
                          f"states of different instants; build it with robust_controller(..., delay=the loop's "
                          f"delay)", RuntimeWarning, stacklevel=3)
    return law_rate
