"""The flight context's plant part (:data:`hierlin.codegen.abi.FLIGHT_LAYOUT`): the quad-load's
parameters, the disturbance, the drag and wind, the rotors, the seeded random force table
(:func:`plant_context`), shared by the compiled flight (:mod:`hierlin.sim.flight`), the hold of
:mod:`hierlin.codegen.hold_kernel` (:func:`bind_hold`) and the robust law's C export.

The C performs the Python hold's operations in their order (the generated plant is the Python
model's arithmetic, ``plant.c`` the RK4 substeps of :func:`hierlin.engine.hold.hold_interval`),
so the bound hold returns the Python hold's states (``tests/test_hold_c.py`` checks it on random
states, inputs, forces and parameter sets). The disturbance and the aerodynamics are read by
their public fields (the loops' option objects); the rotors by the plant's public allocation.
"""


from __future__ import annotations

import numpy as np

from hierlin.codegen.abi import FLIGHT_LAYOUT, FLIGHT_N_PARAMS, FlightStatus
from hierlin.codegen.hold_kernel import hold_module
from hierlin.errors import HierlinError
from hierlin.quadload.state import STATE_DIM

__all__ = ["packed_params", "plant_context", "table_rows", "MAX_TABLE_ROWS", "bind_hold"]


def packed_params(P) -> np.ndarray:
    """[m_B, m_L, l, g, J, J^-1] (row-major), the values QuadLoad's Python dynamics use.

    Parameters
    ----------
    P : QuadLoadParams

    Returns
    -------
    numpy.ndarray, (:data:`hierlin.codegen.abi.FLIGHT_N_PARAMS`,)
    """
    J = P.J
    return np.concatenate([[P.m_B, P.m_L, P.l, P.g], J.ravel(), np.linalg.inv(J).ravel()])


def plant_context(params, disturbance, t_end, n_x=STATE_DIM, *, aero=None, rotors=None):
    """A flight context (:data:`hierlin.codegen.abi.FLIGHT_LAYOUT`, ``n_x`` noise entries)
    holding the plant's part: the quad-load's parameters, the disturbance and the drag and
    wind, every other field zero; and the table of the random forces and the turbulence.

    Parameters
    ----------
    params : QuadLoadParams or None
        The plant's parameters (None: left zero, for a plant that is not a QuadLoad).
    disturbance : Disturbance or None
        The external forces.
    t_end : float
        The run's length in s: the table has every row a time up to it can meet.
    n_x : int
        The state's entries (the noise's standard deviations at the context's end).
    aero : Aerodynamics, optional
        Drag and wind (:mod:`hierlin.vehicles.wind`); a Dryden turbulence's series
        (:meth:`~hierlin.vehicles.wind.Dryden.series`, three values a grid point) follows the
        random forces' rows in the table, from row ``turb_row`` on.
    rotors : RotorQuadLoad, optional
        Its rotors and motors (the allocation and its inverse, the limits, tau; the plant kind
        2 of the flight context).

    Returns
    -------
    (numpy.ndarray, numpy.ndarray or None)
        The context and the table ((rows, 6), row k < n_table drawn from
        ``SeedSequence([seed, k])`` as :meth:`Disturbance.forces` draws it, then the
        turbulence; None without random forces or turbulence).

    Raises
    ------
    InvalidInputError
        A turbulence generated over less than t_end (as its ``velocity`` refuses such a time).
    """
    L = FLIGHT_LAYOUT
    fc = np.zeros(L["std"] + n_x)
    if params is not None:
        fc[L["params"]:L["params"] + FLIGHT_N_PARAMS] = packed_params(params)
    table = None
    dist = disturbance
    if dist is not None:
        fc[L["disturbance"]] = 1.0
        for name in ("load", "drone", "gust_load", "gust_drone"):
            fc[L[name]:L[name] + 3] = getattr(dist, name)
        for name in ("gust_start", "gust_duration", "random_load", "random_drone", "random_hold"):
            fc[L[name]] = getattr(dist, name)
        if dist.random_load or dist.random_drone:
            # every row the loop can meet: the substeps' times stay within a rounding of t_end
            n_rows = table_rows(dist, t_end)
            table = np.array([np.random.default_rng(np.random.SeedSequence([dist.seed, k])).normal(size=6)
                              for k in range(n_rows)])
            fc[L["n_table"]] = n_rows
    if aero is not None:
        table = _pack_aero(fc, aero, t_end, table)
    if rotors is not None:
        _pack_rotors(fc, rotors)
    return fc, table


def _pack_rotors(fc, plant):
    """A RotorQuadLoad's rotors into the context: its allocation matrix and inverse (the plant's
    own, :func:`hierlin.vehicles.rotors.allocation`), limits and motor constant."""
    L = FLIGHT_LAYOUT
    fc[L["plant"]] = 2.0
    A, Ai = plant.allocation
    fc[L["alloc"]:L["alloc"] + 16] = A.ravel()
    fc[L["alloc_inv"]:L["alloc_inv"] + 16] = Ai.ravel()
    if plant.limits is not None:
        fc[L["rotor_limits"]], fc[L["t_min"]], fc[L["t_max"]] = 1.0, plant.limits.t_min, plant.limits.t_max
    fc[L["tau"]] = plant.tau


def _pack_aero(fc, aero, t_end, table):
    """Aerodynamics into the context; the table with the turbulence's series appended."""
    L = FLIGHT_LAYOUT
    fc[L["aero"]] = 1.0
    for name in ("rho", "load_cda", "drone_cda", "rotor_drag"):
        fc[L[name]] = getattr(aero, name)
    wind = aero.wind
    if wind is None:
        return table
    fc[L["wind"]] = 1.0
    fc[L["wind_mean"]:L["wind_mean"] + 3] = wind.mean
    fc[L["wind_gust"]:L["wind_gust"] + 3] = wind.gust
    fc[L["wind_gust_start"]], fc[L["wind_gust_duration"]] = wind.gust_start, wind.gust_duration
    turb = wind.turbulence
    if turb is None:
        return table
    turb.velocity(np.array([t_end]))  # refused past its duration, as the Python loop would be
    _, U = turb.series()
    flat = np.zeros(-(-U.size // 6) * 6)
    flat[:U.size] = U.ravel()
    rows = 0 if table is None else len(table)
    fc[L["turbulence"]] = 1.0
    fc[L["wind_axes"]:L["wind_axes"] + 9] = wind.axes.ravel()
    fc[L["turb_row"]], fc[L["turb_n"]], fc[L["turb_dt"]] = rows, len(U), turb.dt
    series = flat.reshape(-1, 6)
    return series if table is None else np.concatenate([table, series])


#: Most rows of random forces drawn up front for a compiled hold or flight (drawing them all takes
#: about a second); a shorter random_hold is left to the Python loop, which draws the rows it meets.
MAX_TABLE_ROWS = 100_000


def table_rows(disturbance, t_end: float) -> int:
    """Rows of random forces a run of length t_end draws up front (0 without random forces).

    Parameters
    ----------
    disturbance : Disturbance or None
    t_end : float

    Returns
    -------
    int
    """
    d = disturbance
    if d is None or not (d.random_load or d.random_drone):
        return 0
    return int(min(np.floor(t_end / d.random_hold), 1e18)) + 2


def bind_hold(params, disturbance, t_end, aero=None, rotors=None):
    """The C hold of a quad-load with ``params`` (and ``rotors``: a RotorQuadLoad's rotor state,
    23 entries) under ``disturbance`` and ``aero``, or None where there is no hold extension (no
    C compiler: :func:`hierlin.codegen.hold_kernel.hold_module`) or the random force table
    would be too long (:data:`MAX_TABLE_ROWS`).

    Parameters
    ----------
    params : QuadLoadParams
    disturbance : Disturbance or None
    t_end : float
        The run's length in s.
    aero : Aerodynamics, optional
    rotors : RotorQuadLoad, optional

    Returns
    -------
    callable or None
        ``hold(x, u, t, span, n_sub) -> (x_new, finite?)``: ``n_sub`` RK4 substeps of
        ``span / n_sub`` from ``t`` with ``u`` held, as :func:`hierlin.engine.hold.hold_interval`
        computes them (a new array; the inputs are not written).
    """
    if table_rows(disturbance, t_end) > MAX_TABLE_ROWS:
        return None
    module = hold_module()
    if module is None:
        return None
    fc, table = plant_context(params, disturbance, t_end, aero=aero, rotors=rotors)
    n_x = 23 if rotors is not None else STATE_DIM
    c_hold, completed, nonfinite = module.hold, int(FlightStatus.COMPLETED), int(FlightStatus.NONFINITE_STATE)
    empty, contiguous = np.empty, np.ascontiguousarray

    def hold(x, u, t, span, n_sub):
        out = empty(n_x)
        code = c_hold(contiguous(x, dtype=float), contiguous(u, dtype=float), t, span, n_sub, fc, table, out)
        if code == completed:
            return out, True
        if code == nonfinite:
            return out, False
        raise HierlinError(f"the compiled hold met a time beyond its random force table near t = {t:.4f} s "
                           "(a bug of hierlin.codegen.flight_context: please report it)")

    return hold
