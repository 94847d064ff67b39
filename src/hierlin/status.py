"""How a run ends: the :class:`Status` every simulation loop reports (one owner, below the
plants, controllers and loops that name it)."""

from __future__ import annotations

import enum

__all__ = ["Status"]


class Status(enum.Enum):
    """How a run ended."""

    COMPLETED = "completed"
    SINGULAR_BETA1 = "singular beta1"
    SINGULAR_DECOUPLING = "singular decoupling matrix"
    SLACK_CABLE = "slack cable"
    NORM_DRIFT = "norm drift"
    SOLVER_FAILURE = "solver failure"
    NONFINITE_CONTROL = "non-finite control"
    CONTROLLER_ERROR = "controller error"
    #: The run left the reference: a tracked body farther than the loop's ``max_error`` from it
    #: (:func:`hierlin.sim.slack.simulate_slack`); a state that became non-finite is a
    #: ``SOLVER_FAILURE``, as in every loop.
    DIVERGED = "diverged"
