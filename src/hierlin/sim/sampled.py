"""The sample-and-hold loop: the controller evaluated at control instants on the *measured*
state (delay, seeded noise), its input limited and held over the control period, the plant
integrated between instants by classical RK4 substeps (at most ``max_substep``; the held input
makes the right-hand side smooth there), external forces and drag added — in C for a QuadLoad
plant or a RotorQuadLoad of one (:mod:`hierlin.sim.plant_hold`, the same numbers), in Python
otherwise; statuses from the shared
:class:`~hierlin.sim.events.Watch` at every instant (located to one control period). The last
period is cut at ``t_end``: a run never goes past it.
"""

from __future__ import annotations

import math

import numpy as np

from hierlin.engine.hold import hold_interval
from hierlin.errors import InvalidInputError, SingularStateError
from hierlin.sim.events import Stop, Watch, refusal_status
from hierlin.sim.measured import measured_controller
from hierlin.sim.plant_hold import compiled_hold
from hierlin.quadload.model import STATE_NAMES
from hierlin.status import Status
from hierlin._util import progress_bar

__all__ = ["run_sampled", "run_held", "held_control", "held_inputs", "held_noise_std", "held_rhs", "hold_interval", "forces_at",
           "total_forces"]


def held_control(controller, t, x):
    """(u, None) from the controller at a control instant, or (None, Stop) when it refuses
    (singular state) or returns a non-finite input — shared by the sampled loops."""
    try:
        u = np.asarray(controller.control_unchecked(t, np.array(x, dtype=float)), dtype=float)
    except SingularStateError as exc:
        status = refusal_status(exc)
        return None, Stop(status, t, x, str(exc), condition=getattr(exc, "condition", None))
    except Exception as exc:  # noqa: BLE001 - a user's controller or reference failed: a status
        return None, Stop(Status.CONTROLLER_ERROR, t, x,
                          f"the controller raised {type(exc).__name__} at t = {t:.4f} s: {exc}")
    if not np.isfinite(u).all():
        return None, Stop(Status.NONFINITE_CONTROL, t, x, f"the control became non-finite at t = {t:.4f} s")
    return u, None


def held_inputs(us, n_samples: int, m: int) -> np.ndarray:
    """The input applied at each sample of a sample-and-hold run (the last one repeated at the
    final sample; zeros when the run stopped before its first input)."""
    if not us:
        return np.zeros((n_samples, m))
    return np.array(us + [us[-1]])[:n_samples]


def held_rhs(plant, disturbance, aero=None):
    """The right-hand side ``rhs(t, x, u)`` the Python hold integrates: the plant's
    ``dynamics_unchecked`` plus, with a disturbance or aerodynamics, its ``force_terms`` of
    :meth:`Disturbance.forces` at t and of :meth:`Aerodynamics.forces` at (t, x).

    Parameters
    ----------
    plant : Plant
        The run's plant.
    disturbance : Disturbance or None
        The external forces (of time).
    aero : Aerodynamics or None
        Drag and wind (:mod:`hierlin.vehicles.wind`): forces of time and state.

    Returns
    -------
    callable
    """
    if aero is None:
        def rhs(t, x, u):
            xd = plant.dynamics_unchecked(x, u)
            if disturbance is not None:
                F_L, F_B = disturbance.forces(t)
                xd = xd + plant.force_terms(x, F_L, F_B)
            return xd
        return rhs
    l = plant.params.l

    def rhs_aero(t, x, u):
        F_L, F_B = aero.forces(t, x, l)
        if disturbance is not None:
            D_L, D_B = disturbance.forces(t)
            F_L, F_B = F_L + D_L, F_B + D_B
        return plant.dynamics_unchecked(x, u) + plant.force_terms(x, F_L, F_B)

    return rhs_aero


def total_forces(dist, aero, plant, t, x):
    """(F_L, F_B) of a disturbance and aerodynamics (either may be None) at a time and state, or
    at times (K,) and states (K, n) ((K, 3) each).

    Parameters
    ----------
    dist : Disturbance or None
    aero : Aerodynamics or None
    plant : Plant
        The run's plant (its ``params.l`` for the drone's velocity).
    t : float or numpy.ndarray
    x : numpy.ndarray

    Returns
    -------
    tuple of numpy.ndarray
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    shape = (3,) if t.ndim == 0 else (len(t), 3)
    F_L, F_B = (forces_at(dist, t) if dist is not None else (np.zeros(shape), np.zeros(shape)))
    if aero is not None:
        if t.ndim == 0:
            A_L, A_B = aero.forces(float(t), x, plant.params.l)
        else:
            pairs = [aero.forces(float(s), xi, plant.params.l) for s, xi in zip(t, x)]
            A_L = np.array([p[0] for p in pairs]).reshape(shape)
            A_B = np.array([p[1] for p in pairs]).reshape(shape)
        F_L, F_B = F_L + A_L, F_B + A_B
    return F_L, F_B


def held_noise_std(plant, sampling):
    """The noise's per-state standard deviations for ``plant`` (None without noise), after
    checking that the plant can take the conditions of ``sampling`` (forces, limits, noise):
    :class:`~hierlin.errors.InvalidInputError` naming what is missing otherwise."""
    noise, dist, limits = sampling.noise, sampling.disturbance, sampling.limits
    std = noise.std_for(plant) if noise is not None else None
    aero = getattr(sampling, "aero", None)
    for name, v in (("disturbance", dist), ("aero", aero)):
        if v is not None and not hasattr(plant, "force_terms"):
            raise InvalidInputError(f"{name} needs a plant with force_terms(x, F_L, F_B); "
                                    f"{type(plant).__name__} has none")
    layout = tuple(getattr(plant, "state_names", ()))[:19]
    if aero is not None and (
            layout != STATE_NAMES or not hasattr(getattr(plant, "params", None), "l")):
        raise InvalidInputError(f"aero (drag and wind) reads the quad-load's velocities (x[10:13], p, omega) and "
                                f"cable length; {type(plant).__name__} has another state layout")
    if limits is not None and getattr(plant, "input_dim", 4) != 4:
        raise InvalidInputError(f"ActuatorLimits bound u = [f, M1, M2, M3]; {type(plant).__name__} has "
                                f"{plant.input_dim} inputs (limit them in a controller wrapper)")
    stable = getattr(plant, "max_substep", None)
    if stable is not None and sampling.max_substep > stable:
        raise InvalidInputError(f"max_substep = {sampling.max_substep:g} s is longer than {type(plant).__name__}'s "
                                f"stable RK4 substep {stable:g} s (its fastest dynamics, e.g. the motors): pass "
                                f"max_substep={stable:g} or less")
    if std is not None and not hasattr(plant, "project"):
        raise InvalidInputError(f"noise needs a plant with project(x); {type(plant).__name__} has none")
    return std


def run_sampled(plant, controller, x0, t_end, sampling, *, norm_tol, singular_margin, progress=False,
                resume=None, python_hold=False):
    """Run the loop (see the module docstring).

    The hold of a :class:`~hierlin.quadload.model.QuadLoad` plant or a
    :class:`~hierlin.vehicles.rotorcraft.RotorQuadLoad` of one, with its forces, drag and wind,
    runs in C (:func:`hierlin.sim.plant_hold.compiled_hold`, the same numbers) where a C compiler is
    available; ``python_hold=True`` keeps it in Python (the reference the C is tested against),
    as it always is for any other plant.

    ``resume``: ``(ts, xs, us, n_rhs)``, the first ``len(us)`` control periods of this very run
    flown already (by the compiled flight, :mod:`hierlin.sim.flight`): the instants ``ts``, the
    states ``xs`` at them, the inputs ``us`` applied and the right-hand sides they took; the
    loop goes on from the last instant as if it had flown them itself (the noise's stream
    advanced past their draws), and checks the start as it would have.

    Returns
    -------
    (T, X, U_applied, status, message, t_stop, n_steps, n_rhs, substep)
    """
    dt = 1.0 / sampling.control_rate
    dist, limits, aero = sampling.disturbance, sampling.limits, sampling.aero
    controller = measured_controller(plant, controller)
    measure = held_measure(plant, sampling, flown=0 if resume is None else len(resume[2]))
    rhs = held_rhs(plant, dist, aero)
    watch = held_watch(plant, controller, sampling, singular_margin=singular_margin, norm_tol=norm_tol)
    substeps = []

    c_hold = None if python_hold else compiled_hold(plant, dist, t_end, aero)
    max_substep = sampling.max_substep

    def advance(t, x, u, t_next):
        span = t_next - t
        n_sub = max(1, math.ceil(span / max_substep - 1e-9))
        substeps.append(span / n_sub)
        if c_hold is not None:
            x, ok = c_hold(x, u, t, span, n_sub)
            return x, t_next, ok, 4 * n_sub
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging run is stopped by the loop
            x, ok = hold_interval(rhs, x, u, t, span / n_sub, n_sub)
        return x, t_next, ok, 4 * n_sub

    T, X, U, status, message, t_stop, n_steps, n_rhs = run_held(
        plant, controller, x0, t_end, dt, advance, watch, measure=measure, limits=limits, progress=progress,
        diverged="the state became non-finite", resume=resume)
    if resume is not None and len(resume[2]):
        span = min(dt, t_end)
        n_sub = max(1, int(np.ceil(span / sampling.max_substep - 1e-9)))
        substeps.insert(0, span / n_sub)  # the first period's, as a run from the start has it
    h = substeps[0] if substeps else min(dt, sampling.max_substep)
    return T, X, U, status, message, t_stop, n_steps, n_rhs, h


def held_measure(plant, sampling, flown: int = 0):
    """The measurement of a held loop, ``measure(k, x, xs)``: the state of ``delay_periods``
    instants ago (the first while k is smaller), with the seeded noise drawn once per instant
    (``flown``: the instants flown already, whose draws are skipped) and put back on the
    manifold; the Python hold and MuJoCo measure with it (the slack cable's loop draws the same
    noise in its own measurement, which also rebuilds the free states)."""
    delay_steps = sampling.delay_periods
    noise = sampling.noise
    std = held_noise_std(plant, sampling)
    rng = np.random.default_rng(noise.seed) if noise is not None else None
    if rng is not None and flown:
        rng.normal(size=(flown, std.size))  # the draws of the periods flown already

    def measure(k, x, xs):
        xm = xs[max(0, k - delay_steps)] if delay_steps else x
        if std is not None:
            xm = plant.project(xm + std * rng.normal(size=std.size))
        return xm
    return measure


def held_watch(plant, controller, sampling, *, singular_margin, norm_tol, ignore=()):
    """The :class:`Watch` of a held loop, with the plant's own monitors under the forces of
    ``sampling`` (disturbance, drag and wind) where it has them; ``ignore``: monitors the loop
    does not watch (:class:`Watch`)."""
    dist, aero = sampling.disturbance, sampling.aero
    plant_monitor = None
    if (dist is not None or aero is not None) and hasattr(plant, "monitor_specs") and plant.monitor_specs():
        plant_monitor = lambda t, x, u: plant.monitor_values(t, x, u, forces=total_forces(dist, aero, plant, t, x))
    return Watch(plant, controller, singular_margin=singular_margin, norm_tol=norm_tol, plant_monitor=plant_monitor,
                 ignore=tuple(ignore))


def watched_values(watch, controller):
    """``monitors(t, x, u)``: the Watch's monitors at a sample of a held loop (the law's
    diagnostics at the true state, without advancing its state); a refusal there, or a failure
    of the law, ends the run (a :class:`Stop`)."""
    fast = getattr(controller, "evaluate_fast", None)

    def monitors(t, x, u):
        d = None
        if watch.controller_specs:
            try:
                d = fast(t, np.array(x, dtype=float))
            except SingularStateError as exc:  # the law refuses the true state: that ends the run
                st = refusal_status(exc)
                raise Stop(st, t, x, str(exc)) from None
            except Exception as exc:  # noqa: BLE001 - a user's law or reference failed there
                raise Stop(Status.CONTROLLER_ERROR, t, x,
                           f"the controller raised {type(exc).__name__} at t = {t:.4f} s: {exc}") from None
        return watch.values(t, x, u, d)

    return monitors


def run_held(plant, controller, x0, t_end, dt, advance, watch, *, measure=None, limits=None,
             progress=False, diverged="the integration diverged", completed="", resume=None):
    """The held-input loop shared by sample-and-hold (RK4) and MuJoCo: at each control instant
    the controller's input on the measured state (``measure(k, x, xs)``, default the state), the
    limits, the hold over the period (``advance(t, x, u, t_next) -> (x, t_next, ok, n_rhs)``;
    the last period is cut at t_end), and the :class:`Watch`'s decision. ``resume``: see
    :func:`run_sampled` (the periods flown already; the start is checked as in a full run).

    Returns
    -------
    (T, X, U_applied, status, message, t_stop, n_steps, n_rhs)
    """
    monitors = watched_values(watch, controller)

    if hasattr(controller, "reset"):
        controller.reset()
    n_int = max(1, int(np.ceil(t_end / dt * (1.0 - 1e-12))))  # at least one (cut) period
    ts, xs, us = [0.0], [np.array(x0, dtype=float)], []
    x = xs[0].copy()
    status, message, t_stop = Status.COMPLETED, f"completed the run to t = {t_end:g} s{completed}", t_end
    n_rhs = 0
    g_prev = None
    k0 = 0
    bar = progress_bar(progress, t_end, unit="s (sim)")
    try:
        if resume is not None and len(resume[2]):
            r_t, r_x, r_u, n_rhs = resume
            k0 = len(r_u)
            g_prev = monitors(0.0, xs[0], np.array(r_u[0], dtype=float))
            stop = watch.check_start(0.0, xs[0], g_prev)
            if stop is not None:  # the start's own check refuses it: as a run from the start
                n_rhs = 0
                raise stop
            ts = [float(v) for v in r_t[:k0 + 1]]
            xs = [np.array(v, dtype=float) for v in r_x[:k0 + 1]]
            us = [np.array(v, dtype=float) for v in r_u]
            x = xs[-1].copy()
            g_prev = monitors(ts[-1], x, us[-1])
            if bar is not None:
                bar.update(ts[-1])
        for k in range(k0, n_int):
            t = k * dt
            xm = measure(k, x, xs) if measure is not None else x
            u, stop = held_control(controller, t, xm)
            if stop is not None:
                raise stop
            if g_prev is None:
                watch.check_input(u)
            elif us and u.shape != us[-1].shape:
                raise Stop(Status.CONTROLLER_ERROR, t, x, f"the controller's input changed shape from "
                                                          f"{us[-1].shape} to {u.shape} at t = {t:.4f} s")
            if limits is not None:
                u = limits.apply(u)
            if g_prev is None:
                watch.check_input(u)
                g_prev = monitors(t, x, u)
                stop = watch.check_start(t, x, g_prev)
                if stop is not None:
                    raise stop
            us.append(u)
            x_new, t_next, ok, n = advance(t, x, u, min((k + 1) * dt, t_end))
            n_rhs += n
            if not ok:
                raise Stop(Status.SOLVER_FAILURE, t, xs[-1], f"{diverged} near t = {t_next:.4f} s")
            x = x_new
            ts.append(t_next)
            xs.append(x.copy())
            g_new = monitors(t_next, x, u)
            stop = watch.check_step(t, t_next, g_prev, g_new, x, where="control period")
            if stop is not None:
                raise stop
            g_prev = g_new
            if bar is not None:
                bar.update(t_next - t)
    except Stop as stop:
        status, t_stop = stop.status, stop.t
        message = f"{stop.status.value}: {stop.message}"
    finally:
        if bar is not None:
            bar.close()
    T, X = np.array(ts), np.array(xs)
    m = len(us[0]) if us else int(getattr(plant, "input_dim", 0))
    return T, X, held_inputs(us, len(T), m), status, message, float(t_stop), len(T) - 1, n_rhs


def forces_at(dist, t):
    """The external forces (F_L, F_B) of ``dist`` at a time (two (3,) arrays) or at times ((K,
    3) each).

    Parameters
    ----------
    dist : Disturbance
    t : float or numpy.ndarray

    Returns
    -------
    tuple of numpy.ndarray
    """
    t = np.asarray(t, dtype=float)
    if t.ndim == 0:
        return dist.forces(float(t))
    pairs = [dist.forces(float(s)) for s in t]
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
