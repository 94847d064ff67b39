"""Gains from the closed form: :func:`tune`.

The closed loop of the hierarchical law is four linear chains, so the whole transient from any
initial state is ``exp((A + B F) t) xi(0)`` mapped through the flatness map
(:func:`hierlin.quadload.analytic.analytic_solution`) — no simulation is needed to score a set
of gains. :func:`tune` scores a family of gains: the paper's LQR poles (Q = I, R = 1) of the
horizontal chains h2, h3 scaled by one speed factor and those of the altitude and yaw chains
h1, h4 by another (a factor s multiplies every pole by s, so the transient runs s times faster
with the same shape). For each candidate and each initial state it computes the closed-form
transient over the horizon and rejects the candidate where the transient meets a singular
condition or leaves a limit (:func:`hierlin.studies.certify.limit_violations`: thrust and
moment limits, largest tilt, smallest tension); among the others it picks the one with the
smallest RMS load-position error over the horizon (the worst over the initial states). The
winner is then certified (:func:`~hierlin.studies.certify.certify` with the same limits) and,
with ``confirm``, flown by :func:`hierlin.simulate` from each initial state: the simulation
must follow the closed form (the largest state difference is reported).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from hierlin._util import progress_bar
from hierlin.control.hierarchical import HierarchicalController
from hierlin.engine.gains import Poles
from hierlin.errors import InvalidInputError, SingularStateError
from hierlin.quadload.analytic import analytic_solution
from hierlin.quadload.model import QuadLoad, require_quadload
from hierlin.sim.api import simulate
from hierlin.studies.certify import certify, check_limits, trajectory_metrics

__all__ = ["tune", "TuneResult", "SPEEDS"]

#: The default grid of speed factors (each chain family's poles times s).
SPEEDS = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0)


@dataclass(frozen=True)
class TuneResult:
    """The outcome of :func:`tune`.

    Attributes
    ----------
    gains : list of Poles or None
        The chosen gains, in the order HierarchicalController takes them (h1, h2, h3, h4);
        None where no candidate is feasible.
    speeds : tuple or None
        (horizontal, vertical) speed factors of the chosen gains.
    rms_error : float or None
        The chosen gains' worst RMS load-position error over the horizon, m (closed form).
    certificate : Certificate or None
        :func:`~hierlin.studies.certify.certify` of the chosen gains from the first initial
        state, with the limits.
    confirmed : dict or None
        With ``confirm``: per initial state the simulation's status and its largest state
        difference to the closed form.
    candidates : tuple of dict
        Every candidate: speeds, feasible, rms_error (or the reason it was rejected).
    settings : dict
        How it was made.
    """

    gains: list | None
    speeds: tuple | None
    rms_error: float | None
    certificate: object
    confirmed: dict | None
    candidates: tuple
    settings: dict = field(default_factory=dict)

    def describe(self) -> str:
        """A summary in words."""
        if self.gains is None:
            return (f"no feasible gains among {len(self.candidates)} candidates (every one meets a singular "
                    "condition or leaves a limit); widen the limits or slow the reference")
        h, v = self.speeds
        lines = [f"gains: horizontal chains x{h:g}, altitude and yaw x{v:g} the paper's LQR poles; RMS load "
                 f"error {self.rms_error:.4g} m over {self.settings['t_end']:g} s (closed form), "
                 f"{sum(c['feasible'] for c in self.candidates)}/{len(self.candidates)} candidates feasible"]
        if self.certificate is not None:
            lines.append(self.certificate.describe().splitlines()[0])
        if self.confirmed:
            worst = max(c["max_state_difference"] for c in self.confirmed["runs"])
            lines.append(f"confirmed by simulation: {self.confirmed['statuses']}, largest state difference to the "
                         f"closed form {worst:.2e}")
        return "\n".join(lines)


def _family(base_poles, h: float, v: float) -> list:
    """The paper's chain poles scaled: h1 and h4 by v, h2 and h3 by h."""
    return [Poles(tuple(p * s for p in poles)) for poles, s in zip(base_poles, (v, h, h, v))]


def _score(ctrl, x0s, t, lim) -> tuple:
    """(worst RMS load error, None) or (None, reason) of one candidate over the initial states."""
    worst = 0.0
    ref_pos = np.asarray(ctrl.reference(t))[:, 0:3]
    for j, x0 in enumerate(x0s):
        try:
            a = analytic_solution(ctrl, x0, t)
        except SingularStateError as exc:
            return None, f"x0[{j}]: singular at t = {exc.t:.4g} s"
        m = trajectory_metrics(t, a.x, a.u, a.flat.tension, a.flat.N1, ctrl.model.params, **lim)
        if m["first_failure"] is not None:
            tf, cond = m["first_failure"]
            return None, f"x0[{j}]: {cond} at t = {tf:.4g} s"
        if m["violations"]:
            tv, quantity, value, limit = m["violations"][0]
            return None, f"x0[{j}]: {quantity} {value:.4g} (limit {limit:.4g}) at t = {tv:.4g} s"
        e = np.linalg.norm(a.x[:, 7:10] - ref_pos, axis=1)
        worst = max(worst, float(np.sqrt(np.mean(e * e))))
    return worst, None


def tune(model: QuadLoad, reference, x0s, *, limits=None, max_tilt: float | None = None,
         min_tension: float | None = None, speeds=SPEEDS, t_end: float | None = None,
         n_samples: int = 1501, confirm: bool = True, progress: bool = False) -> TuneResult:
    """Choose the chain gains from the closed form (see the module docstring).

    Parameters
    ----------
    model : QuadLoad
        The vehicle.
    reference : Reference
        The reference to track.
    x0s : array_like, (19,) or (N, 19)
        The initial states the gains must handle.
    limits : ActuatorLimits, optional
        Thrust and moment limits of the vehicle.
    max_tilt : float, optional
        Largest tilt, degrees.
    min_tension : float, optional
        Smallest cable tension, N.
    speeds : sequence of float
        The grid of speed factors (each > 0), for both chain families.
    t_end : float, optional
        Horizon in s (default: three periods, or the total time plus 5 s).
    n_samples : int
        Samples of the closed form over the horizon.
    confirm : bool
        Fly the chosen gains with :func:`hierlin.simulate` from each initial state.
    progress : bool
        A progress bar over the candidates on a terminal.

    Returns
    -------
    TuneResult
    """
    require_quadload(model)
    check_limits(limits, max_tilt, min_tension)
    try:
        sp = tuple(float(s) for s in speeds)
    except (TypeError, ValueError):
        raise InvalidInputError(f"speeds must be a sequence of positive numbers; got {speeds!r}") from None
    if not sp or not all(np.isfinite(s) and s > 0 for s in sp):
        raise InvalidInputError(f"speeds must be a nonempty sequence of positive finite numbers; got {speeds!r}")
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 10:
        raise InvalidInputError(f"n_samples must be an integer >= 10; got n_samples = {n_samples!r}")
    X0 = np.atleast_2d(np.asarray(x0s, dtype=float))
    if X0.ndim != 2 or X0.shape[1] != 19 or len(X0) == 0:
        raise InvalidInputError(f"x0s must be a state (19,) or states (N, 19); got shape {np.shape(x0s)}")
    X0 = np.array([model.validate_state(x, f"x0s[{j}]") for j, x in enumerate(X0)])
    if t_end is None:
        t_end = 3 * reference.period if hasattr(reference, "period") else float(reference.total_time) + 5.0
    if not (np.isfinite(t_end) and t_end > 0):
        raise InvalidInputError(f"t_end must be a positive number of s; got t_end = {t_end!r}")
    t = np.linspace(0.0, float(t_end), int(n_samples))
    base = HierarchicalController(model, reference)
    base_poles = [tuple(np.linalg.eigvals(M).tolist()) for M in base.closed_loop]
    lim = dict(limits=limits, max_tilt=max_tilt, min_tension=min_tension)
    grid = list(itertools.product(sp, sp))
    bar = progress_bar(progress, len(grid), unit="candidate")
    candidates, best = [], None
    try:
        for h, v in grid:
            gains = _family(base_poles, h, v)
            ctrl = HierarchicalController(model, reference, gains)
            rms, why = _score(ctrl, X0, t, lim)
            candidates.append({"speeds": (h, v), "feasible": why is None, "rms_error": rms, "rejected": why})
            # the smallest error; among equal ones the slower (gentler) gains
            if rms is not None and (best is None or (rms, h + v) < (best[0], sum(best[1]))):
                best = (rms, (h, v), gains)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    settings = {"reference": repr(reference), "t_end": float(t_end), "n_samples": int(n_samples),
                "speeds_grid": list(sp), "n_initial_states": len(X0), "limits": None if limits is None else repr(limits),
                "max_tilt_deg": max_tilt, "min_tension_N": min_tension, "params": model.params.as_dict()}
    if best is None:
        return TuneResult(gains=None, speeds=None, rms_error=None, certificate=None, confirmed=None,
                          candidates=tuple(candidates), settings=settings)
    rms, speeds_best, gains = best
    cert = certify(reference, params=model.params, x0=X0[0], gains=gains, t_end=float(t_end), search=False, **lim)
    confirmed = None
    if confirm:
        ctrl = HierarchicalController(model, reference, gains)
        runs = []
        for x0 in X0:
            res = simulate(model, ctrl, x0, float(t_end))
            a = analytic_solution(ctrl, x0, res.t)
            runs.append({"status": res.status.value, "max_state_difference": float(np.abs(res.x - a.x).max())})
        confirmed = {"statuses": sorted({r["status"] for r in runs}), "runs": runs}
    return TuneResult(gains=gains, speeds=speeds_best, rms_error=rms, certificate=cert, confirmed=confirmed,
                      candidates=tuple(candidates), settings=settings)
