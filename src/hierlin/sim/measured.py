"""The measured-state hook: a plant whose state holds more than its controller reads (the rotor
thrusts of :class:`~hierlin.vehicles.rotorcraft.RotorQuadLoad`) says so with a member
``controller_state(x)`` (the part a controller measures, ``x[..., :n]``), and the loops hand the
controller only that part — through :func:`measured_controller`, a view of the controller
whose every state-taking member reads ``plant.controller_state(x)``.
"""

from __future__ import annotations

__all__ = ["MeasuredController", "measured_controller"]

#: The controller members that take a state (or a batch) as their second argument.
_STATE_MEMBERS = ("control_unchecked", "evaluate_fast", "monitor_values", "monitor_values_batch",
                  "trajectory_values", "control_batch")


class MeasuredController:
    """``controller`` seen through ``plant.controller_state`` (see the module docstring); other
    members (reference, gains, closed_loop, reset, ...) are the controller's own. It has no
    compiled kernel of its own: the compiled sample-and-hold flight unwraps it and hands the wrapped
    controller's kernel the quad-load part itself (:mod:`hierlin.sim.flight`)."""

    def __init__(self, plant, controller):
        self.wrapped = controller
        self._measure = plant.controller_state

    def __call__(self, t, x):
        return self.wrapped(t, self._measure(x))

    def kernel_handle(self):
        return None

    def __getattr__(self, name):
        if name in ("wrapped", "_measure"):
            raise AttributeError(name)
        member = getattr(self.wrapped, name)
        if name in _STATE_MEMBERS:
            measure = self._measure

            def read(t, x, *args, **kwargs):
                return member(t, measure(x), *args, **kwargs)
            return read
        return member


def measured_controller(plant, controller):
    """``controller`` as the loops hand it states of ``plant``: wrapped in
    :class:`MeasuredController` when the plant has ``controller_state``, else itself (and never
    wrapped twice)."""
    if not hasattr(plant, "controller_state") or isinstance(controller, MeasuredController):
        return controller
    return MeasuredController(plant, controller)
