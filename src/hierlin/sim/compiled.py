"""The compiled loop: model, controller and DOP853 (SciPy's coefficients, step-size control and
dense output) in the controller's C extension (its speed against the SciPy loop: README, "Speed"); the
default of :func:`hierlin.simulate` wherever it can fly the case (:func:`compiled_unavailable`).
The samples at ``t_eval`` come from the dense output of the accepted step that holds each time,
as the SciPy loop samples its own steps.

It reports the same statuses as the SciPy loop, by the same mechanism: after the C integration
the shared :class:`~hierlin.sim.events.Watch` checks every accepted step (the controller's and
the plant's monitors, computed in one batch, and the plant's constraints). Where a step meets
an event, or where the C loop stopped early (a singular state, a collapsed step, a full
buffer), the run is handed to the SciPy loop (:func:`hierlin.sim.ode.run_ode`) from the last
accepted step before it, with the step the C loop took there, which locates the event on its
dense output exactly as a SciPy run does. Requirements, checked up front: a controller with a compiled kernel, a reference with a C
form (every shipped one), and the plant the controller was built for.
"""

from __future__ import annotations

import numpy as np

from hierlin.codegen.abi import CRAWL_FRACTION, CRAWL_STEPS
from hierlin.errors import InvalidInputError
from hierlin.references.c_form import missing_c_form
from hierlin.sim.events import Watch
from hierlin.sim.ode import run_ode, sample_segments
from hierlin.status import Status

__all__ = ["run_compiled", "compiled_unavailable"]

#: Largest buffer of accepted steps (1e6 x n doubles; a longer run continues in the SciPy loop).
_CAPACITY = 1_000_000


def compiled_unavailable(plant, controller) -> str | None:
    """Why the compiled loop cannot fly this (plant, controller), or None when it can."""
    handle = getattr(controller, "kernel_handle", None)
    if handle is None or handle() is None:
        return (f"integrator='compiled' needs a controller with a compiled kernel (backend='compiled' and a C "
                f"compiler); {type(controller).__name__} has none: use integrator='python'")
    why = missing_c_form(controller.reference, "integrator='compiled'")
    if why:
        return f"{why}: use integrator='python'"
    model = getattr(controller, "model", None)
    if model is not None:
        if type(plant) is not type(model) or getattr(plant, "params", None) != getattr(model, "params", None):
            return ("integrator='compiled' simulates the controller's own model; the plant differs (model "
                    "mismatch): use integrator='python'")
        return None
    system = getattr(plant, "system", None)
    if system is None and hasattr(plant, "symbolic"):
        system = plant.symbolic()
    if system is None or system != controller.linearization.system:
        return ("integrator='compiled' simulates the controller's own system (the dynamics compiled into its "
                f"kernel); the plant {type(plant).__name__} is not that system: use integrator='python'")
    return None


def _initial_step(plant, controller, x0, t_end, rtol, atol, max_step):
    """SciPy's initial step selection (Hairer's), order 8."""
    f0 = plant.dynamics_unchecked(x0, controller.control_unchecked(0.0, x0))
    scale = atol + rtol * np.abs(x0)
    d0, d1 = np.sqrt(np.mean((x0 / scale) ** 2)), np.sqrt(np.mean((f0 / scale) ** 2))
    h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
    h0 = float(min(h0, max_step, t_end))
    x1 = x0 + h0 * f0
    f1 = plant.dynamics_unchecked(x1, controller.control_unchecked(h0, x1))
    d2 = np.sqrt(np.mean(((f1 - f0) / scale) ** 2)) / h0
    h1 = max(1e-6, h0 * 1e-3) if max(d1, d2) <= 1e-15 else (0.01 / max(d1, d2)) ** (1 / 8)
    return float(min(100 * h0, h1, max_step, t_end))


def run_compiled(plant, controller, x0, t_end, solver, *, singular_margin, norm_tol, t_eval, progress=False):
    """Run the loop (see the module docstring).

    ``t_eval`` (increasing, in [0, t_end], starting at 0) are the sample times: each sample is
    taken from the dense output of the accepted step that holds it (the C loop's, or the SciPy
    loop's after a handoff), as the SciPy loop samples its own steps.

    Returns
    -------
    (ts, X, status, message, t_stop, x_stop, n_steps, n_rhs, handoff_t) : the samples at the
    times of t_eval up to the stop (the stop itself the last sample when the run did not
    complete).
    """
    why = compiled_unavailable(plant, controller)
    if why:
        raise InvalidInputError(why)
    kernel, ctx = controller.kernel_handle()
    watch = Watch(plant, controller, singular_margin=singular_margin, norm_tol=norm_tol)
    ode_args = dict(method="DOP853", rtol=solver.rtol, atol=solver.atol, max_step=solver.max_step,
                    singular_margin=singular_margin, norm_tol=norm_tol)
    # the start: the same checks as the SciPy loop (it decides when it refuses)
    try:
        d0 = controller.evaluate_fast(0.0, x0)
        watch.check_input(d0.u)
        ok = bool(np.all(np.isfinite(d0.u)))
        g0 = watch.values(0.0, x0, d0.u, d0) if ok else None
        ok = ok and watch.check_start(0.0, x0, g0) is None
    except InvalidInputError:
        raise
    except Exception:  # noqa: BLE001 - the SciPy loop gives the precise refusal
        ok = False
    t_eval = np.ascontiguousarray(t_eval, dtype=float)
    if not ok:
        return _handoff(plant, controller, np.array([0.0]), x0[None, :], 0, t_end, ode_args, None, 0, 0,
                        t_eval, np.zeros((0, x0.size)))
    h = _initial_step(plant, controller, x0, t_end, solver.rtol, solver.atol, solver.max_step)
    cap = int(min(_CAPACITY, max(1000, 50 * t_end / max(h, 1e-9), 1.2 * t_end / solver.max_step + 10)))
    T = np.empty(cap)
    X = np.empty((cap, x0.size))
    XE = np.empty((t_eval.size, x0.size))
    code, n_saved, n_steps, n_rhs, _t_stop, n_eval = kernel.simulate(
        x0, float(t_end), float(solver.rtol), float(solver.atol), float(min(solver.max_step, 1e300)), h, ctx,
        T, X, cap, float(singular_margin), CRAWL_FRACTION * t_end, t_eval, XE)
    T, X = T[:n_saved].copy(), X[:n_saved].copy()
    XE = XE[:n_eval]
    # every accepted step through the shared mechanism, in one batch: the first step that meets
    # an event (a sign change, the margin, a drift) is found by array operations, and the
    # Watch is asked about that step only
    traj = controller.trajectory_values(T, X)
    G = watch.values_batch(T, X, traj[0], traj=traj)
    watch.g_start = G[0].copy()
    k = _first_event(watch, G, X, singular_margin, norm_tol)
    args = (plant, controller, T, X)
    rest = (t_end, ode_args, G[0], n_steps, n_rhs, t_eval, XE)
    if k is not None:
        return _handoff(*args, k - 1, *rest)
    short = np.diff(T) < CRAWL_FRACTION * t_end
    if short.size >= CRAWL_STEPS and short[-CRAWL_STEPS:].all():  # the C loop stopped a crawl
        j = len(short) - int(np.argmin(short[::-1])) if not short.all() else 0
        return _handoff(*args, j, *rest)
    if code != 0 or T[-1] < t_end or n_eval < t_eval.size:
        return _handoff(*args, n_saved - 1, *rest)
    return (t_eval, XE, Status.COMPLETED, f"completed the run to t = {t_end:g} s", float(T[-1]), X[-1].copy(),
            int(n_steps), int(n_rhs), None)


def _handoff(plant, controller, T, X, j, t_end, ode_args, g_start, n_steps, n_rhs, t_eval, XE):
    """The SciPy loop from the accepted step j on (it locates the event precisely); the samples
    before T[j] from the C loop's dense output, the rest from the SciPy loop's."""
    # the step the C loop took from T[j]: the SciPy loop goes on with the same steps
    first = float(T[j + 1] - T[j]) if j + 1 < len(T) else None
    seg_t, seg_sol, status, message, t_stop, x_stop, m_steps, m_rhs = run_ode(
        plant, controller, X[j], float(T[j]), t_end, g_start=g_start, first_step=first, **ode_args)
    n_c = int(np.searchsorted(t_eval, T[j], side="left"))  # samples strictly before the handoff
    head_t, head_x = t_eval[:n_c], XE[:n_c]
    tail_t = t_eval[n_c:]
    tail_t = tail_t[tail_t <= t_stop]
    tail_x = sample_segments(tail_t, seg_t, seg_sol, X[j])
    ts, Xs = np.concatenate([head_t, tail_t]), np.concatenate([head_x, tail_x])
    if status is not Status.COMPLETED and (len(ts) == 0 or ts[-1] < t_stop):  # the stop is the last sample
        ts, Xs = np.append(ts, t_stop), np.vstack([Xs, x_stop])
    # steps: the C loop's up to the handoff and the SciPy loop's after it (a SciPy run's count);
    # right-hand sides: every evaluation made, the C loop's past the handoff included (the work)
    return (ts, Xs, status, message, t_stop, x_stop, int(j) + m_steps, int(n_rhs) + m_rhs, float(T[j]))


def _first_event(watch, G, X, singular_margin, norm_tol):
    """Index of the first sample k >= 1 whose step [k-1, k] meets an event, or None
    (:meth:`Watch.first_event`; ``singular_margin`` and ``norm_tol`` are the watch's)."""
    return watch.first_event(G, X)
