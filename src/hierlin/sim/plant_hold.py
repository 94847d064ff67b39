"""The quad-load plant held over one control period in C, for the Python sample-and-hold loop
(:func:`hierlin.sim.sampled.run_sampled`): :func:`compiled_hold` binds the hold of
:func:`hierlin.codegen.flight_context.bind_hold` to one run's plant. The flight context's plant
part (:func:`~hierlin.codegen.flight_context.plant_context`, :func:`packed_params`) is owned by
:mod:`hierlin.codegen.flight_context` and re-exported here.
"""

from __future__ import annotations

from hierlin.codegen.flight_context import (MAX_TABLE_ROWS, bind_hold, packed_params, plant_context,
                                            table_rows)
from hierlin.control.protocols import declared_c_form, declared_taut_c_form

__all__ = ["packed_params", "plant_context", "compiled_hold", "table_rows", "MAX_TABLE_ROWS"]


def compiled_hold(plant, disturbance, t_end, aero=None, *, taut=False):
    """The C hold of one run, or None where the Python hold must integrate: a plant without a C
    form (``c_form()``: a :class:`~hierlin.quadload.model.QuadLoad` and a
    :class:`~hierlin.vehicles.rotorcraft.RotorQuadLoad` of one have one, a subclass or a
    user's plant none; with ``taut``, a hybrid plant's ``taut_c_form()``, the hold of its taut
    mode), or no hold extension (no C compiler:
    :func:`hierlin.codegen.hold_kernel.hold_module`).

    Parameters
    ----------
    plant : Plant
        The run's plant.
    disturbance : Disturbance or None
        The run's external forces.
    t_end : float
        The run's length in s.
    aero : Aerodynamics, optional
        The run's drag and wind.
    taut : bool
        The taut mode of a hybrid plant (the slack-cable loop's taut stretches).

    Returns
    -------
    callable or None
        The hold of :func:`~hierlin.codegen.flight_context.bind_hold` for the plant's
        parameters (and rotors).
    """
    form = declared_taut_c_form(plant) if taut else declared_c_form(plant)
    if form is None:
        return None
    return bind_hold(form.params, disturbance, t_end, aero=aero, rotors=form.rotors)
