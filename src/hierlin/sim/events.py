"""The one mechanism that ends runs: monitors -> statuses, for every loop.

A :class:`Watch` collects the monitors a plant and a controller declare
(:class:`~hierlin.constraints.MonitorSpec`) and the plant's manifold constraints, and decides,
the same way for the SciPy, sample-and-hold, MuJoCo and compiled loops:

* at the start: a monitor that is zero, non-finite or of the wrong sign refuses the initial
  state (:meth:`Watch.check_start`);
* after each step: a monitor that changed sign (located by root finding on the step's dense
  output where the loop has one, else at the step's end, said so in the message), fell below
  ``singular_margin`` times its initial magnitude, or a constraint that drifted past
  ``norm_tol`` (:meth:`Watch.check_step`).

A loop raises the returned :class:`Stop`; its ``status``, ``t``, ``x`` and ``message`` become the
result's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from hierlin.constraints import MonitorSpec, constraint_drift
from hierlin.errors import InvalidInputError
from hierlin.status import Status

__all__ = ["Stop", "Watch", "refusal_status"]


class Stop(Exception):
    """How and where a run ends (raised inside a loop, caught by it)."""

    def __init__(self, status: Status, t, x, message: str, condition: str | None = None):
        super().__init__(message)
        self.status, self.t, self.x, self.message = status, float(t), np.array(x, dtype=float), message
        #: the physical condition a refusing law named (SingularStateError.condition), if any
        self.condition = condition


def _floats(g) -> list:
    """A monitor vector's entries as Python floats."""
    return g.tolist() if type(g) is np.ndarray and g.ndim == 1 else np.ravel(g).tolist()


def _sign(a: float) -> float:
    """np.sign of a float (NaN for NaN)."""
    return (a > 0) - (a < 0) if a == a else math.nan


def refusal_status(exc) -> Status:
    """The status of a :class:`~hierlin.errors.SingularStateError`: ``SINGULAR_BETA1`` for the
    scalar beta1, ``SINGULAR_DECOUPLING`` for every other condition."""
    return Status.SINGULAR_BETA1 if getattr(exc, "which", "") == "beta1" else Status.SINGULAR_DECOUPLING


def _specs(obj) -> tuple:
    if obj is None or not hasattr(obj, "monitor_specs"):
        return ()
    specs = tuple(obj.monitor_specs())
    for s in specs:
        if not isinstance(s, MonitorSpec):
            raise TypeError(f"{type(obj).__name__}.monitor_specs() must return MonitorSpec objects; got {s!r}")
    return specs


@dataclass
class Watch:
    """Monitors and constraints of a (plant, controller) pair.

    Parameters
    ----------
    plant : Plant
    controller : Controller
    singular_margin : float
        A monitor below this fraction of its initial magnitude ends the run (0 disables).
    norm_tol : float
        Largest constraint violation (``plant.constraints()``).
    forces : callable, optional
        ``t -> extra`` passed to the plant's monitors (external forces change the tension).
    ignore : tuple of str
        Names of monitors this loop does not watch (the slack cable's loop: the law's ``N1``,
        whose zero is the slack boundary its fallback flies, and the plant's ``tension``, whose
        sign is its mode).
    """

    plant: object
    controller: object
    singular_margin: float = 1e-6
    norm_tol: float = 1e-6
    plant_monitor: object = None  # (t, x, u) -> values; default plant.monitor_values
    ignore: tuple = ()

    def __post_init__(self):
        c_all, p_all = _specs(self.controller), _specs(self.plant)
        self._keep_c = [k for k, s in enumerate(c_all) if s.name not in self.ignore]
        self._keep_p = [k for k, s in enumerate(p_all) if s.name not in self.ignore]
        self._all_c, self._all_p = len(self._keep_c) == len(c_all), len(self._keep_p) == len(p_all)
        self.controller_specs = tuple(c_all[k] for k in self._keep_c)
        self.plant_specs = tuple(p_all[k] for k in self._keep_p)
        self.specs = self.controller_specs + self.plant_specs
        self.names = tuple(s.name for s in self.specs)
        self.constraints = tuple(self.plant.constraints()) if hasattr(self.plant, "constraints") else ()
        if self.plant_monitor is None and p_all:
            self.plant_monitor = self.plant.monitor_values
        self.g_start = None
        self._start_floats = (None, [])  # (g_start, its floats) for the margin's test

    # ------------------------------------------------------------------ values
    def values(self, t: float, x: np.ndarray, u: np.ndarray, d=None) -> np.ndarray:
        """All monitors at one state (controller's first, then the plant's)."""
        out = []
        if self.controller_specs:
            vals = self.controller.monitor_values(t, x, d)
            out.extend(vals if self._all_c else [vals[k] for k in self._keep_c])
        if self.plant_specs:
            vals = np.ravel(self.plant_monitor(t, x, u)).tolist()
            out.extend(vals if self._all_p else [vals[k] for k in self._keep_p])
        return np.array(out, dtype=float)

    def values_batch(self, T: np.ndarray, X: np.ndarray, U: np.ndarray, traj=None) -> np.ndarray:
        """All monitors along samples, (K, n_monitors); ``traj``: the controller's
        ``trajectory_values`` at the samples, when the caller has them."""
        cols = []
        with np.errstate(all="ignore"):
            if self.controller_specs:
                vals = (self.controller.monitor_values_batch(T, X) if traj is None
                        else self.controller.monitor_values_batch(T, X, traj=traj))
                cols.append(np.asarray(vals, dtype=float)[:, self._keep_c])
            if self.plant_specs:
                cols.append(np.asarray(self.plant_monitor(T, X, U), dtype=float).reshape(len(T), -1)[:, self._keep_p])
        return np.concatenate(cols, axis=1) if cols else np.zeros((len(T), 0))

    def check_input(self, u) -> None:
        """Raise InvalidInputError when the controller's input does not fit the plant (a
        controller for another system): checked once, at the first evaluation of a run."""
        m = getattr(self.plant, "input_dim", None)
        shape = np.shape(u)
        if m is not None and shape != (m,):
            raise InvalidInputError(
                f"{type(self.controller).__name__} returned an input of shape {shape}; the plant "
                f"{type(self.plant).__name__} has {m} inputs {tuple(getattr(self.plant, 'input_names', ()))}: "
                "pair the controller with the plant it was built for")

    # ------------------------------------------------------------------ decisions
    def check_start(self, t: float, x: np.ndarray, g: np.ndarray):
        """A Stop when the initial state is singular or on the singular side of a monitor."""
        self.g_start = np.array(g, dtype=float)
        wrong = [k for k, (gk, s) in enumerate(zip(g, self.specs))
                 if gk == 0 or not np.isfinite(gk) or (s.sign != 0 and np.sign(gk) != s.sign)]
        if wrong:
            listed = "; ".join(f"{self.specs[k].label} = {g[k]:.3e}" for k in wrong)
            # a monitor with a value on the wrong side names the condition; non-finite ones
            # (a tension computed from an infinite input) are its consequences
            k = ([k for k in wrong if np.isfinite(g[k])] or wrong)[0]
            return Stop(self.specs[k].status, t, x,
                        f"the initial state is singular: {listed} (each must be nonzero, with the sign it "
                        "has at regular states); start nearer the reference or with a gentler first demand")
        drift, which = constraint_drift(self.constraints, x)
        if drift > self.norm_tol:
            return Stop(Status.NORM_DRIFT, t, x, f"the initial state violates the constraint {which} "
                        f"by {drift:.2e} > norm_tol = {self.norm_tol:.1e}")
        return None

    def check_step(self, t_old: float, t_new: float, g_old: np.ndarray, g_new: np.ndarray,
                   x_new: np.ndarray, locate=None, where: str = "step"):
        """A Stop when the step [t_old, t_new] met a monitor's zero, the margin or a drift.

        ``locate``: ``s -> (x(s), monitor values at s)`` on the step's dense output; without it
        an event is reported at ``t_new`` ("located to one {where}")."""
        new, old = _floats(g_new), _floats(g_old)  # floats: np.sign's tests, cheaper
        crossed = [k for k in range(len(new))
                   if not math.isfinite(new[k]) or new[k] == 0 or _sign(new[k]) != _sign(old[k])]
        if locate is not None:
            stop = self._located(crossed, t_old, t_new, g_old, g_new, x_new, locate)
        elif crossed:
            k = max(crossed, key=lambda k: self.specs[k].priority)
            stop = Stop(self.specs[k].status, t_new, x_new, f"{self.specs[k].label} reached {g_new[k]:.3e} at "
                        f"t = {t_new:.6f} s (located to one {where})")
        else:
            stop = self._margin_at_end(t_new, g_new, x_new)
        if stop is not None:
            return stop
        drift, which = constraint_drift(self.constraints, x_new)
        if drift > self.norm_tol:
            return Stop(Status.NORM_DRIFT, t_new, x_new,
                        f"the constraint {which} drifted by {drift:.2e} > norm_tol = {self.norm_tol:.1e} "
                        f"at t = {t_new:.6f} s")
        return None

    def _levels(self):
        return self.singular_margin * np.abs(self.g_start) if self.singular_margin else None

    def _located(self, crossed, t_old, t_new, g_old, g_new, x_new, locate):
        """The earliest event in the step on its dense output: for each monitor that crossed zero
        or ends the step below its margin, the time its magnitude met singular_margin times its
        initial one (a monitor that reaches zero continuously meets that level first, so the
        event does not depend on where the steps end), else — margin disabled, or a crossing
        through a pole or a non-finite value — the time of its sign change."""
        levels = self._levels()
        with np.errstate(divide="ignore", invalid="ignore"):
            below = [] if levels is None else [k for k in np.flatnonzero(np.abs(g_new) < levels) if k not in crossed]
        events = []  # (t, -priority, k, kind, root)
        for k in list(crossed) + below:
            root = None
            if k in crossed:
                try:
                    root = (brentq(lambda s, k=k: locate(s)[1][k], t_old, t_new, xtol=1e-12, rtol=1e-15)
                            if np.isfinite(g_new[k]) else t_new)
                except ValueError:  # not bracketed (non-finite inside): the step's end
                    root = t_new
            t_k, kind = (root, "zero") if root is not None else (t_new, "margin")
            if levels is not None and levels[k] > 0 and abs(g_old[k]) > levels[k]:
                # g_k comes down from the side it had: |g_k| meets the level where side * g_k
                # does, bracketed on [t_old, root] even when the root search fell back to the
                # step's end (a refusal next to the zero: side * g_k is below the level there)
                side = np.sign(g_old[k])
                end = t_new if root is None else root
                try:
                    t_m = brentq(lambda s, k=k: side * locate(s)[1][k] - levels[k], t_old, end,
                                 xtol=1e-12, rtol=1e-15)
                    if t_m <= t_k:
                        t_k, kind = t_m, "margin"
                except ValueError:  # not bracketed (non-finite on the way): the zero, or the end
                    pass
            events.append((t_k, -self.specs[k].priority, int(k), kind, root))
        if not events:
            return None
        t0 = min(e[0] for e in events)
        t_hit, _, k, kind, root = min((e for e in events if e[0] - t0 <= 1e-9), key=lambda e: (e[1], e[0]))
        x_hit, g_all = locate(t_hit)
        spec = self.specs[k]
        if kind == "zero":
            return Stop(spec.status, t_hit, x_hit, f"{spec.label} crossed zero at t = {t_hit:.6f} s")
        then = f"; it crosses zero at t = {root:.6f} s" if root is not None else ""
        return Stop(spec.status, t_hit, x_hit,
                    f"{spec.label} fell to {g_all[k]:.3e} at t = {t_hit:.6f} s, below singular_margin = "
                    f"{self.singular_margin:.0e} times its initial value {self.g_start[k]:.3e}{then}: the "
                    "state is at the singular condition")

    def _margin_at_end(self, t_new, g_new, x_new):
        """Without a dense output: the monitor furthest below its margin at the step's end."""
        margin = self.singular_margin
        if not margin or not len(g_new):
            return None
        # |g| / |g_start| < margin on floats (a zero g_start: a ratio inf or NaN, never below)
        if self._start_floats[0] is not self.g_start:  # check_start sets g_start once a run
            self._start_floats = (self.g_start, _floats(self.g_start))
        if not any(g0 != 0 and abs(g) / abs(g0) < margin
                   for g, g0 in zip(_floats(g_new), self._start_floats[1])):
            return None
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.abs(g_new) / np.abs(self.g_start)
        k = int(np.nanargmin(ratio))
        return Stop(self.specs[k].status, t_new, x_new,
                    f"{self.specs[k].label} fell to {g_new[k]:.3e} at t = {t_new:.6f} s, below "
                    f"singular_margin = {self.singular_margin:.0e} times its initial value "
                    f"{self.g_start[k]:.3e}: the state is at the singular condition")

    def first_event(self, G: np.ndarray, X: np.ndarray):
        """Index of the first sample k >= 1 whose step [k-1, k] meets an event, or None: the
        tests of :meth:`check_step` over all steps at once (sign change, zero or non-finite
        monitor, the margin relative to ``G[0]``, a constraint's drift), for a loop whose
        samples are computed already; :meth:`check_step` then decides that step.

        Parameters
        ----------
        G : numpy.ndarray, shape (K, n_monitors)
            The monitors at the samples (:meth:`values_batch`).
        X : numpy.ndarray, shape (K, n)
            The states at the samples.

        Returns
        -------
        int or None
        """
        if len(G) < 2:
            return None
        with np.errstate(all="ignore"):
            bad = np.zeros(len(G) - 1, dtype=bool)
            if G.shape[1]:
                g0, g1 = G[:-1], G[1:]
                bad |= np.any(~np.isfinite(g1) | (g1 == 0) | (np.sign(g1) != np.sign(g0)), axis=1)
                if self.singular_margin:
                    bad |= np.any(np.abs(g1) / np.abs(G[0]) < self.singular_margin, axis=1)
            for c in self.constraints:
                v = c.violation(X[1:])
                bad |= ~np.isfinite(v) | (v > self.norm_tol)
        return int(np.argmax(bad)) + 1 if bad.any() else None

    def diagnose_failure(self, t: float, x: np.ndarray, g_end: np.ndarray, why: str) -> Stop:
        """A solver whose step collapsed next to a singular condition names that condition: the
        monitor that shrank most, if it fell below 1e-6 of its initial magnitude (an asymptotic
        approach, such as R(3,3) -> 0 where the yaw output's derivatives blow up, shows no sign
        change for the event search to find)."""
        if len(g_end) and self.g_start is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.abs(g_end) / np.abs(self.g_start)
            if np.any(np.isfinite(ratio)):
                k = int(np.nanargmin(ratio))
                if ratio[k] < 1e-6:
                    return Stop(self.specs[k].status, t, x,
                                f"{self.specs[k].label} approached zero ({g_end[k]:.3e}) at t = {t:.6f} s, "
                                f"where the solver's step collapsed ({why})")
        return Stop(Status.SOLVER_FAILURE, t, x, f"the solver failed at t = {t:.6f} s: {why}")
