"""The compiled sample-and-hold flight: the loop of :mod:`hierlin.sim.sampled` (held input,
delay, actuator limits, seeded measurement noise, external forces, RK4 substeps) in the
controller's C extension (``fly`` in ``hierlin/codegen/flight.c``), with the same results.

What is in C: the law (the controller's kernel, :class:`SampledDataController`'s RK4
prediction with the controller's model and its Simpson average, or the robust law's own step,
:mod:`hierlin.codegen.robust_kernel`), the projection of the noisy
state (``plant.project``), the limits, the forces (constant, gust; the seeded random table is
drawn here, from the same ``SeedSequence([seed, k])`` as :meth:`Disturbance.forces`), drag
and wind (:class:`~hierlin.vehicles.wind.Aerodynamics`: constant wind, gust, and the Dryden
series, drawn here by :meth:`Dryden.series` and interpolated in C as in Python), the plant
(the quad-load with *its own* parameters as runtime inputs, generated from
:func:`hierlin.quadload.model.control_affine_fields`; a
:class:`~hierlin.vehicles.rotorcraft.RotorQuadLoad`, its allocation, per-rotor saturation and
first-order motors as four more states of the same RK4 substeps; or the controller's own
system). The noise
is drawn here with the Generator calls of the Python loop (one ``normal(size=(n_instants, n))``
gives the same numbers as ``n_instants`` calls of ``normal(size=n)``).

The statuses are the Python loop's, by the same mechanism (the pattern of
:mod:`hierlin.sim.compiled`): the shared :class:`~hierlin.sim.events.Watch` checks the start
and every control period in one batch; where a period meets an event, or where the C loop
stopped (the kernel refused the measured state, the input or the state became non-finite), the
run is handed to the Python loop (:func:`hierlin.sim.sampled.run_sampled` with ``resume=``) at
the instant before it, which ends it exactly as a run from the start does (status, message,
stop time, final state); a stateful law (the robust law: the C loop steps its C with a state of
each flight's own) is flown again from the start by the Python loop there.
:func:`held_compiled_unavailable` says why a case cannot be flown here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hierlin.codegen.abi import FLIGHT_LAYOUT, FLIGHT_MAX_SUBSTEPS, FLIGHT_N_PARAMS, FlightStatus
from hierlin.control.protocols import FlightKernel, declared_c_form, declared_flight_kernel, declares_state
from hierlin.errors import HierlinError, InvalidInputError
from hierlin.quadload.state import F_DRONE, F_LOAD
from hierlin.sim.conditions import SampleAndHold
from hierlin.sim.events import Watch
from hierlin.sim.measured import MeasuredController, measured_controller
from hierlin.references.c_form import missing_c_form
from hierlin.codegen.flight_context import MAX_TABLE_ROWS, packed_params, plant_context, table_rows
from hierlin.sim.sampled import held_noise_std, run_sampled
from hierlin.status import Status
from hierlin._util import progress_bar

__all__ = ["run_held_compiled", "held_compiled_unavailable", "FlightPlan", "plan_flight", "finish_flight"]

#: Plant kinds of the flight context: the controller's own system (the kernel's dynamics), the
#: quad-load with the plant's parameters, the quad-load with its rotors and motors.
_OWN_SYSTEM, _QUADLOAD, _ROTORS = 0, 1, 2


def _unwrapped(controller):
    """The controller itself, for one seen through a plant's ``controller_state``
    (:class:`MeasuredController`: the C loop hands the kernel the quad-load part itself)."""
    return controller.wrapped if isinstance(controller, MeasuredController) else controller


def _flight_kernel(controller) -> FlightKernel | None:
    """The law's :class:`~hierlin.control.protocols.FlightKernel` (the compiled law the C loop
    evaluates), or None."""
    return declared_flight_kernel(_unwrapped(controller))


def _plant_kind(plant, form, fk: FlightKernel):
    """The flight context's plant kind for (plant, its C form, the law's declaration), or None."""
    if form is not None:  # the quad-load physics in C, under a law whose kernel reads the quad-load state
        if fk.model_params is None:
            return None
        return _QUADLOAD if form.rotors is None else _ROTORS
    base = fk.law
    model = getattr(base, "model", None)
    if model is not None:
        same = type(plant) is type(model) and getattr(plant, "params", None) == getattr(model, "params", None)
        return _OWN_SYSTEM if same else None
    system = getattr(plant, "system", None)
    if system is None and hasattr(plant, "symbolic"):
        system = plant.symbolic()
    return _OWN_SYSTEM if system is not None and system == base.linearization.system else None


def _stateful(controller) -> bool:
    """Whether the law declares a state of its own (:class:`~hierlin.control.protocols.Sampling`):
    the C loop flies it with a state of its own, which the Python loop cannot take over mid-run."""
    return declares_state(_unwrapped(controller))


#: What every reason of :func:`held_compiled_unavailable` ends with: the way that flies it.
_PYTHON_LOOP = "simulate(..., integrator='python') flies it in the Python loop"


def held_compiled_unavailable(plant, controller, sampling, t_end: float | None = None, *,
                              batch: bool = False) -> str | None:
    """Why the compiled flight cannot fly (plant, controller) under ``sampling``, or None when
    it can.

    Parameters
    ----------
    plant : Plant
        A :class:`~hierlin.quadload.model.QuadLoad` (any parameters: model mismatch is flown),
        a :class:`~hierlin.vehicles.rotorcraft.RotorQuadLoad` of one, or the controller's own
        system.
    controller : Controller
        A linearizing controller with a compiled kernel (e.g. HierarchicalController with
        backend="compiled"), or a :class:`SampledDataController` of one.
    sampling : SampleAndHold
        The conditions.
    t_end : float, optional
        The run's length (a random force with a very short ``random_hold`` over a long run
        is left to the Python loop, which draws only the rows of forces it meets).
    batch : bool
        A flight of a batch (``simulate_batch``): a law that flies in C in batches only
        (``FlightKernel.batch_only``, the supervised law) is then flown in C.

    Returns
    -------
    str or None
        The reason, in words a user can act on.
    """
    if not isinstance(sampling, SampleAndHold):
        return f"the compiled flight needs a SampleAndHold; got {type(sampling).__name__}"
    fk = _flight_kernel(controller)
    if fk is None:
        return (f"the compiled flight evaluates a linearizing controller's compiled kernel in C; "
                f"{type(_unwrapped(controller)).__name__} has none (it declares no flight_kernel()): {_PYTHON_LOOP}")
    if fk.batch_only and not batch:
        return (f"the {type(_unwrapped(controller)).__name__} flies in C in batches only (simulate_batch, Monte "
                f"Carlo): a single flight leaves its modes as the Python loop leaves them, so the Python loop "
                f"flies it")
    base, substeps = fk.law, fk.substeps
    if base.kernel_handle() is None:
        return (f"the compiled flight needs a controller with a compiled kernel (backend='compiled' and a C "
                f"compiler); this {type(base).__name__} has the Python backend: {_PYTHON_LOOP}")
    why = missing_c_form(base.reference, "the compiled flight")
    if why:
        return f"{why}: {_PYTHON_LOOP}"
    if substeps > FLIGHT_MAX_SUBSTEPS:
        return (f"the compiled flight predicts with at most {FLIGHT_MAX_SUBSTEPS} RK4 substeps; this "
                f"SampledDataController takes {substeps}: {_PYTHON_LOOP}")
    form = declared_c_form(plant)
    kind = _plant_kind(plant, form, fk)
    if kind is None:
        if getattr(form, "rotors", None) is not None:
            return (f"the compiled flight integrates a RotorQuadLoad under a controller whose model is a QuadLoad "
                    f"(the kernel reads the quad-load part of its state); {_PYTHON_LOOP}")
        return (f"the compiled flight integrates a QuadLoad (any parameters), a RotorQuadLoad of one or the "
                f"controller's own system; the plant {type(plant).__name__} is none of them: {_PYTHON_LOOP}")
    aero = getattr(sampling, "aero", None)
    if kind == _OWN_SYSTEM and (sampling.disturbance is not None or sampling.noise is not None or aero is not None):
        return ("the compiled flight adds forces, drag and measurement noise to the quad-load plant only (its "
                f"force terms and projection are compiled); the plant is {type(plant).__name__}: "
                f"{_PYTHON_LOOP}")
    rows = table_rows(sampling.disturbance, t_end) if t_end is not None else 0
    if rows > MAX_TABLE_ROWS:
        return (f"the compiled flight draws the random forces up front: random_hold = "
                f"{sampling.disturbance.random_hold:g} s over t_end = {t_end:g} s is {rows:.3g} rows, more than "
                f"{MAX_TABLE_ROWS:,}; {_PYTHON_LOOP}, which draws "
                "only the rows it meets (or use a longer random_hold)")
    return None


@dataclass(frozen=True)
class FlightPlan:
    """One flight packed for the C loop (:func:`plan_flight`): what ``fly`` reads and what
    :func:`finish_flight` needs.

    Attributes
    ----------
    plant, controller, x0, t_end, sampling
        The flight, as given to :func:`run_held_compiled`.
    fc : numpy.ndarray
        The flight context (:data:`hierlin.codegen.abi.FLIGHT_LAYOUT`).
    noise : numpy.ndarray or None
        The measurement noise's draws, (n_int, n).
    table : numpy.ndarray or None
        The random forces' table, (rows, 6), row k drawn from SeedSequence([seed, k]).
    n_int : int
        Control periods of the flight.
    module, ctx
        The controller's extension and its ctx.
    n_monitors : int
        Monitors the C loop computes (0: the Watch computes them from the samples).
    """

    plant: object
    controller: object
    x0: np.ndarray
    t_end: float
    sampling: SampleAndHold
    fc: np.ndarray
    noise: np.ndarray | None
    table: np.ndarray | None
    n_int: int
    module: object
    ctx: np.ndarray
    n_monitors: int


def _n_periods(t_end, dt):
    return max(1, int(np.ceil(t_end / dt * (1.0 - 1e-12))))  # as run_held


def _period_rhs(n, dt, t_end, max_substep):
    """Right-hand sides of the first n periods (4 per RK4 substep), as the Python loop counts."""
    k = np.arange(n)
    span = np.minimum((k + 1) * dt, t_end) - k * dt
    n_sub = np.maximum(1, np.ceil(span / max_substep - 1e-9).astype(np.int64))
    return int(4 * n_sub.sum())


def _c_monitors(plant, form, fk: FlightKernel):
    """(controller monitors, tension) of the flight context when C can compute every monitor
    of the run's Watch (the law declares which of its monitors C computes, and the plant is
    the quad-load in C or has no monitors), else None: the Watch then computes them from the
    samples."""
    if fk.monitors is None:
        return None
    if form is not None:
        return fk.monitors, 1
    if hasattr(plant, "monitor_specs") and tuple(plant.monitor_specs()):
        return None
    return fk.monitors, 0


def plan_flight(plant, controller, x0, t_end, sampling, *, singular_margin=0.0, batch=False) -> FlightPlan:
    """Pack one flight (see :class:`FlightPlan`); raises InvalidInputError where
    :func:`held_compiled_unavailable` or the Python loop would refuse it.

    Parameters
    ----------
    plant, controller, x0, t_end, sampling
        As for :func:`run_held_compiled`.
    singular_margin : float
        The run's margin (the C loop stops at the first period whose monitors meet an event).

    Returns
    -------
    FlightPlan
    """
    why = held_compiled_unavailable(plant, controller, sampling, t_end, batch=batch)
    if why:
        raise InvalidInputError(why)
    controller = measured_controller(plant, controller)  # what the Watch and the Python loop see
    std = held_noise_std(plant, sampling)
    fk = _flight_kernel(controller)
    module, ctx = fk.law.kernel_handle()
    x0 = np.array(x0, dtype=float)
    n_x = x0.size
    L = FLIGHT_LAYOUT
    form = declared_c_form(plant)
    kind = _plant_kind(plant, form, fk)
    fc, table = plant_context(None if form is None else form.params, sampling.disturbance, t_end, n_x,
                              aero=sampling.aero, rotors=None if form is None else form.rotors)
    dt = 1.0 / sampling.control_rate
    n_int = _n_periods(t_end, dt)
    fc[L["n_int"]], fc[L["dt"]], fc[L["t_end"]] = n_int, dt, t_end
    fc[L["max_substep"]], fc[L["delay"]] = sampling.max_substep, sampling.delay_periods
    fc[L["plant"]] = kind
    if fk.model_params is not None:  # the prediction's model, N1, thrust
        fc[L["model"]] = 1.0
        fc[L["model_params"]:L["model_params"] + FLIGHT_N_PARAMS] = packed_params(fk.model_params)
    n_monitors = 0
    monitors = _c_monitors(plant, form, fk)
    if monitors is not None:
        n_monitors = len(Watch(plant, controller).specs)
        fc[L["monitors"]], fc[L["tension"]] = monitors
        fc[L["n_monitors"]], fc[L["margin"]] = n_monitors, singular_margin
    noise = None
    if std is not None:
        fc[L["noise"]] = 1.0
        fc[L["std"]:] = std
        noise = np.random.default_rng(sampling.noise.seed).normal(size=(n_int, std.size))
    lim = sampling.limits
    if lim is not None:
        fc[L["limits"]], fc[L["f_min"]], fc[L["f_max"]] = 1.0, lim.f_min, lim.f_max
        fc[L["M_max"]:L["M_max"] + 3] = lim.M_max
    if fk.substeps:
        fc[L["substeps"]], fc[L["h_pred"]] = fk.substeps, fk.prediction_step
        fc[L["weights"]:L["weights"] + fk.substeps + 1] = fk.weights
    if fk.hand_back is not None:  # a supervisor's exit floors, tested after each step of its primary
        fc[L["hand_back"]] = 1.0
        fc[L["exit_floors"]:L["exit_floors"] + len(fk.hand_back)] = fk.hand_back
    return FlightPlan(plant=plant, controller=controller, x0=x0, t_end=float(t_end), sampling=sampling, fc=fc,
                      noise=noise, table=table, n_int=n_int, module=module, ctx=ctx, n_monitors=n_monitors)


def finish_flight(plan: FlightPlan, code, k_stop, n_saved, n_rhs, T, X, U, FR, G=None, *, norm_tol,
                  singular_margin, progress=False):
    """The run's result from what the C loop returned (see the module docstring): the
    Watch's checks over every control period (on the monitors the C loop computed, ``G``, or
    else computed here from the samples), and the Python loop from the instant before the
    first event (or where the C loop stopped).

    Parameters
    ----------
    plan : FlightPlan
        The flight.
    code, k_stop, n_saved, n_rhs : int
        What ``fly`` returned: its :class:`~hierlin.codegen.abi.FlightStatus`, the instant it
        stopped at, the samples written, the right-hand sides evaluated.
    T, X, U, FR : numpy.ndarray
        The buffers ``fly`` wrote: instants, states, applied inputs, forces (None without a
        disturbance).
    G : numpy.ndarray, optional
        The monitors ``fly`` computed (None: computed here).
    norm_tol, singular_margin : float
        As for :func:`run_held_compiled`.
    progress : bool
        A progress bar for the Python loop's part.

    Returns
    -------
    tuple
        ``(T, X, U_applied, status, message, t_stop, n_steps, n_rhs, substep)``, as
        :func:`~hierlin.sim.sampled.run_sampled` returns it.
    """
    plant, controller, sampling, t_end = plan.plant, plan.controller, plan.sampling, plan.t_end
    code = FlightStatus(int(code))
    if code is FlightStatus.NO_TABLE_ROW:
        raise HierlinError(f"the compiled flight met a time beyond its random force table at instant {k_stop} "
                           "(a bug of hierlin.sim.flight: please report it)")
    n = int(n_saved)
    T, X = T[:n], X[:n]
    n_u = n if code is FlightStatus.NONFINITE_STATE else n - 1  # its last period's input was applied
    U = U[:n_u]
    dt = 1.0 / sampling.control_rate
    python = dict(norm_tol=norm_tol, singular_margin=singular_margin, progress=progress)
    if len(U) == 0:  # refused at the first instant: the Python loop says how
        return run_sampled(plant, controller, plan.x0, t_end, sampling, **python)
    dist = sampling.disturbance
    plant_monitor = None
    if (dist is not None or sampling.aero is not None) and hasattr(plant, "monitor_specs") and plant.monitor_specs():
        forces = (FR[:n, F_LOAD], FR[:n, F_DRONE])
        plant_monitor = lambda t, x, u: plant.monitor_values(t, x, u, forces=forces)
    watch = Watch(plant, controller, singular_margin=singular_margin, norm_tol=norm_tol,
                  plant_monitor=plant_monitor)
    if G is not None and plan.n_monitors:
        G = G[:n]
    else:
        Uc = U[np.maximum(np.arange(n) - 1, 0)]  # the input held over the period ending at each sample
        G = watch.values_batch(T, X, Uc)
    if watch.check_start(0.0, X[0], G[0]) is not None:
        return run_sampled(plant, controller, plan.x0, t_end, sampling, **python)
    e = watch.first_event(G, X)
    j = e - 1 if e is not None else (None if code is FlightStatus.COMPLETED else int(k_stop))
    if j is None:
        span = min(dt, t_end)
        h = span / max(1, int(np.ceil(span / sampling.max_substep - 1e-9)))
        bar = progress_bar(progress, t_end, unit="s (sim)")
        if bar is not None:
            bar.update(t_end)
            bar.close()
        return (T.copy(), X.copy(), np.concatenate([U, U[-1:]]), Status.COMPLETED,
                f"completed the run to t = {t_end:g} s", float(t_end), n - 1, int(n_rhs), h)
    if j == 0 or _stateful(controller):  # a stateful law's state mid-run is the C's: flown again from the start
        return run_sampled(plant, controller, plan.x0, t_end, sampling, **python)
    resume = (T[:j + 1], X[:j + 1], U[:j], _period_rhs(j, dt, t_end, sampling.max_substep))
    return run_sampled(plant, controller, plan.x0, t_end, sampling, resume=resume, **python)


def run_held_compiled(plant, controller, x0, t_end, sampling, *, norm_tol, singular_margin, progress=False):
    """The sample-and-hold loop of :func:`hierlin.sim.sampled.run_sampled`, flown in C (see
    the module docstring): the same statuses, stop time and final state, the states and
    inputs equal to the Python loop's to rounding.

    Parameters
    ----------
    plant : Plant
        A QuadLoad (its own parameters: model mismatch) or the controller's own system.
    controller : Controller
        A compiled linearizing controller or a SampledDataController of one
        (:func:`held_compiled_unavailable`).
    x0 : array_like, shape (n,)
        The initial state (validated by the caller, as for run_sampled).
    t_end : float
        Length of the run in s.
    sampling : SampleAndHold
        Rate, delay, limits, noise, disturbance, max_substep.
    norm_tol : float
        Largest constraint violation.
    singular_margin : float
        A monitor below this fraction of its initial magnitude ends the run.
    progress : bool
        A progress bar on a terminal.

    Returns
    -------
    tuple
        ``(T, X, U_applied, status, message, t_stop, n_steps, n_rhs, substep)``, as
        :func:`~hierlin.sim.sampled.run_sampled` returns it.

    Raises
    ------
    InvalidInputError
        Where the compiled flight cannot fly the case (the reason of
        :func:`held_compiled_unavailable`) or the Python loop would refuse it.
    """
    plan = plan_flight(plant, controller, x0, t_end, sampling, singular_margin=singular_margin)
    n_int, n_x = plan.n_int, plan.x0.size
    T = np.empty(n_int + 1)
    X = np.empty((n_int + 1, n_x))
    U = np.empty((n_int, int(plan.plant.input_dim)))
    forced = plan.sampling.disturbance is not None or plan.sampling.aero is not None
    FR = np.zeros((n_int + 1, 6)) if forced else None
    G = np.empty((n_int + 1, plan.n_monitors)) if plan.n_monitors else None
    code, k_stop, n_saved, n_rhs = plan.module.fly(plan.x0, plan.fc, plan.ctx, plan.noise, plan.table, T, X, U, FR,
                                                   G)
    return finish_flight(plan, code, k_stop, n_saved, n_rhs, T, X, U, FR, G, norm_tol=norm_tol,
                         singular_margin=singular_margin, progress=progress)
