"""The package's exception classes.

Every error raised on purpose by hierlin is an instance of :class:`HierlinError`, so that a
caller can catch everything the package refuses with one ``except`` clause, and each message
names the argument, the value that was refused and what to do instead.

Hierarchy::

    HierlinError
    ├── InvalidInputError (also a ValueError)  bad shape, dtype, NaN/Inf, off-manifold state,
    │                                          nonpositive parameter, short reference, ...
    ├── LinearizationError                     the engine cannot linearize the given layers
    ├── SingularStateError                     beta1 or det(beta2) vanishes at the state
    └── SimulationError                        a run did not complete (raised with throw=True)
"""

from __future__ import annotations

__all__ = [
    "HierlinError",
    "InvalidInputError",
    "LinearizationError",
    "SingularStateError",
    "SimulationError",
    "PlausibilityWarning",
]


class HierlinError(Exception):
    """Base class of every exception hierlin raises on purpose."""


class InvalidInputError(HierlinError, ValueError):
    """An argument has the wrong shape, type or value; the message names it and the fix."""


class LinearizationError(HierlinError):
    """The hierarchical-linearization engine cannot build the requested layers.

    Raised, for instance, when a virtual output has no finite relative degree with respect to
    its layer's inputs, or when a later layer's input enters an earlier layer's chain (the
    layers are then not directionally decoupled).
    """


class SingularStateError(HierlinError):
    """The input transformation is singular at the given state.

    Attributes
    ----------
    which : str
        What is singular: a monitor's name (``"beta1"``, ``"det_beta2"``, ``"det_beta1"`` for a
        user's two-input layer, ``"R33"``, ``"yaw"``, ``"thrust"``, ``"input_bound"``), or any
        name a user's controller gives (default ``"controller"``). ``"beta1"`` ends a run as
        ``SINGULAR_BETA1``, every other name as ``SINGULAR_DECOUPLING``.
    value : float
        The value that was found too small (default NaN: not given).
    t : float
        The time of the evaluation (default NaN: not given).
    condition : str or None
        The physical condition of §3.3 that is met ("N1", "p3", "R33", "pRe3"), where known.
    state : numpy.ndarray or None
        A copy of the state.
    """

    def __init__(self, message: str, *, which: str = "controller", value: float = float("nan"),
                 t: float = float("nan"), condition: str | None = None, state=None):
        super().__init__(message)
        self.which = which
        self.value = value
        self.t = t
        self.condition = condition
        self.state = state


class SimulationError(HierlinError):
    """A simulation ended with a status other than completed (raised when ``throw=True``).

    Attributes
    ----------
    result : SimulationResult
        The partial result up to the point where the run stopped.
    """

    def __init__(self, message: str, *, result=None):
        super().__init__(message)
        self.result = result


class PlausibilityWarning(UserWarning):
    """A value is valid but outside the envelope hierlin documents as plausible (a load 500
    times the drone's mass, a cable of 1 km, ...): probably a unit slip, yet allowed, since
    users fly other vehicles. Silence it with
    ``warnings.filterwarnings("ignore", category=hierlin.errors.PlausibilityWarning)``."""
