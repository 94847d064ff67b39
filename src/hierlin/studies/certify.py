"""A pre-flight certificate of regularity (paper §4: the analytic solution lets one check a
trajectory for singularities before flying it), for any reference.

:func:`certify` computes, without simulating, along the reference (the closed loop started on
it) and along the analytic closed-loop transient from a given initial state: the margins of
the four singular conditions (min N1, max p3, min R(3,3), max (p, R e3)) and the two the paper
misses (zero thrust, the yaw coordinate's), the minimum cable tension, the peak thrust and
moments, the largest tilt (angle of R e3 from vertical) and swing (angle of p from -e3), and
the first time and condition that fails. For a periodic reference it finds the fastest regular
period, for a waypoint reference the shortest regular total time (bisection), along the
reference and from the start.

It answers three questions, in the words every command and document of hierlin uses:

* **regular along the reference**: the closed loop started *on* the reference (no transient)
  meets no singular condition. The saddle is regular along the reference for T >= 5.947 s
  (R(3,3) = 0 below it; ``hierlin certify saddle --x0 start``).
* **regular from this start**: the closed loop started at ``x0`` meets none, over its
  transient and the reference after it. From eq. (18), the start of every command by default,
  the saddle is regular for T >= 6.203 s (R(3,3) = 0 on the transient below it; ``hierlin
  certify saddle``), so T = 6 is regular along the reference and not from eq. (18): ``hierlin
  simulate --period 6`` stops at R(3,3) = 0 at t = 2.64 s where the certificate says 2.64 s.
* **flyable within limits**: regular from this start, and the thrust, moments, tilt and cable
  tension stay within the limits given (only asked when some are given).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hierlin.errors import InvalidInputError, SingularStateError
from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.singularity import CONDITION_TEXT
from hierlin.quadload.flatness import flat_to_state
from hierlin.quadload.analytic import analytic_solution
from hierlin.control.hierarchical import HierarchicalController
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.actuation import ActuatorLimits
from hierlin.studies.factories import describe_start
from hierlin.vehicles.rotors import RotorLayout, RotorLimits
from hierlin.quadload.envelope import limit_violations, trajectory_metrics

__all__ = ["Certificate", "certify", "trajectory_metrics", "limit_violations", "check_limits", "fastest_regular"]


def check_limits(limits, max_tilt, min_tension, rotors=None) -> None:
    """Refuse limits that are not an ActuatorLimits, a tilt outside (0, 180] degrees or a
    non-finite tension, naming the argument.

    Parameters
    ----------
    limits : ActuatorLimits or None
    max_tilt : float or None
    min_tension : float or None
    rotors : (RotorLayout, RotorLimits) or None
    """
    if rotors is not None and not (isinstance(rotors, tuple) and len(rotors) == 2
                                   and isinstance(rotors[0], RotorLayout) and isinstance(rotors[1], RotorLimits)):
        raise InvalidInputError(f"rotors must be a pair (RotorLayout, RotorLimits) (hierlin.vehicles.rotors); "
                                f"got rotors = {rotors!r}")
    if limits is not None and not isinstance(limits, ActuatorLimits):
        raise InvalidInputError(f"limits must be an ActuatorLimits (hierlin.sim.conditions); got {limits!r}")
    for name, v, lo in (("max_tilt", max_tilt, 0.0), ("min_tension", min_tension, None)):
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v) \
                or (lo is not None and not 0 < v <= 180):
            raise InvalidInputError(f"{name} must be a finite number{' of degrees in (0, 180]' if lo is not None else ' of N'}; "
                                    f"got {name} = {v!r}")


@dataclass(frozen=True)
class Certificate:
    """The outcome of :func:`certify` (the three questions of the module docstring).

    Attributes
    ----------
    regular : bool
        True when the flight is regular along the reference and (where a start was given)
        from that start.
    first_failure : tuple or None
        (segment "reference" or "transient", time [s], condition).
    reference : dict
        :func:`trajectory_metrics` along the reference.
    transient : dict or None
        The same along the analytic transient from ``x0`` (None: no start given).
    fastest : dict or None
        Along the reference: {"kind": "period" or "total_time", "value": s, "condition": met
        just below}.
    settings : dict
        How it was made (reference, start, horizon, samples, parameters, gains, limits).
    flyable : bool or None
        With limits given (actuator limits, max_tilt, min_tension): True when the flight is
        regular and the reference and the transient stay within every one of them; None
        without limits (regular is not flyable: a regular 0.5 s circle needs 63 N of thrust).
    first_violation : tuple or None
        (segment, time [s], quantity, value, limit) of the earliest limit left, or None.
    excursion : dict or None
        For a waypoint reference (:meth:`~hierlin.references.trajectories.Waypoints.excursion`):
        the largest distance in m of the reference from the waypoint polyline
        (``max_polyline_distance_m``, at ``t_polyline``), its largest overshoot beyond the box
        of a segment's two waypoints (``max_overshoot_m``, in ``segment``) and how the knot
        times were chosen (``allocation``); None for other references.
    fastest_from_start : dict or None
        As ``fastest``, from the same start state ``x0`` for every period (total time): the
        fastest for which the flight is regular along the reference and from this start.
    """

    regular: bool
    first_failure: tuple | None
    reference: dict
    transient: dict | None
    fastest: dict | None
    settings: dict = field(default_factory=dict)
    flyable: bool | None = None
    first_violation: tuple | None = None
    excursion: dict | None = None
    fastest_from_start: dict | None = None

    @property
    def regular_along_reference(self) -> bool:
        """No singular condition along the reference (the closed loop started on it)."""
        return bool(self.reference.get("regular"))

    @property
    def regular_from_start(self) -> bool | None:
        """No singular condition from the start ``x0``, over the transient and along the
        reference (None: no start given)."""
        if self.transient is None:
            return None
        return bool(self.transient.get("regular")) and self.regular_along_reference

    def verdict(self) -> str:
        """One line: REGULAR or SINGULAR, and of what; FLYABLE or NOT FLYABLE where limits
        were given."""
        start = self.settings.get("start")
        if not self.regular_along_reference:
            words = "SINGULAR along the reference"
        elif self.regular_from_start is None:
            words = "REGULAR along the reference (no start checked)"
        elif self.regular_from_start:
            words = f"REGULAR along the reference and from this start ({start})"
        else:
            words = f"REGULAR along the reference, SINGULAR from this start ({start})"
        if self.flyable is not None:
            words += ", FLYABLE within the limits" if self.flyable else ", NOT FLYABLE within the limits"
        return words

    def describe(self) -> str:
        """The certificate in words: the three questions and their answers, the margins."""
        lines = [f"certificate for {self.settings.get('reference')}: {self.verdict()}"]

        def failure(segment):
            if self.first_failure is None or self.first_failure[0] != segment:
                return ""
            _, t, cond = self.first_failure
            return f": at t = {t:.4f} s: {CONDITION_TEXT.get(cond, 'the cable tension reaches zero (slack)')}"

        lines.append(f"  regular along the reference:  {'yes' if self.regular_along_reference else 'NO'}"
                     f"{failure('reference')}")
        start = self.settings.get("start")
        if self.regular_from_start is None:
            lines.append("  regular from this start:      not checked (no start: pass x0, or --x0 paper|start)")
        else:
            horizon = self.settings.get("t_end_transient")
            lines.append(f"  regular from this start:      {'yes' if self.regular_from_start else 'NO'} (start "
                         f"{start}, over [0, {horizon:g}] s){failure('transient')}")
        if self.flyable is None:
            lines.append("  flyable within limits:        not checked (no limits given: f_max, M_max, max_tilt, "
                         "min_tension)")
        else:
            lines.append(f"  flyable within limits:        {'yes' if self.flyable else 'NO'}")
        if self.first_violation:
            where, t, quantity, value, limit = self.first_violation
            lines.append(f"  first limit left: {where} at t = {t:.4f} s: {quantity}: {value:.4g} (limit {limit:.4g})")
        for name, m in (("reference", self.reference), ("transient", self.transient)):
            if m is None or "min_N1" not in m:
                continue
            lines.append(f"  {name}: min N1 {m['min_N1']:.4g} m/s^2, max p3 {m['max_p3']:.4g}, "
                         f"min R(3,3) {m['min_R33']:.4g}, max (p, Re3) {m['max_pRe3']:.4g}, "
                         f"min thrust/mg {m['min_thrust']:.4g}, min |cos pitch| {m['min_yaw']:.4g}, "
                         f"min tension {m['min_tension']:.4g} N")
            lines.append(f"  {' ' * len(name)}  peak thrust {m['max_thrust']:.4g} N, peak |M| "
                         f"{np.round(m['max_abs_moment'], 5).tolist()} N m, tilt {m['max_tilt_deg']:.1f} deg, "
                         f"swing {m['max_swing_deg']:.1f} deg")
        if self.excursion is not None:
            e = self.excursion
            lines.append(f"  waypoints: max distance from the waypoint polyline {e['max_polyline_distance_m']:.3g} m "
                         f"(t = {e['t_polyline']:.3f} s), overshoot beyond a segment's waypoints "
                         f"{e['max_overshoot_m']:.3g} m (segment {e['segment']}); knot times {e['allocation']}")
        for what, fast in (("along the reference", self.fastest), ("from this start", self.fastest_from_start)):
            if fast:
                below = f"below it: {fast['condition']}" if fast["condition"] else "regular down to the search floor"
                lines.append(f"  fastest regular {fast['kind'].replace('_', ' ')} {what}: {fast['value']:.4f} s "
                             f"({below})")
        return "\n".join(lines)

    def as_dict(self) -> dict:
        return {"regular": self.regular, "regular_along_reference": self.regular_along_reference,
                "regular_from_start": self.regular_from_start, "first_failure": self.first_failure,
                "flyable": self.flyable, "first_violation": self.first_violation,
                "reference": self.reference, "transient": self.transient,
                "fastest": self.fastest, "fastest_from_start": self.fastest_from_start,
                "excursion": self.excursion, "settings": self.settings}


def _horizon(reference) -> float:
    if hasattr(reference, "period"):
        return float(reference.period)
    if hasattr(reference, "total_time"):
        return float(reference.total_time) + 2.0
    raise InvalidInputError("t_end is required for a reference with neither a period nor a total_time")


def _reference_flat(reference, params, t):
    """The reference's flat state (flat_to_state), or (None, (t, condition)) where it is singular."""
    D = reference.derivatives(t, 6)
    try:
        return flat_to_state(D[:, :, 0:3], D[:, 0:3, 3], params, t=t), None
    except SingularStateError as exc:
        return None, (exc.t, "N1" if "free fall" in str(exc) else "R33" if "R(3,3)" in str(exc) else "thrust")


def _reference_metrics(reference, params, t, **limits):
    fs, fail = _reference_flat(reference, params, t)
    if fs is None:
        return None, fail
    return trajectory_metrics(t, fs.x, fs.u, fs.tension, fs.N1, params, **limits), None


def _regular_reference(reference, params, n_samples) -> tuple[bool, str | None]:
    t = np.linspace(0.0, _horizon(reference), n_samples)
    m, fail = _reference_metrics(reference, params, t)
    if m is None:
        return False, fail[1]
    return m["regular"], None if m["first_failure"] is None else m["first_failure"][1]


def _transient_horizon(reference) -> float:
    """The transient's default horizon: 3 periods (``hierlin simulate``'s default t_end), or
    the total time plus 5 s."""
    return 3 * reference.period if hasattr(reference, "period") else _horizon(reference) + 3.0


def _transient_metrics(reference, params, x0, gains, tt, **lim):
    """:func:`trajectory_metrics` along the analytic closed loop from x0 (a dict with regular
    False and the first failure where the flatness map meets a singular state)."""
    ctrl = HierarchicalController(QuadLoad(params), reference, gains)
    try:
        a = analytic_solution(ctrl, x0, tt)
        return trajectory_metrics(tt, a.x, a.u, a.flat.tension, a.flat.N1, params, **lim)
    except SingularStateError as exc:
        return {"regular": False, "first_failure": (float(exc.t), exc.condition or exc.which), "violations": []}


def _regular_from(x0, gains, n_samples):
    """A regularity check for the bisection: along the reference, then from x0."""
    def check(reference, params):
        ok, cond = _regular_reference(reference, params, n_samples)
        if not ok:
            return ok, cond
        tt = np.linspace(0.0, _transient_horizon(reference), n_samples)
        m = _transient_metrics(reference, params or QuadLoadParams(), x0, gains, tt)
        return m["regular"], None if m["first_failure"] is None else m["first_failure"][1]
    return check


def fastest_regular(make, start: float, params=None, *, tol: float = 1e-3, n_samples: int = 2001,
                    floor: float = 1e-2, x0=None, gains=None):
    """Smallest s (period or total time) for which ``make(s)`` is regular along the reference
    (and, with ``x0``, from that start state, the same state for every s), by bisection to
    ``tol``; ``start`` is a first guess. Returns (s, condition met below s, None when regular
    down to ``floor``). The bisection finds one boundary: it assumes regular above it."""
    check = ((lambda ref, p: _regular_reference(ref, p, n_samples)) if x0 is None
             else _regular_from(np.asarray(x0, dtype=float), gains, n_samples))
    s_hi = float(start)
    ok, cond = check(make(s_hi), params)
    tries = 0
    while not ok:
        s_hi *= 2
        tries += 1
        if tries > 12:
            raise InvalidInputError("no regular time scale found up to 4096 times the given one")
        ok, cond = check(make(s_hi), params)
    s_lo = s_hi / 2
    ok_lo, cond_lo = check(make(s_lo), params)
    while ok_lo:
        s_hi, s_lo = s_lo, s_lo / 2
        if s_lo < floor:
            return s_hi, None
        ok_lo, cond_lo = check(make(s_lo), params)
    cond = cond_lo
    while s_hi - s_lo > tol:
        mid = 0.5 * (s_lo + s_hi)
        ok, c = check(make(mid), params)
        if ok:
            s_hi = mid
        else:
            s_lo, cond = mid, c
    return s_hi, cond


def certify(reference, *, params: QuadLoadParams | None = None, x0=None, gains=None,
            t_end: float | None = None, n_samples: int = 4001, search: bool = True,
            tol: float = 1e-3, limits=None, max_tilt: float | None = None,
            min_tension: float | None = None, rotors=None) -> Certificate:
    """Certify a reference (and the transient from ``x0``) before flight.

    Parameters
    ----------
    reference : Reference
    params : QuadLoadParams, optional
    x0 : array_like, (19,), optional
        The start: initial state of the transient (e.g.
        :func:`~hierlin.quadload.state.paper_initial_state`, eq. 18, the default start of
        every command; :func:`hierlin.studies.factories.initial_state`). Without it only
        "regular along the reference" is answered.
    gains : optional
        Gains of the controller (see :class:`~hierlin.control.linearizing.HierarchicalController`).
    t_end : float, optional
        Horizon in s (default: one period, or the total time plus 2 s; the transient: 3 periods
        or the total time plus 5 s).
    n_samples : int
        Samples over the horizon.
    search : bool
        Find the fastest regular period / total time along the reference and, with ``x0``,
        from this start.
    tol : float
        Bisection tolerance in s.
    limits : ActuatorLimits, optional
        The vehicle's thrust and moment limits (:class:`hierlin.sim.conditions.ActuatorLimits`).
    max_tilt : float, optional
        Largest tilt of the drone (angle of R e3 from vertical), degrees.
    min_tension : float, optional
        Smallest cable tension, N.
    rotors : (RotorLayout, RotorLimits), optional
        FLYABLE also needs every rotor's thrust A^-1 [f, M] within [t_min, t_max]
        (:mod:`hierlin.vehicles.rotors`); the first rotor to leave them is a violation.

    Returns
    -------
    Certificate
        ``regular`` (no singular condition met), and with any limit given ``flyable`` and the
        earliest limit left (``first_violation``), along the reference and the transient, on
        the samples (n_samples over each horizon).
    """
    check_limits(limits, max_tilt, min_tension, rotors)
    params = params or QuadLoadParams()
    T_ref = t_end if t_end is not None else _horizon(reference)
    t = np.linspace(0.0, T_ref, n_samples)
    checking = limits is not None or max_tilt is not None or min_tension is not None or rotors is not None
    lim = dict(limits=limits, max_tilt=max_tilt, min_tension=min_tension, rotors=rotors)
    ref_m, ref_fail = _reference_metrics(reference, params, t, **lim)
    violations = [("reference", *v) for v in (ref_m or {}).get("violations", ())]
    first = None
    if ref_m is None:
        first = ("reference", float(ref_fail[0]), ref_fail[1])
        ref_m = {"regular": False, "first_failure": (float(ref_fail[0]), ref_fail[1])}
    elif ref_m["first_failure"] is not None:
        first = ("reference", *ref_m["first_failure"])
    trans, T_tr, start = None, None, None
    if x0 is not None:
        x0 = np.array(x0, dtype=float)
        start = describe_start(x0, reference, params)
        T_tr = _transient_horizon(reference) if t_end is None else t_end
        tt = np.linspace(0.0, T_tr, n_samples)
        trans = _transient_metrics(reference, params, x0, gains, tt, **lim)
        violations += [("transient", *v) for v in trans["violations"]]
        if first is None and trans["first_failure"] is not None:
            first = ("transient", *trans["first_failure"])
    fastest = fastest_start = None
    if search:
        for attr, value, kind in (("with_period", "period", "period"),
                                  ("with_total_time", "total_time", "total_time")):
            if hasattr(reference, attr):
                make, guess = getattr(reference, attr), getattr(reference, value)
                s, cond = fastest_regular(make, guess, params, tol=tol)
                fastest = {"kind": kind, "value": s, "condition": cond}
                if start == "on the reference":  # the start moves with each period's reference
                    fastest_start = {**fastest, "start": "on each one's reference"}
                elif x0 is not None:
                    s, cond = fastest_regular(make, max(guess, fastest["value"]), params, tol=tol, x0=x0,
                                              gains=gains)
                    fastest_start = {"kind": kind, "value": s, "condition": cond, "start": start}
                break
    settings = {"reference": repr(reference), "t_end_reference": T_ref, "t_end_transient": T_tr,
                "start": start, "n_samples": n_samples,
                "params": params.as_dict(), "x0": None if x0 is None else np.asarray(x0).tolist(),
                "tol": tol, "limits": None if limits is None else repr(limits), "max_tilt_deg": max_tilt,
                "min_tension_N": min_tension, "rotors": None if rotors is None else repr(rotors)}
    first_violation = min(violations, key=lambda v: (v[1], v[0] != "reference")) if violations else None
    flyable = (first is None and first_violation is None) if checking else None
    exc = reference.excursion() if callable(getattr(reference, "excursion", None)) else None
    if exc is not None:
        exc = {k: v for k, v in exc.items() if k != "overshoot_m"} | {"overshoot_m": list(exc["overshoot_m"])}
    return Certificate(regular=first is None, first_failure=first, reference=ref_m,
                       transient=trans, fastest=fastest, settings=settings, flyable=flyable,
                       first_violation=first_violation, excursion=exc, fastest_from_start=fastest_start)
