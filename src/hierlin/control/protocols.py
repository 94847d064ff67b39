"""The written contracts between hierlin's parts, as :class:`typing.Protocol` classes.

A simulation loop (:mod:`hierlin.sim`) talks to a **Plant** and a **Controller** through these
members only; a **Reference** supplies the signals a controller tracks. Every shipped plant,
controller and reference satisfies them (``tests/test_contracts.py``); a user's own object does
when it has the members below. ``docs/contracts.md`` explains each member with an example.

Plant
    ``state_dim``, ``input_dim``, ``state_names``; ``validate_state(x, name)`` (raises
    :class:`~hierlin.errors.InvalidInputError`); ``dynamics_unchecked(x, u)`` (x (n,), u (m,)
    -> xdot (n,)); ``project(x)`` (the nearest state on the plant's manifold);
    ``constraints()`` (:class:`~hierlin.constraints.UnitNorm` / ``Orthogonal`` it keeps: the
    loops report ``NORM_DRIFT`` past ``norm_tol``); ``monitor_specs()`` and
    ``monitor_values(t, x, u)`` (its own conditions, e.g. the cable tension; (n_mon,) for a
    state, (K, n_mon) for a batch). Optional: ``c_form()`` (a
    :class:`~hierlin.quadload.model.PlantCForm`: the quad-load physics the compiled loops
    integrate in C, or None); ``hybrid`` (True: the plant switches modes, e.g. a cable that
    goes slack, and ``hl.simulate`` hands it to the hybrid loop) and, for a hybrid plant,
    ``taut_c_form()`` (the PlantCForm of its taut mode: the hybrid loop holds taut stretches in
    C with it, or None).

Controller
    ``reference``; ``__call__(t, x)`` (validated: raises on bad input and at singular states);
    ``control_unchecked(t, x)`` (no validation, a loop's fast path; a singular state may raise
    :class:`~hierlin.errors.SingularStateError` or return non-finite values). Optional:
    ``monitor_specs()`` / ``monitor_values(t, x, d)`` / ``monitor_values_batch(t, X)`` (its
    singularity monitors), ``evaluate_fast(t, x)`` (an object with ``.u`` that
    ``monitor_values`` reuses), ``control_batch(t, X)``, ``reset()`` (a stateful controller is
    reset before every run and then called at nondecreasing times), ``sampling`` (a
    :class:`Sampling`: a sampled-data law's rate, the delay and limits it is built for, and
    whether it keeps a state; the loops read the rate from here, so it is never passed twice),
    ``flight_kernel()`` (a :class:`FlightKernel`: the compiled law the C flight evaluates for
    it, or None).

Reference
    ``output_names`` (the signal columns, ``("x_d", "y_d", "z_d", "psi_d")`` for every shipped
    reference); ``derivatives(t, order)`` -> ``np.shape(t) + (order + 1, n_outputs)``;
    ``max_order`` (None: any order); ``smoothness()`` (continuous derivatives everywhere);
    ``c_form()`` ((kind, parameters) the compiled kernels evaluate themselves, or None).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from hierlin.errors import InvalidInputError
from hierlin.quadload.actuation import ActuatorLimits
from hierlin.quadload.model import PlantCForm

__all__ = ["Plant", "Controller", "Reference", "Sampling", "FlightKernel", "declared_sampling", "declares_state",
           "state_declaration", "declared_flight_kernel", "declared_c_form", "satisfies"]


@runtime_checkable
class Plant(Protocol):
    """What a simulation loop needs of the system it integrates (see the module docstring)."""

    state_dim: int
    input_dim: int
    state_names: tuple

    def validate_state(self, x, name: str = "x") -> np.ndarray: ...

    def dynamics_unchecked(self, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...

    def project(self, x) -> np.ndarray: ...

    def constraints(self) -> tuple: ...

    def monitor_specs(self) -> tuple: ...

    def monitor_values(self, t, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class Controller(Protocol):
    """What a simulation loop needs of a controller (see the module docstring)."""

    reference: Any

    def __call__(self, t, x) -> np.ndarray: ...

    def control_unchecked(self, t: float, x: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class Sampling:
    """What a sampled-data law declares about its sampling: the one owner of its rate, the
    measurement delay and the actuator limits it is built for. A loop reads it from the law's
    ``sampling`` attribute: ``simulate(plant, law, x0, t_end)`` flies a stateful law held at its
    rate with its delay and limits (no ``control_rate`` to pass again), a loop at another rate is
    refused, and a loop that applies another delay or other limits than a predicting law is built
    for is warned (an unknown delay is a legitimate experiment). A continuous-time law has no
    ``sampling`` (or None).

    Parameters
    ----------
    rate : float
        The control rate in Hz the law is built for (it acts once a period 1 / rate).
    delay_periods : int
        Whole control periods of measurement delay the law is built for (default 0).
    limits : ActuatorLimits or None
        The limits the law predicts with (None: none).
    stateful : bool
        The law keeps a state updated at its control instants (integrals, estimates, modes), so
        it cannot be called at a continuous-time solver's trial points; without loop options
        ``simulate`` flies it held at ``rate``.
    predicts : bool
        The law's predictions use ``delay_periods`` and ``limits`` (a loop with others is warned).
    rebuild : str
        How to build the law for another rate, for the refusal's text (e.g.
        ``"robust_controller(model, reference, rate="``).

    Examples
    --------
    >>> from hierlin.control.protocols import Sampling
    >>> s = Sampling(rate=100.0, delay_periods=1, stateful=True)
    >>> s.period, s.delay
    (0.01, 0.01)
    """

    rate: float
    delay_periods: int = 0
    limits: ActuatorLimits | None = None
    stateful: bool = False
    predicts: bool = False
    rebuild: str = ""

    def __post_init__(self):
        r = self.rate
        if isinstance(r, bool) or not isinstance(r, (int, float, np.integer, np.floating)) or not (
                math.isfinite(r) and r > 0):
            raise InvalidInputError(f"Sampling.rate must be a positive finite number of Hz; got rate = {r!r}")
        object.__setattr__(self, "rate", float(r))
        d = self.delay_periods
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 0:
            raise InvalidInputError(f"Sampling.delay_periods must be a nonnegative integer (whole periods); "
                                    f"got delay_periods = {d!r}")
        object.__setattr__(self, "delay_periods", int(d))
        if self.limits is not None and not isinstance(self.limits, ActuatorLimits):
            raise InvalidInputError(f"Sampling.limits must be an ActuatorLimits or None; got {self.limits!r}")
        for name in ("stateful", "predicts"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidInputError(f"Sampling.{name} must be True or False; got {getattr(self, name)!r}")

    @property
    def period(self) -> float:
        """1 / rate, s."""
        return 1.0 / self.rate

    @property
    def delay(self) -> float:
        """The delay in s: delay_periods / rate."""
        return self.delay_periods / self.rate


def declared_sampling(controller) -> Sampling | None:
    """A controller's :class:`Sampling` (None for a continuous-time law); an
    :class:`~hierlin.errors.InvalidInputError` where its ``sampling`` is something else."""
    try:
        s = getattr(controller, "sampling", None)
    except Exception as exc:  # noqa: BLE001 - a user's property that raises
        raise InvalidInputError(f"reading {type(controller).__name__}.sampling raised {type(exc).__name__}: {exc}; "
                                "it must be a hierlin.control.protocols.Sampling or None") from None
    if s is not None and not isinstance(s, Sampling):
        raise InvalidInputError(f"controller.sampling must be a hierlin.control.protocols.Sampling or None; "
                                f"{type(controller).__name__} has sampling = {s!r}")
    return s


def state_declaration(controller) -> bool | None:
    """What a law declares of its state between calls: True (it keeps one: one object cannot
    serve two loops at once), False (it declares none) or None (it says nothing). Its
    :class:`Sampling` says ``stateful``; a law without one says it with a ``stateful`` attribute
    of True or False (the supervised law over a continuous-time primary: True; the shipped
    static laws: False). An :class:`~hierlin.errors.InvalidInputError` for another value."""
    s = declared_sampling(controller)
    if s is not None and s.stateful:
        return True
    try:
        flag = getattr(controller, "stateful", None)
    except Exception as exc:  # noqa: BLE001 - a user's property that raises
        raise InvalidInputError(f"reading {type(controller).__name__}.stateful raised {type(exc).__name__}: {exc}; "
                                "it must be True or False (or absent)") from None
    if flag is not None and not isinstance(flag, (bool, np.bool_)):
        raise InvalidInputError(f"{type(controller).__name__}.stateful must be True or False (whether the law keeps "
                                f"a state between its calls); got {flag!r}")
    if flag is not None:
        return bool(flag)
    return False if s is not None else None


def declares_state(controller) -> bool:
    """Whether a law declares that it keeps a state between its calls
    (:func:`state_declaration` is True)."""
    return state_declaration(controller) is True


@dataclass(frozen=True)
class FlightKernel:
    """What a law declares to the compiled sample-and-hold flight (its ``flight_kernel()``;
    without one, or None, the Python loops fly it): the compiled law the C loop evaluates and
    how.

    Parameters
    ----------
    law : LinearizingController
        The law whose compiled kernel (``law.kernel_handle()``) the C loop evaluates.
    substeps : int
        RK4 steps of the prediction over each period whose Simpson average is the held input
        (a :class:`~hierlin.control.baselines.SampledDataController`); 0: the law's value at
        the instant is held.
    monitors : int or None
        Which of the law's monitors the C loop computes
        (:data:`hierlin.codegen.abi.FLIGHT_MONITORS_NONE` / ``_LINEARIZING`` /
        ``_HIERARCHICAL``); None: the shared Watch computes them from the samples.
    model_params : QuadLoadParams or None
        The quad-load parameters of the law's model (its prediction and monitors read them),
        None where the law's model is not the quad-load.
    prediction_step : float
        The prediction's RK4 step in s (with ``substeps``).
    weights : tuple of float
        The average's weights over the ``substeps + 1`` predicted points (with ``substeps``).
    hand_back : tuple of float or None
        A supervisor's exit floors (:data:`hierlin.control.supervised.CONDITIONS`' order): the
        C loop flies ``law`` (a compiled robust law, the supervisor's primary) and stops where a
        normalized condition comes within 1e-9 of its floor or below — the Python loop then
        flies the run from its start with the supervisor itself, which decides.
    admits : callable or None
        ``admits(plant, x0, sampling) -> bool``: whether the C loop may fly this flight at all
        (a supervisor: its capture test accepts the start, the primary flies from t = 0); a
        flight it does not admit flies in the Python loop.
    batch_only : bool
        Only the flights of a batch fly in C (a single flight leaves the law's own state, its
        modes, as the Python loop leaves it: the Python loop flies it).
    """

    law: Any = field(repr=False)
    substeps: int = 0
    monitors: int | None = None
    model_params: Any = None
    prediction_step: float = 0.0
    weights: tuple = ()
    hand_back: tuple | None = None
    admits: Any = field(default=None, repr=False)
    batch_only: bool = False


def _declared(obj, method: str, cls, role: str):
    """``obj.method()`` where obj has the method (None where it has not); an InvalidInputError
    naming it where it returns something else than a ``cls`` or None."""
    fn = getattr(obj, method, None)
    value = fn() if callable(fn) else None
    if value is not None and not isinstance(value, cls):
        raise InvalidInputError(f"{role}.{method}() must return a {cls.__module__}.{cls.__name__} or None; "
                                f"{type(obj).__name__} returned {value!r}")
    return value


def declared_taut_c_form(plant) -> PlantCForm | None:
    """A hybrid plant's C form of its taut mode (``taut_c_form()``; None where it declares
    none): the hybrid loop holds its taut stretches in C with it."""
    return _declared(plant, "taut_c_form", PlantCForm, "plant")


def declared_flight_kernel(controller) -> FlightKernel | None:
    """A controller's :class:`FlightKernel` (None where it declares none); an
    :class:`~hierlin.errors.InvalidInputError` where its ``flight_kernel()`` returns something else."""
    return _declared(controller, "flight_kernel", FlightKernel, "controller")


def state_snapshot(controller):
    """``(controller.restore, controller.snapshot())`` for a stateful law that declares them (its
    whole state, to put back after a run that must leave it alone), else None."""
    take, put = getattr(controller, "snapshot", None), getattr(controller, "restore", None)
    return (put, take()) if callable(take) and callable(put) else None


def declared_c_form(plant) -> PlantCForm | None:
    """A plant's :class:`~hierlin.quadload.model.PlantCForm` (None where it declares none); an
    :class:`~hierlin.errors.InvalidInputError` where its ``c_form()`` returns something else."""
    return _declared(plant, "c_form", PlantCForm, "plant")


@runtime_checkable
class Reference(Protocol):
    """What a controller needs of a reference (see the module docstring)."""

    output_names: tuple
    max_order: Any

    def derivatives(self, t, order: int) -> np.ndarray: ...

    def smoothness(self) -> int: ...

    def c_form(self): ...


def satisfies(obj, protocol) -> list[str]:
    """The members of ``protocol`` that ``obj`` lacks (empty: it satisfies the contract)."""
    names = [n for n in protocol.__annotations__] + [
        n for n, v in vars(protocol).items() if callable(v) and not n.startswith("_")]
    if protocol is Controller:
        names.append("__call__")
    return [n for n in dict.fromkeys(names) if not hasattr(obj, n)]
