"""A supervised law: a recovery controller flies the vehicle back into the capture region of a
hierarchical law, which then takes over (:func:`supervised_controller`).

Every hierarchical law (the paper's, the sampled-data one, the robust one) makes the closed
loop four linear Brunovsky chains, so from the chain state xi(t0) met at a control instant the
whole future transient under the primary law is ``exp((A_i + B_i F_i)(t - t0)) xi_i(t0)``,
mapped through flatness to the state and the input (:func:`hierlin.quadload.analytic.
analytic_solution` with ``t0``) — no simulation is needed to know whether handing over *now*
is safe. From a large cable swing that transient asks for inputs no vehicle has (from a
1.2 rad swing every hierarchical law leaves the regular set within 0.12 s), while a law that
does not linearize (the hover LQR with the flatness feed-forward) damps the swing.

The supervisor (:class:`SupervisedController`) flies

* ``recovery`` while the state is outside the primary's **capture region**, and
* ``primary`` once it is inside, with hysteresis, and back to ``recovery`` when the primary's
  monitors approach their margins.

**The capture test** (:meth:`SupervisedController.capture`), at a control instant t with the
measured state x:

1. necessary checks at the present state: the swing angle of the cable (p from -e3) at most
   ``capture_swing`` (or the reference's own largest swing, where larger), and N1 = x_Lz'' + g
   of the primary's law at least its floor (below) times g (its closed loop holds the cable at
   the tension m_L N1 / |p3|);
2. the closed form of the primary's chains from (t, x) over ``horizon`` s (``n_samples``
   samples), as the primary flies: for the robust law its conditional integration (a chain
   integrates from z = 0 where |h_i| is within its window and stops beyond twice it) and its
   own chain state (:meth:`~hierlin.control.robust.RobustController.chain_state`). Scored by
   :func:`hierlin.studies.certify.trajectory_metrics` (the function
   :func:`~hierlin.studies.certify.certify` and :func:`~hierlin.studies.tune.tune` score a
   transient with): regular (no singular condition met), within ``limits`` (thrust, moments)
   and ``max_tilt`` where given, and the six conditions of §3.3 and the tension away from
   their zeros by a floor — each as a fraction of its value at hover, where all are 1: R(3,3),
   N1 / g, -p3, -(p, R e3), f / (m g), sqrt(R11^2 + R21^2) = |cos pitch| and the tension /
   (m_L g). Each floor is ``margin``, or half of what the reference itself comes to over a
   period where that is lower (the saddle at T = 6.2 needs f = 0.28 m g somewhere;
   :attr:`SupervisedController.floors`).

The test runs at most every ``check_interval`` s, and not within ``dwell`` s of a switch to
recovery. **The hand-back** (primary -> recovery), at every instant the primary flies: the
primary refuses the state (:class:`~hierlin.errors.SingularStateError`) or returns a
non-finite input, or one of the seven normalized conditions at the present state — R(3,3),
N1 and f / (m g) from the primary's own monitors, p3 and (p, R e3) (the factors of beta1) from
the state, the tension from the input — falls below its exit floor, the floor times
``exit_margin`` / ``margin`` (default one half: the hysteresis).

At each handover the primary is **reset** (a stateful law, such as the robust law's
integrals and estimates, must not carry a state across the recovery phase), and so is the
recovery law at each hand-back. Where the capture test accepts the start and no hand-back
happens, the supervised law *is* the primary: the same inputs, the same monitors, the same
status.

**Monitors.** A loop watches a controller through a fixed list of monitors
(:meth:`monitor_specs`; :class:`~hierlin.sim.events.Watch`): the supervisor's are the
primary's and then the recovery law's (the hover LQR has none). The active law's values are
its own (:meth:`evaluate_fast`, :meth:`monitor_values`); an inactive law's monitors read a
constant, its values on the reference at t = 0 (positive, of their usual size): the Watch sees
no condition of a law that does not fly, so the primary's singular set does not end a run the
recovery law flies, and a switch is no sign change.

**What flew when.** :attr:`SupervisedController.modes` lists the switches (time, law, why),
:meth:`SupervisedController.mode_at` gives the law at given times (for a plot of a result),
:attr:`SupervisedController.state` the present mode and the primary's state.

State x in R^19 = [q (4, scalar first), Omega_B (3, body), x_L (3), v_L (3), p (3, unit),
omega (3, (p, omega) = 0)]; input u = [f, M1, M2, M3] (N, N m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from hierlin.control.baselines import SampledDataController
from hierlin.control.hierarchical import HierarchicalController
from hierlin.control.robust import RobustController, augmented_matrix
from hierlin.errors import InvalidInputError, SingularStateError
from hierlin.quadload.analytic import analytic_solution
from hierlin.quadload.flatness import reference_state
from hierlin.quadload.singularity import physical_conditions
from hierlin.quadload.state import validate_state
from hierlin._util import positive_number
from hierlin.control.protocols import FlightKernel, Sampling, declared_flight_kernel, declared_sampling
from hierlin.quadload.actuation import ActuatorLimits
from hierlin.quadload.envelope import trajectory_metrics

__all__ = ["SupervisedController", "ModeSwitch", "Capture", "supervised_controller", "PRIMARY", "RECOVERY"]

#: The name of each law in :attr:`SupervisedController.modes` and ``state["mode"]``.
PRIMARY, RECOVERY = "primary", "recovery"

#: The normalized conditions of the capture test and the hand-back, each 1 at hover.
CONDITIONS = ("R33", "N1/g", "-p3", "-(p,Re3)", "f/(m g)", "|cos pitch|", "tension/(m_L g)")


@dataclass(frozen=True)
class ModeSwitch:
    """One entry of :attr:`SupervisedController.modes`: from the control instant ``t`` (s) the
    law ``mode`` (:data:`PRIMARY` or :data:`RECOVERY`) flies, for the reason ``why``."""

    t: float
    mode: str
    why: str


@dataclass(frozen=True)
class Capture:
    """The outcome of :meth:`SupervisedController.capture`: ``accepted``, and ``why`` (the
    first test that failed, or what was checked), ``metrics`` (the closed form's
    :func:`~hierlin.studies.certify.trajectory_metrics` with ``margins``, the smallest of each
    normalized condition over the horizon; None where the closed form was not reached)."""

    accepted: bool
    why: str
    metrics: dict | None = None


@dataclass(frozen=True)
class _Diagnostics:
    """What :meth:`SupervisedController.evaluate_fast` returns: the active law's diagnostics
    (``inner``; None for a law without monitors) and which law it is."""

    t: float
    u: object
    mode: str
    inner: object


def _base_law(primary):
    """The HierarchicalController whose chains a primary law closes (its closed form)."""
    if isinstance(primary, HierarchicalController):
        return primary
    if isinstance(primary, (SampledDataController, RobustController)) and isinstance(
            primary.controller, HierarchicalController):
        return primary.controller
    raise InvalidInputError(
        f"primary must be a hierarchical law (HierarchicalController, SampledDataController or RobustController: "
        f"the capture test predicts its closed loop in closed form); got {type(primary).__name__}")


def _specs(law) -> tuple:
    return tuple(law.monitor_specs()) if hasattr(law, "monitor_specs") and hasattr(law, "evaluate_fast") else ()


class SupervisedController:
    """The supervised law (module docstring): ``recovery`` outside the capture region of
    ``primary``, ``primary`` inside. A stateful sampled-data controller: a loop calls
    :meth:`reset` before a run and then :meth:`control_unchecked` (or ``__call__``) once per
    control instant in increasing time. Build it with :func:`supervised_controller`.

    Parameters
    ----------
    primary : HierarchicalController, SampledDataController or RobustController
    recovery : Controller
        Any controller of the same reference (e.g. ``HoverLQR(..., feedforward=True)``).
    limits : ActuatorLimits or None
    max_tilt : float or None
        Degrees.
    margin, exit_margin : float
        Fractions of the hover values (capture, hand-back).
    capture_swing : float
        rad.
    horizon : float
        s.
    n_samples : int
    check_interval, dwell : float
        s.

    Attributes
    ----------
    primary, recovery : Controller
    reference : Reference
        The primary's.
    model : QuadLoad
        The primary's.
    rate : float or None
        The primary's control rate (Hz), where it has one.
    """

    #: It keeps a state (the law flying, its switches, a stateful primary) whatever the primary
    #: (:func:`hierlin.control.protocols.declares_state`).
    stateful = True

    def __init__(self, primary, recovery, *, limits, max_tilt, margin, exit_margin, capture_swing, horizon,
                 n_samples, check_interval, dwell):
        self._metrics = trajectory_metrics
        self.primary, self.recovery = primary, recovery
        self._base = _base_law(primary)
        self.model = self._base.model
        self.reference = primary.reference
        self.rate = getattr(primary, "rate", None)
        self.limits, self.max_tilt = limits, None if max_tilt is None else float(max_tilt)
        self.margin, self.exit_margin = float(margin), float(exit_margin)
        self.capture_swing, self.horizon = float(capture_swing), float(horizon)
        self.n_samples, self.check_interval, self.dwell = int(n_samples), float(check_interval), float(dwell)
        P = self.model.params
        self._hover_tension = P.m_L * P.g
        self._tau = np.linspace(0.0, self.horizon, self.n_samples)
        # the robust law integrates from a reset on the chains within its window, and stops
        # beyond twice it: the closed form switches between the augmented chain, (z, xi) from
        # (0, xi), and the base one as the law does
        d = getattr(primary, "design", None)
        self._aug = ((tuple(augmented_matrix(K) for K in d.gains), np.asarray(d.integral_window, dtype=float))
                     if isinstance(primary, RobustController) and d.integral else None)
        self._specs_p, self._specs_r = _specs(primary), _specs(recovery)
        names = [s.name for s in self._specs_p]
        self._i_N1 = names.index("N1") if "N1" in names else None
        self._i_f = names.index("thrust") if "thrust" in names else None
        self.reset()
        # each condition's floor: the margin, or half of what the reference itself comes to
        # over a period (a fast reference needs less thrust than margin m g somewhere)
        x_ref = reference_state(self.reference, 0.0, P)
        self._floor = self._reference_floors(x_ref)
        self._exit_floor = {k: v * self.exit_margin / self.margin for k, v in self._floor.items()}
        # an inactive law's monitors: its values on the reference at t = 0 (positive, usual size)
        self._idle_p = self._values(primary, self._specs_p, 0.0, x_ref)
        self._idle_r = self._values(recovery, self._specs_r, 0.0, x_ref)
        on_ref = self.capture(0.0, x_ref)
        if not on_ref.accepted:  # else the primary would never fly: say so now, not by a silent recovery
            raise InvalidInputError(f"the capture test refuses the reference's own state at t = 0 ({on_ref.why}): "
                                    "the primary would never take over; widen limits / max_tilt, lower margin, or "
                                    "fly a gentler reference")
        self.reset()

    def _reference_floors(self, x_ref) -> dict:
        """min(margin, half the reference's own minimum) per condition, along the reference over
        a period (its total time, or the horizon); refuses a reference that is not regular."""
        span = getattr(self.reference, "period", None) or getattr(self.reference, "total_time", None) or self.horizon
        tt = np.linspace(0.0, max(float(span), self.horizon), max(self.n_samples, 401))
        try:
            with np.errstate(all="ignore"):
                a = analytic_solution(self._base, x_ref, tt)   # from the reference state: the reference
        except SingularStateError as exc:
            raise InvalidInputError(f"the reference is singular at t = {exc.t:.4g} s ({exc.which}): no law can "
                                    "take it over") from None
        norm = self._conditions_along(a)
        low = {k: float(np.min(v)) for k, v in norm.items()}
        bad = [k for k, v in low.items() if not v > 0]
        if bad:
            raise InvalidInputError(f"the reference itself meets {bad[0]} = {low[bad[0]]:.3g} <= 0: no law can take it over")
        swing = np.arccos(np.clip(-a.x[:, 15], -1.0, 1.0))
        self._swing_limit = max(self.capture_swing, float(swing.max()))
        return {k: min(self.margin, 0.5 * v) for k, v in low.items()}

    def _conditions_along(self, a) -> dict:
        """The normalized conditions along a closed form (arrays)."""
        P = self.model.params
        with np.errstate(all="ignore"):
            conds = physical_conditions(a.x, a.flat.N1, P)
            # the thrust the flatness map gives (the input), not the state's estimate of it
            conds["thrust"] = a.u[:, 0] / (P.m_total * P.g)
            return self._normalized(conds, a.flat.tension)

    @staticmethod
    def _values(law, specs, t, x):
        if not specs:
            return []
        return list(law.monitor_values(t, x, law.evaluate_fast(t, x)))

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the run: both laws reset, no mode yet (the first instant decides), an empty
        log (called by every loop before a run)."""
        for law in (self.primary, self.recovery):
            if hasattr(law, "reset"):
                law.reset()
        self._mode = None
        self._since = None
        self._last_check = -math.inf
        self._log = []
        self._checks = 0
        self._last = None  # the last capture test's outcome
        self._t_prev = None

    _FIELDS = ("_mode", "_since", "_last_check", "_log", "_checks", "_last", "_t_prev")

    def snapshot(self) -> dict:
        """Its whole state (the law flying, its switches, the capture tests, its laws' own
        snapshots where they declare them), for :meth:`restore`: a batch
        (:func:`hierlin.simulate_batch`) leaves the law as it found it."""
        take = lambda law: law.snapshot() if callable(getattr(law, "snapshot", None)) else None  # noqa: E731
        own = {k: (list(v) if k == "_log" else v) for k, v in ((k, getattr(self, k)) for k in self._FIELDS)}
        return {"own": own, "primary": take(self.primary), "recovery": take(self.recovery)}

    def restore(self, snapshot: dict) -> None:
        """Put back a :meth:`snapshot` of this law."""
        if not isinstance(snapshot, dict) or set(snapshot) != {"own", "primary", "recovery"} \
                or not isinstance(snapshot["own"], dict) or set(snapshot["own"]) != set(self._FIELDS):
            raise InvalidInputError("snapshot must be a SupervisedController.snapshot() of this law; got "
                                    f"{type(snapshot).__name__}")
        for law, key in ((self.primary, "primary"), (self.recovery, "recovery")):
            if snapshot[key] is not None:
                law.restore(snapshot[key])
        for k, v in snapshot["own"].items():
            setattr(self, k, list(v) if k == "_log" else v)

    @property
    def sampling(self) -> Sampling | None:
        """Its sampling (:class:`~hierlin.control.protocols.Sampling`): the primary's rate, delay
        and limits (None where the primary is a continuous-time law); stateful (the law flying,
        its switches, a stateful primary)."""
        if self.rate is None:
            return None
        primary = declared_sampling(self.primary)
        return Sampling(rate=self.rate, delay_periods=primary.delay_periods if primary else 0,
                        limits=primary.limits if primary else None, stateful=True,
                        rebuild="the primary law for rate=")

    def flight_kernel(self) -> FlightKernel | None:
        """Its :class:`~hierlin.control.protocols.FlightKernel` for the flights of a batch: where
        the capture test accepts the start (``admits``), the primary flies from t = 0, and the C
        loop flies the primary's C with the hand-back test after each step (``hand_back``, the
        exit floors): a flight in which no condition comes near its floor is the primary's, as
        the supervised law flies it (the same inputs, the same monitors); any other flight is
        flown from its start by the Python loop with this law. A compiled robust primary (the
        default) whose monitors give N1 and the thrust, and a recovery law without monitors;
        None otherwise (the Python loop flies every flight). Single flights stay in the Python
        loop (``batch_only``: the law's modes after a run are the Python loop's)."""
        fk = declared_flight_kernel(self.primary)
        if (fk is None or fk.law is not self.primary or not isinstance(self.primary, RobustController)
                or self._i_N1 is None or self._i_f is None or self._specs_r or fk.model_params is None):
            return None
        return replace(fk, hand_back=tuple(float(self._exit_floor[k]) for k in CONDITIONS), admits=self._admits,
                       batch_only=True)

    def _admits(self, plant, x0, sampling) -> bool:
        """Whether the C loop may fly a flight from x0 (:meth:`flight_kernel`): no measurement
        noise (the first measurement is x0 itself), and the capture test accepts x0 at t = 0,
        as the law's first instant decides (the law is reset before and after)."""
        if sampling.noise is not None:
            return False
        self.reset()
        try:
            return bool(self.capture(0.0, np.array(x0, dtype=float)).accepted)
        finally:
            self.reset()

    @property
    def floors(self) -> dict:
        """{condition: (capture floor, exit floor)} of :data:`CONDITIONS` (fractions of the
        hover values)."""
        return {k: (self._floor[k], self._exit_floor[k]) for k in CONDITIONS}

    @property
    def modes(self) -> tuple:
        """The switches of this run, (:class:`ModeSwitch`, ...): the first entry is the start."""
        return tuple(self._log)

    def mode_at(self, t) -> np.ndarray:
        """The law that flew at times ``t`` (s; array_like), by the switches of this run:
        an array of :data:`PRIMARY` / :data:`RECOVERY` (before the first instant: "")."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.full(t.shape, "", dtype=object)
        for s in self._log:
            out[t >= s.t - 1e-12] = s.mode
        return out

    @property
    def state(self) -> dict:
        """``mode`` (the law flying, or None before the first instant), ``since`` (s),
        ``switches`` (count), ``capture_checks`` (closed-form tests made), ``last_capture``
        (the last :class:`Capture`), ``t`` (the last instant) and, where the primary has one,
        ``primary`` (its state)."""
        out = {"mode": self._mode, "since": self._since, "switches": max(0, len(self._log) - 1),
               "capture_checks": self._checks, "last_capture": self._last, "t": self._t_prev}
        if hasattr(self.primary, "state"):
            out["primary"] = self.primary.state
        return out

    # ------------------------------------------------------------------ the tests
    def _normalized(self, conds: dict, tension) -> dict:
        """The seven conditions of :data:`CONDITIONS`, each 1 at hover (arrays or floats)."""
        g = self.model.params.g
        return {"R33": conds["R33"], "N1/g": conds["N1"] / g, "-p3": -conds["p3"], "-(p,Re3)": -conds["pRe3"],
                "f/(m g)": conds["thrust"], "|cos pitch|": conds["yaw"],
                "tension/(m_L g)": np.asarray(tension, dtype=float) / self._hover_tension}

    def capture(self, t, x) -> Capture:
        """The capture test at the instant ``t`` from the state ``x`` (module docstring): may the
        primary take over now?

        Parameters
        ----------
        t : float
            s.
        x : numpy.ndarray, shape (19,)

        Returns
        -------
        Capture
        """
        t = float(t)
        # on the manifold: a loop lets the state drift up to its norm_tol (1e-6), the paper law's
        # closed form (diagnostics) checks it to 1e-9
        x = self.model.project(np.asarray(x, dtype=float))
        swing = math.acos(min(1.0, max(-1.0, -float(x[15]))))
        if swing > self._swing_limit:
            return Capture(False, f"swing {swing:.3f} rad > {self._swing_limit:.4g} rad (capture_swing, or the "
                                  "reference's own largest swing)")
        try:
            N1 = float(self._base.monitor_values(t, x, self._base.evaluate_fast(t, x))[3])
        except SingularStateError as exc:
            return Capture(False, f"the primary refuses the state: {exc}")
        g = self.model.params.g
        if not N1 >= self._floor["N1/g"] * g:
            return Capture(False, f"N1 / g = {N1 / g:.3g} < its floor {self._floor['N1/g']:.3g} now (the primary would "
                                  "slacken the cable: its tension is m_L N1 / |p3|)")
        self._checks += 1
        tt = t + self._tau
        try:
            with np.errstate(all="ignore"):
                aug, win = (None, None) if self._aug is None else self._aug
                xi0 = self.primary.chain_state(t, x) if isinstance(self.primary, RobustController) else None
                a = analytic_solution(self._base, x, tt, t0=t, augmented=aug, integral_window=win, xi0=xi0)
        except SingularStateError as exc:
            return Capture(False, f"the primary's closed form is singular at t = {exc.t:.4g} s ({exc.which})")
        lim = dict(limits=self.limits, max_tilt=self.max_tilt)
        with np.errstate(all="ignore"):
            m = self._metrics(tt, a.x, a.u, a.flat.tension, a.flat.N1, self.model.params, **lim)
        norm = self._conditions_along(a)
        m["margins"] = {k: float(np.nanmin(v)) if np.all(np.isfinite(v)) else -math.inf for k, v in norm.items()}
        if m["first_failure"] is not None:
            tf, cond = m["first_failure"]
            return Capture(False, f"the primary's closed form meets {cond} at t = {tf:.4g} s", m)
        low = [(k, v) for k, v in m["margins"].items() if not v >= self._floor[k]]
        if low:
            k, v = min(low, key=lambda kv: kv[1] / self._floor[kv[0]])
            return Capture(False, f"the primary's closed form takes {k} to {v:.3g} < its floor {self._floor[k]:.3g}", m)
        if m["violations"]:
            tv, quantity, value, limit = m["violations"][0]
            return Capture(False, f"the primary's closed form leaves a limit at t = {tv:.4g} s: {quantity} "
                                  f"{value:.4g} (limit {limit:.4g})", m)
        return Capture(True, f"the primary's closed form over {self.horizon:g} s stays within the limits and "
                             f"the margins (swing {swing:.3f} rad)", m)

    def _hand_back(self, t, x, u) -> str | None:
        """Why the primary must hand back at (t, x) with its input u, or None: a normalized
        condition below ``exit_margin`` (the primary's monitors N1, f / (m g), R(3,3); the
        state's p3, (p, R e3); the tension with u)."""
        P = self.model.params
        mon = None
        if self._specs_p and (self._i_N1 is not None):
            mon = self.primary.monitor_values(t, x, self.primary.evaluate_fast(t, x))
            N1 = float(mon[self._i_N1])
        else:
            d = self._base.evaluate_fast(t, x)
            N1 = float(self._base.monitor_values(t, x, d)[3])
        with np.errstate(all="ignore"):
            conds = physical_conditions(x, N1, P)
            conds["thrust"] = (float(mon[self._i_f]) if mon is not None and self._i_f is not None
                               else float(u[0]) / (P.m_total * P.g))
            norm = self._normalized(conds, self.model.tension_unchecked(x, np.asarray(u, dtype=float)))
        low = [(k, float(v)) for k, v in norm.items() if not float(v) >= self._exit_floor[k]]
        if not low:
            return None
        k, v = min(low, key=lambda kv: kv[1] / self._exit_floor[kv[0]])
        return f"{k} = {v:.3g} < its exit floor {self._exit_floor[k]:.3g} (exit_margin = {self.exit_margin:g})"

    # ------------------------------------------------------------------ the law
    def _switch(self, t, mode, why):
        law = self.primary if mode == PRIMARY else self.recovery
        if hasattr(law, "reset"):
            law.reset()  # a stateful law does not carry its state across the other's flight
        if mode == RECOVERY:
            self._last_check = t  # the next capture test waits check_interval (and dwell)
        self._mode, self._since = mode, t
        self._log.append(ModeSwitch(t, mode, why))

    def control_unchecked(self, t, x):
        """u at the control instant t from the measured state x (no validation): decide the
        law (the capture test in recovery, the hand-back in primary), then its input."""
        t = float(t)
        x = np.asarray(x, dtype=float)
        if self._t_prev is not None and not t > self._t_prev:
            raise InvalidInputError(f"the supervised law is called at increasing control instants; got t = {t!r} after "
                                    f"t = {self._t_prev!r} (call reset() before a new run)")
        self._t_prev = t
        if self._mode is None:
            c = self._last = self.capture(t, x)
            self._switch(t, PRIMARY if c.accepted else RECOVERY, ("start: " + c.why))
            if c.accepted:
                self._last_check = t
        elif self._mode == RECOVERY and t - self._since >= self.dwell - 1e-12 \
                and t - self._last_check >= self.check_interval - 1e-12:
            self._last_check = t
            c = self._last = self.capture(t, x)
            if c.accepted:
                self._switch(t, PRIMARY, c.why)
        if self._mode == PRIMARY:
            why = None
            try:
                u = np.asarray(self.primary.control_unchecked(t, x), dtype=float)
                if not np.all(np.isfinite(u)):
                    why = "the primary's input became non-finite"
                else:
                    why = self._hand_back(t, x, u)
            except SingularStateError as exc:
                why = f"the primary refused the state: {exc}"
            if why is None:
                return u
            self._switch(t, RECOVERY, why)
        return self.recovery.control_unchecked(t, x)

    def __call__(self, t, x):
        """u at the control instant t (validated state); see :meth:`control_unchecked`."""
        return self.control_unchecked(float(t), validate_state(x))

    # ------------------------------------------------------------------ monitors
    def monitor_specs(self) -> tuple:
        """The primary's monitors, then the recovery law's (module docstring)."""
        return self._specs_p + self._specs_r

    def evaluate_fast(self, t, x):
        """The active law's diagnostics at (t, x), without advancing any state (for
        :meth:`monitor_values`)."""
        law, specs = ((self.primary, self._specs_p) if self._mode == PRIMARY else (self.recovery, self._specs_r))
        inner = law.evaluate_fast(t, x) if specs else None
        return _Diagnostics(t=float(t), u=None if inner is None else inner.u, mode=self._mode, inner=inner)

    def monitor_values(self, t, x, d) -> list:
        """The active law's monitors at (t, x) from :meth:`evaluate_fast`'s d; the inactive
        law's read their values on the reference at t = 0."""
        if d.mode == PRIMARY:
            own = self.primary.monitor_values(t, x, d.inner) if self._specs_p else []
            return list(own) + list(self._idle_r)
        own = self.recovery.monitor_values(t, x, d.inner) if self._specs_r else []
        return list(self._idle_p) + list(own)

    def __repr__(self):
        return (f"SupervisedController(primary={type(self.primary).__name__}, recovery={type(self.recovery).__name__}, "
                f"margin={self.margin:g}, capture_swing={self.capture_swing:g}, horizon={self.horizon:g})")


def supervised_controller(primary, recovery, *, limits=None, max_tilt: float | None = None, margin: float = 0.2,
                          exit_margin: float | None = None, capture_swing: float = 1.0, horizon: float = 4.0,
                          n_samples: int = 201, check_interval: float = 0.05, dwell: float = 0.1
                          ) -> SupervisedController:
    """A hierarchical law that takes over from a recovery law once its closed form says it can
    (module docstring).

    Parameters
    ----------
    primary : HierarchicalController, SampledDataController or RobustController
        The law flown inside its capture region (e.g. ``hl.robust_controller(model, ref,
        rate=200.0)``); its chains' closed form is the capture test.
    recovery : Controller
        The law flown outside it (e.g. ``hl.HoverLQR(model, ref, feedforward=True)``), for the
        same reference.
    limits : ActuatorLimits, optional
        The vehicle's thrust and moments, which the primary's predicted transient must stay
        within (default none: only regularity and the margins). With the loop's limits
        (``fly(..., limits=)``) the primary takes over only where it will not saturate.
    max_tilt : float, optional
        The largest tilt of the predicted transient, degrees in (0, 180] (default none).
    margin : float
        In (0, 1): the predicted R(3,3), N1 / g, -p3, -(p, R e3), f / (m g), |cos pitch| and
        tension / (m_L g) (each 1 at hover) must stay at least this, or at least half of what
        the reference itself comes to where that is lower (default 0.2).
    exit_margin : float, optional
        In (0, margin): the primary hands back when one of them falls below its floor times
        exit_margin / margin at the present state (default margin / 2).
    capture_swing : float
        The largest swing angle of the cable (p from -e3), rad in (0, pi/2), at which the closed
        form is tried (default 1.0; or the reference's own largest swing, where larger; the
        closed form is the test, this only spares it where it is hopeless).
    horizon : float
        The closed form's horizon in s (default 4).
    n_samples : int
        Its samples (default 201, >= 10).
    check_interval : float
        s between two capture tests while recovering (default 0.05; each costs a closed form).
    dwell : float
        s after a hand-back before the next capture test (default 0.1; >= 0).

    Returns
    -------
    SupervisedController

    Examples
    --------
    >>> import hierlin as hl
    >>> model, ref = hl.QuadLoad(), hl.Saddle(7.0)
    >>> law = hl.supervised_controller(hl.robust_controller(model, ref, rate=200.0),
    ...                                hl.HoverLQR(model, ref, feedforward=True))
    >>> law.rate
    200.0
    """
    _base_law(primary)
    if isinstance(recovery, SupervisedController) or isinstance(primary, SupervisedController):
        raise InvalidInputError("primary and recovery must be plain laws, not SupervisedControllers")
    if not callable(getattr(recovery, "control_unchecked", None)) or not hasattr(recovery, "reference"):
        raise InvalidInputError(f"recovery must be a controller (control_unchecked, reference); got "
                                f"{type(recovery).__name__}")
    if recovery.reference is not primary.reference and repr(recovery.reference) != repr(primary.reference):
        raise InvalidInputError(f"recovery must track the primary's reference {primary.reference!r}; got "
                                f"{recovery.reference!r}")
    rec_model = getattr(recovery, "model", None)
    if rec_model is not None and getattr(rec_model, "params", None) != _base_law(primary).model.params:
        raise InvalidInputError(f"recovery must be built for the primary's model {_base_law(primary).model.params!r}; "
                                f"got {getattr(rec_model, 'params', rec_model)!r}")
    if limits is not None and not isinstance(limits, ActuatorLimits):
        raise InvalidInputError(f"limits must be an ActuatorLimits (the vehicle's, for the capture test) or None; "
                                f"got {limits!r}")
    if max_tilt is not None and (isinstance(max_tilt, bool) or not isinstance(max_tilt, (int, float))
                                 or not 0 < max_tilt <= 180):
        raise InvalidInputError(f"max_tilt must be a number of degrees in (0, 180] or None; got max_tilt = {max_tilt!r}")
    for name, v in (("margin", margin),):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < 1:
            raise InvalidInputError(f"{name} must be in (0, 1) (a fraction of the hover values); got {name} = {v!r}")
    if exit_margin is None:
        exit_margin = margin / 2
    if isinstance(exit_margin, bool) or not isinstance(exit_margin, (int, float)) or not 0 < exit_margin < margin:
        raise InvalidInputError(f"exit_margin must be in (0, margin = {margin:g}) (the hysteresis); got "
                                f"exit_margin = {exit_margin!r}")
    if isinstance(capture_swing, bool) or not isinstance(capture_swing, (int, float)) \
            or not 0 < capture_swing < math.pi / 2:
        raise InvalidInputError(f"capture_swing must be an angle in rad in (0, pi/2); got capture_swing = {capture_swing!r}")
    horizon = positive_number("horizon", horizon)
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 10:
        raise InvalidInputError(f"n_samples must be an integer >= 10; got n_samples = {n_samples!r}")
    check_interval = positive_number("check_interval", check_interval)
    if isinstance(dwell, bool) or not isinstance(dwell, (int, float)) or not (math.isfinite(dwell) and dwell >= 0):
        raise InvalidInputError(f"dwell must be a nonnegative number of s; got dwell = {dwell!r}")
    return SupervisedController(primary, recovery, limits=limits, max_tilt=max_tilt, margin=margin,
                                exit_margin=exit_margin, capture_swing=capture_swing, horizon=horizon,
                                n_samples=int(n_samples), check_interval=check_interval, dwell=dwell)
