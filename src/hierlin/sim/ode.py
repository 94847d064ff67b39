"""The reference loop: SciPy's solver stepped from Python, events located by root finding on
the solver's dense output (:class:`~hierlin.sim.events.Watch`).

A state where the controller refuses (a singular trial point of a step the error control would
reject anyway) makes the right-hand side NaN: SciPy rejects the step and retries with a fifth of
it, so only a singularity the trajectory itself reaches ends the run (by its monitor, or by the
step collapsing next to it, diagnosed by :meth:`~hierlin.sim.events.Watch.diagnose_failure`).
"""

from __future__ import annotations

import numpy as np
import scipy.integrate

from hierlin.codegen.abi import CRAWL_FRACTION, CRAWL_STEPS
from hierlin.errors import SingularStateError
from hierlin.sim.events import Stop, Watch, refusal_status
from hierlin.status import Status
from hierlin._util import progress_bar

__all__ = ["SOLVERS", "run_ode"]

SOLVERS = {"DOP853": scipy.integrate.DOP853, "RK45": scipy.integrate.RK45,
           "RK23": scipy.integrate.RK23, "Radau": scipy.integrate.Radau,
           "BDF": scipy.integrate.BDF, "LSODA": scipy.integrate.LSODA}


class _Evaluator:
    """The controller at (t, x), evaluated once per point (the right-hand side, the monitors and
    the event search ask for the same points)."""

    def __init__(self, controller):
        self.controller = controller
        self.fast = getattr(controller, "evaluate_fast", None)
        self.key = None
        self.value = None
        self.refusal = None  # the last SingularStateError of a trial point
        self.bad = None      # (kind, t) of the last trial point refused, non-finite or failed
        self.error = None    # the last exception a controller raised (not a refusal)

    def __call__(self, t, x):
        key = (t, x.tobytes())
        if key == self.key:
            return self.value
        x = np.array(x, dtype=float)  # the controller's own contiguous copy (never the solver's)
        try:
            if self.fast is not None:
                d = self.fast(t, x)
                u = d.u
            else:
                u = np.asarray(self.controller.control_unchecked(t, x), dtype=float)
                d = None
        except SingularStateError as exc:
            self.refusal = exc
            u, d = None, None
        except Exception as exc:  # noqa: BLE001 - a user's controller or reference failed: a status
            self.error = exc
            self.bad = ("error", t)
            self.key, self.value = key, (None, None)
            return self.value
        if u is None:
            self.bad = ("refused", t)
        elif not np.isfinite(u).all():
            self.bad = ("non-finite", t)
        self.key, self.value = key, (u, d)
        return self.value

    def failure(self, watch, t, x, g, why) -> Stop:
        """The Stop of a collapsed step: the monitor that collapsed (the Watch's diagnosis), else
        the controller's own refusal or non-finite input beyond t (every trial step past it was
        rejected), else a solver failure."""
        stop = watch.diagnose_failure(t, x, g, why)
        if stop.status is not Status.SOLVER_FAILURE or self.bad is None or self.bad[1] < t:
            return stop
        kind, t_bad = self.bad
        if kind == "error":
            return Stop(Status.CONTROLLER_ERROR, t, x, f"the controller raised {type(self.error).__name__} "
                        f"beyond t = {t:.6f} s (last at t = {t_bad:.6f} s): {self.error}")
        if kind == "refused":
            exc = self.refusal
            st = refusal_status(exc)
            return Stop(st, t, x, f"the controller refuses every state a step beyond t = {t:.6f} s reaches "
                        f"(last at t = {t_bad:.6f} s): {exc}")
        return Stop(Status.NONFINITE_CONTROL, t, x, f"the control is not finite beyond t = {t:.6f} s (last "
                    f"non-finite at t = {t_bad:.6f} s): every step past it was rejected")


def run_ode(plant, controller, x0, t0: float, t_end: float, *, method="DOP853", rtol=1e-10,
            atol=1e-12, max_step=np.inf, singular_margin=1e-6, norm_tol=1e-6, progress=False,
            g_start=None, first_step=None):
    """Integrate the closed loop from (t0, x0) to t_end (``g_start``: the monitors' initial
    values for the margin test, when the run continues another from t0 > 0; ``first_step``:
    its step there, so that the continuation takes the steps the other run would have). A run whose
    accepted steps stay shorter than ``CRAWL_FRACTION * t_end`` for ``CRAWL_STEPS`` steps in a
    row ends as a solver failure (diagnosed): a stiff transient that would take hours.

    Returns
    -------
    (seg_t, seg_sol, status, message, t_stop, x_stop, n_steps, n_rhs) : the accepted steps'
    boundaries and dense outputs, and how the run ended.
    """
    watch = Watch(plant, controller, singular_margin=singular_margin, norm_tol=norm_tol)
    ev = _Evaluator(controller)
    n_rhs = [0]

    def rhs(t, x):
        n_rhs[0] += 1
        u, _ = ev(t, x)
        if u is None or not np.isfinite(u).all():
            return np.full(x.shape, np.nan)  # rejected by the error control: a smaller step
        return plant.dynamics_unchecked(x, u)

    def monitors(t, x):
        u, d = ev(t, x)
        if u is None:
            return np.full(len(watch.specs), np.nan)
        return watch.values(t, x, u, d)

    seg_t, seg_sol = [t0], []
    status, message = Status.COMPLETED, f"completed the run to t = {t_end:g} s"
    t_stop, x_stop = t_end, None
    n_steps = 0
    bar = progress_bar(progress, t_end - t0, unit="s (sim)")
    solver = None
    try:
        if hasattr(controller, "reset"):
            controller.reset()
        u0, _ = ev(t0, x0)
        if u0 is None and ev.bad and ev.bad[0] == "error":
            raise Stop(Status.CONTROLLER_ERROR, t0, x0, f"the controller raised {type(ev.error).__name__} at "
                       f"the initial state: {ev.error}")
        if u0 is None:
            exc = ev.refusal
            raw = getattr(controller, "evaluate_unchecked", None)
            if raw is not None and watch.specs:  # name the monitors on the wrong side, if any
                try:
                    d0 = raw(t0, x0)
                except SingularStateError:  # not even the raw law evaluates there (beta1 = 0 exactly)
                    d0 = None
                if d0 is not None:
                    with np.errstate(all="ignore"):
                        stop = watch.check_start(t0, x0, watch.values(t0, x0, d0.u, d0))
                    if stop is not None:
                        raise stop
            st = refusal_status(exc)
            raise Stop(st, t0, x0, f"the controller refuses the initial state: {exc}")
        watch.check_input(u0)
        g_prev = monitors(t0, x0)
        stop = watch.check_start(t0, x0, g_prev)
        if stop is not None:
            raise stop
        if not np.all(np.isfinite(u0)):
            raise Stop(Status.NONFINITE_CONTROL, t0, x0, "the control is not finite at the initial state")
        if g_start is not None:
            watch.g_start = np.array(g_start, dtype=float)
        extra = {} if first_step is None else {"first_step": min(first_step, t_end - t0)}
        solver = SOLVERS[method](rhs, t0, x0, t_end, rtol=rtol, atol=atol, max_step=max_step, **extra)
        crawl_h, crawl = CRAWL_FRACTION * t_end, 0
        while solver.status == "running":
            t_old = solver.t
            with np.errstate(all="ignore"):
                step_message = solver.step()
            if solver.status == "failed":
                why = step_message or "the step size collapsed"
                if ev.refusal is not None:
                    why = f"{why}; the controller refused a trial point: {ev.refusal}"
                raise ev.failure(watch, solver.t, solver.y, monitors(solver.t, solver.y), why)
            n_steps += 1
            crawl = crawl + 1 if solver.t - t_old < crawl_h else 0
            if crawl >= CRAWL_STEPS:
                u_now = ev(solver.t, solver.y)[0]
                raise ev.failure(
                    watch, solver.t, solver.y, monitors(solver.t, solver.y),
                    f"{CRAWL_STEPS} steps in a row shorter than {crawl_h:.1e} s: the closed loop is too stiff "
                    f"to integrate here (|u| = {np.max(np.abs(u_now)) if u_now is not None else np.inf:.3g})")
            sol = solver.dense_output()
            x_new = solver.y
            g_new = monitors(solver.t, x_new)
            stop = watch.check_step(t_old, solver.t, g_prev, g_new, x_new,
                                    locate=lambda s: (sol(s), monitors(s, sol(s))))
            seg_t.append(solver.t if stop is None else min(stop.t, solver.t))
            seg_sol.append(sol)
            if stop is not None:
                raise stop
            g_prev = g_new
            if bar is not None:
                bar.update(solver.t - t_old)
    except Stop as stop:
        status, t_stop, x_stop = stop.status, stop.t, stop.x
        message = f"{stop.status.value}: {stop.message}"
    finally:
        if bar is not None:
            bar.close()
    if x_stop is None:
        x_stop = np.array(solver.y, dtype=float)
        t_stop = float(solver.t)
    return seg_t, seg_sol, status, message, float(t_stop), x_stop, n_steps, n_rhs[0]


def sample_segments(ts, seg_t, seg_sol, x0) -> np.ndarray:
    """States at times ts from the dense outputs of the accepted steps."""
    X = np.empty((len(ts), x0.size))
    if not seg_sol:
        X[:] = x0
        return X
    edges = np.asarray(seg_t)
    idx = np.clip(np.searchsorted(edges, ts, side="right") - 1, 0, len(seg_sol) - 1)
    for i in np.unique(idx):
        sel = idx == i
        X[sel] = np.asarray(seg_sol[i](ts[sel])).T
    X[ts == seg_t[0]] = x0
    return X
