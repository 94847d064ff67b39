"""Closed-loop simulation with a status, never a silent NaN: :func:`simulate` validates its
arguments and picks the loop; the loops share one mechanism for statuses
(:mod:`hierlin.sim.events`) and one way to build the result (:mod:`hierlin.sim.result`).

Loops: the SciPy loop (:mod:`hierlin.sim.ode`, the reference every other loop is tested
against), the compiled loop (:mod:`hierlin.sim.compiled`), sample-and-hold
(:mod:`hierlin.sim.sampled`) and MuJoCo (:mod:`hierlin.sim.mujoco`). They talk to the plant and
the controller through the contracts of :mod:`hierlin.control.protocols` only.
"""

from __future__ import annotations

import warnings

import numpy as np

from hierlin._util import progress_bar as _progress_bar  # noqa: F401  (kept for callers being moved)
from hierlin.control.protocols import Controller, Plant, declared_c_form, declared_sampling, satisfies
from hierlin.engine.symbolic import ControlAffineSystem
from hierlin.errors import InvalidInputError
from hierlin.sim.compiled import compiled_unavailable, run_compiled
from hierlin.sim.conditions import (MAX_SAMPLES, check_law_for_loop, MAX_SUBSTEPS, Checks, MujocoOptions, SampleAndHold, Solver,  # noqa: F401
                                    check_held_work, positive_number)
from hierlin.sim.flight import held_compiled_unavailable, run_held_compiled
from hierlin.sim.mujoco import run_mujoco
from hierlin.sim.ode import run_ode, sample_segments
from hierlin.sim.result import SimulationResult, linear_response, make_result
from hierlin.sim.measured import measured_controller
from hierlin.sim.sampled import run_sampled, total_forces
from hierlin.sim.slack import simulate_slack
from hierlin.status import Status
from hierlin.vehicles.system import SystemPlant

__all__ = ["Status", "SimulationResult", "simulate", "fly", "linear_response"]



def _as_plant(model):
    if isinstance(model, ControlAffineSystem):
        return SystemPlant(model)
    missing = satisfies(model, Plant)
    if missing:
        raise InvalidInputError(
            f"model must satisfy the Plant contract (hierlin.control.protocols.Plant) or be a "
            f"ControlAffineSystem; {type(model).__name__} lacks {', '.join(missing)}")
    return model


def simulate(model, controller, x0, t_end: float, *, sampling: SampleAndHold | None = None,
             solver: Solver | None = None, mujoco: MujocoOptions | None = None, t_eval=None,
             integrator: str = "auto", checks: Checks | None = None, throw: bool = False,
             progress: bool = False) -> SimulationResult:
    """Simulate the closed loop of ``model`` with ``controller`` from ``x0`` on [0, t_end].

    Parameters
    ----------
    model : Plant or ControlAffineSystem
        The plant: :class:`~hierlin.QuadLoad`, :class:`~hierlin.RotorQuadLoad` (rotors and
        motors; its controller reads ``controller_state(x)``, the SciPy and sample-and-hold
        loops fly it), the bare quadrotor, any object satisfying
        :class:`hierlin.control.protocols.Plant`, or a user's
        :class:`~hierlin.ControlAffineSystem` (wrapped in
        :class:`~hierlin.vehicles.system.SystemPlant`, with the constraints it declares).
    controller : Controller
        ``ctrl(t, x)`` and ``ctrl.control_unchecked(t, x)``: a
        :class:`~hierlin.LinearizingController` (with its singularity monitors), a baseline.
    x0 : array_like, shape (n,)
        Initial state (validated by the plant).
    t_end : float
        Final time in s; no loop goes past it.
    sampling : SampleAndHold, optional
        Sample-and-hold control at a rate with delay, limits, noise, forces, drag and wind
        (:mod:`hierlin.sim.sampled`), every condition stated. Without it a law that declares
        its sampling (``controller.sampling``, stateful) is held at its rate with its delay and
        limits; any other law flies in continuous time.
    solver : Solver, optional
        Method, tolerances and sample spacing of the ODE loops (default ``Solver()``: DOP853,
        rtol 1e-10, atol 1e-12, samples every 0.01 s); a sample-and-hold run samples at its
        control instants and refuses it.
    mujoco : MujocoOptions, optional
        Fly the quad-load in MuJoCo (optional extra) under sample-and-hold, with MuJoCo's
        step (a RotorQuadLoad with its rotors as MuJoCo actuators, :mod:`hierlin.sim.mujoco`).
    t_eval : array_like, optional
        Sample times of the ODE loops (default: 0, dt, 2 dt, ..., t_end).
    integrator : {"auto", "python", "compiled"}
        Sample-and-hold (``sampling``): "auto" flies it in C (:mod:`hierlin.sim.flight`: the
        same statuses and samples as the Python RK4 loop, to rounding) wherever
        :func:`hierlin.sim.flight.held_compiled_unavailable` allows (a compiled linearizing
        controller or a SampledDataController of one, on a QuadLoad of any parameters, a
        RotorQuadLoad of one, or the controller's own system; with drag and wind too),
        "python" the Python loop, "compiled" refuses otherwise.
        Continuous control: "auto" (default) the compiled loop where it can fly the case (a
        controller with a compiled kernel, a reference with a C form, the controller's own
        plant, DOP853; :func:`hierlin.sim.compiled.compiled_unavailable` says why not), else
        the SciPy loop; the result's ``settings["integrator"]`` records which ran.
        "python": SciPy's solver stepped from Python, events located by root finding on its
        dense output — the reference the compiled loop is tested against. "compiled": the
        whole loop in the controller's C extension (:mod:`hierlin.sim.compiled`), refused with
        the reason when it cannot fly the case; the same samples (``t_eval``/``dt``, from the
        dense output of its steps) and statuses, an event handed to the SciPy loop from the
        step before it, which locates it as precisely as a SciPy run does.
    checks : Checks, optional
        When the run ends early (default ``Checks()``: ``norm_tol`` 1e-6 on the plant's
        constraints, ``singular_margin`` 1e-6 on the monitors).
    throw : bool
        Raise :class:`~hierlin.errors.SimulationError` (carrying the partial result) when the
        run does not complete, instead of returning it with its status.
    progress : bool
        Show a progress bar (tqdm, when installed and on a terminal).

    Returns
    -------
    SimulationResult
        (A :class:`~hierlin.sim.slack.SlackResult` for a
        :class:`~hierlin.quadload.slack.SlackCableQuadLoad`: see below.)

    Notes
    -----
    :func:`fly` is the same run from shorthand keywords (``control_rate=100``, ``rtol=``,
    ``timestep=`` ...), each a field of one of these objects.

    A :class:`~hierlin.quadload.slack.SlackCableQuadLoad` (a cable that may go slack) is flown by
    :func:`hierlin.sim.slack.simulate_slack`, under sample-and-hold only: ``sampling``,
    ``checks.norm_tol``, ``throw`` and ``progress`` apply, with the same meaning; the ODE and
    MuJoCo options are refused, naming that function. The run ends with
    ``Status.DIVERGED`` where the load leaves the reference by more than 20 m
    (``simulate_slack``'s ``max_error``).
    """
    for name, v, cls in (("solver", solver, Solver), ("checks", checks, Checks)):
        if v is not None and not isinstance(v, cls):
            raise InvalidInputError(f"{name} must be of type {cls.__name__} or None; got {v!r}")
    checks = Checks() if checks is None else checks
    return _simulate(model, controller, x0, t_end, t_eval=t_eval, dt=None if solver is None else solver.dt,
                     solver=solver, sampling=sampling, mujoco=mujoco, integrator=integrator,
                     plant="ode" if mujoco is None else "mujoco", norm_tol=checks.norm_tol,
                     singular_margin=checks.singular_margin, throw=throw, progress=progress)


def fly(model, controller, x0, t_end: float, *, control_rate: float | None = None, delay: float | None = None,
        limits=None, noise=None, disturbance=None, aero=None, max_substep: float | None = None,
        method: str | None = None, rtol: float | None = None, atol: float | None = None,
        max_step: float | None = None, dt: float | None = None, t_eval=None, plant: str = "ode",
        timestep: float | None = None, integrator: str = "auto", norm_tol: float = 1e-6,
        singular_margin: float = 1e-6, throw: bool = False, progress: bool = False) -> SimulationResult:
    """:func:`simulate` from shorthand keywords: the convenience of one call for a quick run,
    each keyword a field of one of simulate's option objects (the same run, the same checks).

    Parameters
    ----------
    model, controller, x0, t_end, t_eval, integrator, throw, progress
        As for :func:`simulate`.
    control_rate, delay, limits, noise, disturbance, aero, max_substep : optional
        ``sampling=SampleAndHold(control_rate, delay, limits, noise, disturbance, max_substep,
        aero)``; the fields not given are the law's declared ones (its rate, delay and
        limits: ``controller.sampling``), where it declares them.
    method, rtol, atol, max_step, dt : optional
        ``solver=Solver(method, rtol, atol, max_step, dt)``.
    plant : {"ode", "mujoco"}
        "mujoco": ``mujoco=MujocoOptions(timestep)``.
    timestep : float, optional
        MuJoCo's step (with ``plant="mujoco"``).
    norm_tol, singular_margin : float
        ``checks=Checks(norm_tol, singular_margin)``.

    Returns
    -------
    SimulationResult

    Examples
    --------
    >>> import hierlin as hl
    >>> model = hl.QuadLoad()
    >>> law = hl.HierarchicalController(model, hl.Hover(position=(0, 0, 0)))
    >>> res = hl.fly(model, law, hl.paper_initial_state(), 0.1, control_rate=100)
    >>> res.settings["control_rate_hz"]
    100.0
    """
    return _simulate(model, controller, x0, t_end, t_eval=t_eval, dt=dt, integrator=integrator, plant=plant,
                     norm_tol=norm_tol, singular_margin=singular_margin, throw=throw, progress=progress,
                     method=method, rtol=rtol, atol=atol, max_step=max_step, control_rate=control_rate,
                     delay=delay, limits=limits, noise=noise, disturbance=disturbance, max_substep=max_substep,
                     aero=aero, timestep=timestep)


def _simulate(model, controller, x0, t_end: float, *, t_eval=None, dt: float | None = None,
             solver: Solver | None = None, sampling: SampleAndHold | None = None,
             mujoco: MujocoOptions | None = None, integrator: str = "auto", plant: str = "ode",
             norm_tol: float = 1e-6, singular_margin: float = 1e-6,
             throw: bool = False, progress: bool = False,
             method: str | None = None, rtol: float | None = None, atol: float | None = None,
             max_step: float | None = None, control_rate: float | None = None, delay: float | None = None,
             limits=None, noise=None, disturbance=None, max_substep: float | None = None,
             aero=None, timestep: float | None = None) -> SimulationResult:
    """:func:`simulate` and :func:`fly` with every keyword (the one implementation both call)."""
    if getattr(model, "hybrid", False) is True:  # the Plant contract: it switches modes (a cable that goes slack)
        return _simulate_slack(model, controller, x0, t_end, locals())
    model = _as_plant(model)
    missing = satisfies(controller, Controller)
    if missing:
        raise InvalidInputError(f"controller must satisfy the Controller contract "
                                f"(hierlin.control.protocols.Controller); {type(controller).__name__} "
                                f"lacks {', '.join(missing)}")
    if integrator not in ("auto", "python", "compiled"):
        raise InvalidInputError(f"integrator must be 'auto', 'python' or 'compiled'; got {integrator!r}")
    if plant not in ("ode", "mujoco"):
        raise InvalidInputError(f"plant must be 'ode' or 'mujoco'; got {plant!r}")
    x0 = model.validate_state(x0, "x0")
    if x0.ndim != 1:
        raise InvalidInputError(f"x0 must be a single state of shape ({model.state_dim},); got {x0.shape}")
    x0 = np.array(x0, dtype=float)
    if not (isinstance(singular_margin, (int, float)) and not isinstance(singular_margin, bool)
            and 0 <= singular_margin < 1):
        raise InvalidInputError(f"singular_margin must be in [0, 1); got {singular_margin!r}")
    t_end = positive_number("t_end", t_end)
    dt_given = dt is not None
    dt = positive_number("dt", dt) if dt_given else 0.01
    norm_tol = positive_number("norm_tol", norm_tol)
    solver = _group("solver", solver, Solver, method=method, rtol=rtol, atol=atol, max_step=max_step)
    declared = declared_sampling(controller)
    sampling = _group("sampling", sampling, SampleAndHold, control_rate=control_rate, delay=delay,
                      limits=limits, noise=noise, disturbance=disturbance, max_substep=max_substep,
                      aero=aero, required="control_rate", declared=declared, always=plant == "mujoco")
    mujoco = _group("mujoco", mujoco, MujocoOptions, timestep=timestep)
    if mujoco is not None and plant != "mujoco":
        raise InvalidInputError("timestep / mujoco= apply to plant='mujoco' only; got plant='ode'")
    if (sampling is not None or plant == "mujoco") and (solver is not None or t_eval is not None or dt_given):
        raise InvalidInputError("sample-and-hold runs integrate by RK4 substeps (max_substep) and sample at the "
                                "control instants: method / rtol / atol / max_step / solver=, t_eval and dt do "
                                "not apply; drop them")
    if sampling is None and plant == "ode" and t_eval is None and t_end / dt + 1 > MAX_SAMPLES:  # fits in memory
        raise InvalidInputError(f"t_end / dt = {t_end / dt:.3g} samples is more than {MAX_SAMPLES:,}; "
                                f"pass a larger dt (t_end = {t_end:g} s, dt = {dt:g} s) or a shorter t_end")
    if sampling is not None:
        check_held_work(sampling, t_end)
    law_rate = check_law_for_loop(controller, declared, sampling)
    if law_rate is not None and sampling is None and plant == "ode":
        warnings.warn(f"a {type(controller).__name__} (rate = {law_rate:g} Hz) under continuous control averages its "
                      f"law over a {1 / law_rate:g} s prediction at every instant; it is meant for "
                      f"control_rate={law_rate:g}", RuntimeWarning, stacklevel=2)
    if hasattr(model, "controller_state"):  # the plant holds more than the controller reads
        if integrator == "compiled" and sampling is None:
            raise InvalidInputError(
                f"integrator='compiled' without control_rate flies the 19-state quad-load only; "
                f"{type(model).__name__} has {model.state_dim} states (its controller reads controller_state(x)): "
                "pass sampling=SampleAndHold(rate) (hl.fly: control_rate=; the compiled sample-and-hold flight flies it) "
                "or integrator='python'")
        if plant == "mujoco" and getattr(declared_c_form(model), "rotors", None) is None:
            raise InvalidInputError(f"plant='mujoco' flies the quad-load and the RotorQuadLoad; {type(model).__name__} "
                                    f"has {model.state_dim} states: use plant='ode'")
        controller = measured_controller(model, controller)
    base = {"norm_tol": norm_tol, "t_end": t_end}
    if plant == "mujoco":
        if sampling is None:
            raise InvalidInputError("plant='mujoco' needs control_rate in Hz (or sampling=SampleAndHold(...)); "
                                    "got control_rate=None")
        if integrator == "compiled":
            raise InvalidInputError("plant='mujoco' is integrated by MuJoCo; integrator='compiled' does not apply")
        if max_substep is not None or (sampling.max_substep != SampleAndHold(sampling.control_rate).max_substep):
            raise InvalidInputError("plant='mujoco' integrates by MuJoCo steps of timestep= (MujocoOptions); "
                                    "max_substep (the Python hold's RK4 step) does not apply there: drop it, or "
                                    "pass timestep=")
        mujoco = mujoco or MujocoOptions()
        T, X, U, status, message, t_stop, n_steps, n_rhs, version = run_mujoco(
            model, controller, x0, t_end, control_rate=sampling.control_rate, timestep=mujoco.timestep,
            norm_tol=norm_tol, singular_margin=singular_margin, progress=progress, sampling=sampling)
        base.update({"method": "MuJoCo RK4", "rtol": None, "atol": None, "max_step": mujoco.timestep,
                     "dt": None, "singular_margin": singular_margin, "integrator": "MuJoCo RK4",
                     "plant": "mujoco", "vehicle": type(model).__name__, "timestep": mujoco.timestep,
                     "control_rate_hz": sampling.control_rate, "mujoco_version": version, **_held_settings(sampling)})
        return make_result(model, controller, T, X, status, message, t_stop, X[-1].copy(), base, n_steps,
                           n_rhs, throw, u_applied=U, forces=_result_forces(model, sampling))
    if sampling is not None:
        why = held_compiled_unavailable(model, controller, sampling, t_end)
        if integrator == "compiled" and why:
            raise InvalidInputError(f"integrator='compiled': {why}")
        loop = run_held_compiled if (integrator != "python" and why is None) else run_sampled
        T, X, U, status, message, t_stop, n_steps, n_rhs, h = loop(
            model, controller, x0, t_end, sampling, norm_tol=norm_tol, singular_margin=singular_margin,
            progress=progress)
        base.update({"method": "RK4", "rtol": None, "atol": None, "max_step": sampling.max_substep, "dt": None,
                     "singular_margin": singular_margin,
                     "integrator": "sample-and-hold RK4" + (", compiled" if loop is run_held_compiled else ""),
                     "control_rate_hz": sampling.control_rate, "substep": h, **_held_settings(sampling)})
        return make_result(model, controller, T, X, status, message, t_stop, X[-1].copy(), base, n_steps,
                           n_rhs, throw, u_applied=U, forces=_result_forces(model, sampling))
    solver = solver or Solver()
    base.update({"method": solver.method, "rtol": solver.rtol, "atol": solver.atol,
                 "max_step": None if np.isinf(solver.max_step) else solver.max_step,
                 "singular_margin": singular_margin,
                 "controller_backend": getattr(controller, "backend", "python")})
    t_eval = _sample_times(t_eval, dt, t_end)
    if integrator == "auto":
        integrator = "compiled" if solver.method == "DOP853" and compiled_unavailable(model, controller) is None \
            else "python"
    if integrator == "compiled":
        if solver.method != "DOP853":
            raise InvalidInputError(f"integrator='compiled' integrates with DOP853; got method={solver.method!r}")
        ts, X, status, message, t_stop, x_stop, n_steps, n_rhs, handoff = run_compiled(
            model, controller, x0, t_end, solver, singular_margin=singular_margin, norm_tol=norm_tol,
            t_eval=t_eval, progress=progress)
        base.update({"dt": dt, "integrator": "compiled", "handoff_t": handoff})
        return make_result(model, controller, ts, X, status, message, t_stop, x_stop, base, n_steps, n_rhs, throw)
    seg_t, seg_sol, status, message, t_stop, x_stop, n_steps, n_rhs = run_ode(
        model, controller, x0, 0.0, t_end, method=solver.method, rtol=solver.rtol, atol=solver.atol,
        max_step=solver.max_step, singular_margin=singular_margin, norm_tol=norm_tol, progress=progress)
    ts = t_eval[t_eval <= t_stop]
    X = sample_segments(ts, seg_t, seg_sol, x0)
    if status is not Status.COMPLETED and (len(ts) == 0 or ts[-1] < t_stop):  # the stop is the last sample
        ts = np.append(ts, t_stop)
        X = np.vstack([X, x_stop])
    base.update({"dt": dt, "integrator": "python"})
    return make_result(model, controller, ts, X, status, message, t_stop, x_stop, base, n_steps, n_rhs, throw)


_SLACK_DEFAULTS = {"t_eval": None, "dt": None, "solver": None, "mujoco": None, "integrator": "auto",
                   "plant": "ode", "method": None, "rtol": None, "atol": None, "max_step": None, "timestep": None}



def _held_settings(sampling) -> dict:
    """The conditions of a held run as its result's settings record them."""
    rep = lambda v: None if v is None else repr(v)  # noqa: E731
    return {"delay": sampling.delay_periods / sampling.control_rate, "limits": rep(sampling.limits),
            "noise": rep(sampling.noise), "disturbance": rep(sampling.disturbance), "aero": rep(sampling.aero)}


def _result_forces(model, sampling):
    """The external forces of a held run for its result's tension (None without any)."""
    dist, aero = sampling.disturbance, sampling.aero
    if (dist is None and aero is None) or not hasattr(model, "force_terms"):
        return None
    return lambda ts, X: total_forces(dist, aero, model, ts, X)


def _simulate_slack(model, controller, x0, t_end, given):
    """Route a SlackCableQuadLoad to :func:`hierlin.sim.slack.simulate_slack` with the
    sample-and-hold conditions (``sampling=`` or its shorthand, validated as for any plant),
    refusing what that loop does not take."""
    used = [k for k, v in _SLACK_DEFAULTS.items()
            if ((given[k] is not None) if v is None else (given[k] != v))]
    if used:
        raise InvalidInputError(
            f"a SlackCableQuadLoad is flown by hierlin.sim.slack.simulate_slack (sample-and-hold through the "
            f"cable's transitions), which does not take {', '.join(sorted(set(used)))}: drop "
            f"{'it' if len(set(used)) == 1 else 'them'}, or fly a QuadLoad")
    declared = declared_sampling(controller)
    sampling = _group("sampling", given["sampling"], SampleAndHold, control_rate=given["control_rate"],
                      delay=given["delay"], limits=given["limits"], noise=given["noise"],
                      disturbance=given["disturbance"], max_substep=given["max_substep"], aero=given["aero"],
                      required="control_rate", declared=declared, always=True)
    if sampling is None:
        raise InvalidInputError("a SlackCableQuadLoad is flown under sample-and-hold by "
                                "hierlin.sim.slack.simulate_slack: pass control_rate in Hz (or sampling=SampleAndHold(...)); "
                                "got control_rate=None")
    check_law_for_loop(controller, declared, sampling)
    return simulate_slack(model, controller, x0, t_end, control_rate=sampling.control_rate, delay=sampling.delay,
                          limits=sampling.limits, noise=sampling.noise, disturbance=sampling.disturbance,
                          aero=sampling.aero, max_substep=sampling.max_substep, norm_tol=given["norm_tol"],
                          singular_margin=given["singular_margin"], throw=given["throw"], progress=given["progress"])


def _group(name, given, cls, required=None, declared=None, always=False, **shorthand):
    """The options object from ``given`` or from its shorthand keywords (not both).

    With ``declared`` (a law's :class:`~hierlin.control.protocols.Sampling`) the keywords not
    given are the law's rate, delay and limits: always for a stateful law, and for a stateless
    one (the SampledDataController, which may fly in continuous time, with a warning) where the
    loop is held anyway: a shorthand keyword given, or ``always`` (MuJoCo, the slack cable). An
    option given wins (a loop with another delay or other limits than the law's is warned of;
    ``sampling=SampleAndHold(...)`` states every condition, e.g. no limits under a law built with
    them)."""
    used = {k: v for k, v in shorthand.items() if v is not None}
    if used.get("delay") == 0 and len(used) == 1 and declared is None:  # delay=0 alone is continuous control
        used = {}
    if given is not None:
        if used:
            raise InvalidInputError(f"pass {name}= or its shorthand keywords ({', '.join(used)}), not both")
        if not isinstance(given, cls):
            raise InvalidInputError(f"{name} must be of type {cls.__name__}; got {given!r}")
        return given
    if declared is not None and (used or declared.stateful or always):
        law = {"control_rate": declared.rate, "delay": declared.delay, "limits": declared.limits}
        used = {**{k: v for k, v in law.items() if v is not None}, **used}
    if not used:
        return None
    if required is not None and required not in used:
        raise InvalidInputError(f"{', '.join(used)} {'needs' if len(used) == 1 else 'need'} {required} "
                                f"(sample-and-hold control at a rate in Hz); "
                                f"got {required}=None")
    return cls(**used)


def _sample_times(t_eval, dt, t_end):
    if t_eval is None:
        n = int(np.floor(t_end / dt + 1e-9)) + 1
        t_eval = np.linspace(0.0, (n - 1) * dt, n)
        if t_eval[-1] < t_end - 1e-12:
            t_eval = np.append(t_eval, t_end)
        return t_eval
    t_eval = np.asarray(t_eval, dtype=float)
    if t_eval.ndim != 1 or t_eval.size == 0 or not np.all(np.isfinite(t_eval)) or np.any(np.diff(t_eval) <= 0) \
            or t_eval[0] < 0 or t_eval[-1] > t_end:
        raise InvalidInputError("t_eval must be a nonempty strictly increasing array of times in [0, t_end]")
    return t_eval
