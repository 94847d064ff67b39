"""Sample-and-hold flight of the hybrid plant :class:`~hierlin.quadload.slack.SlackCableQuadLoad`
through its transitions: :func:`simulate_slack`.

The loop is the sample-and-hold loop of :mod:`hierlin.sim.sampled` (the input computed at each
control instant and held over the period, the plant integrated by classical RK4 substeps of at
most ``max_substep``, the last period cut at ``t_end``) with two modes and located events:

* taut: the controller's law on the taut 19-state, eqs. (1)-(7). Where the law's input would not
  pull the cable (tension <= 0, as asked or as limited) the :class:`SlackFallback` flies that
  period instead. The mode is decided by the input applied (the law's or the fallback's, after the
  limits): at a control instant where its tension is below ``-TENSION_RTOL m_L g`` (rounding of
  zero: at T = 0 the taut and the free motions coincide, and the cable stays taut) the cable goes
  slack there; inside a substep, a tension that reaches zero is located by Brent's method on the
  substep re-stepped from its start (RK4 over [t_j, t_j + s], s the unknown).
* slack: the :class:`SlackFallback` (the controller is not called: it has no taut state to
  read); the distance reaching l while separating is located the same way, the
  re-tautening impulse applied (:meth:`SlackCableQuadLoad.snap`) and, where the cable then
  holds (e = 0 and a tension not below the band with the held input), the taut coordinates resume; the
  law takes over again at the next control instant (recapture).

The held loop's conditions apply with their meaning (delay, actuator limits, seeded measurement
noise, disturbance forces, aero; validated by :class:`~hierlin.sim.conditions.SampleAndHold`):
the controller and the fallback read the delayed, noisy measurement, the limits bound both, the
forces act in both modes. Every transition is recorded
(:class:`~hierlin.quadload.slack.Transition`); a run without slack takes exactly the steps of
:func:`hierlin.sim.sampled.run_sampled` (Python hold) under the same conditions, so its numbers
are QuadLoad's. Over the periods the law flies taut, the held loops' shared
:class:`~hierlin.sim.events.Watch` watches its monitors (but :data:`FREE_FALL_MONITORS`, the
slack boundary's). A run that leaves the reference (``max_error``) or tumbles (``max_rate``) ends
with ``Status.DIVERGED``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq

from hierlin.errors import HierlinError, InvalidInputError, SimulationError
from hierlin.quadload.slack import (FREE_OMEGA_B, FREE_QUAT, FREE_V_B, FREE_V_L, FREE_X_B, FREE_X_L, SlackCableQuadLoad,
                                    Transition)
from hierlin.quadload.state import CABLE, OMEGA, OMEGA_B, QUAT, X_L, quat_to_rot
from hierlin.references.base import FLAT_POSITION
from hierlin.sim.conditions import (ActuatorLimits, Disturbance, MeasurementNoise, SampleAndHold, check_held_work,
                                    positive_number)
from hierlin.sim.plant_hold import compiled_hold
from hierlin.sim.events import Stop
from hierlin.sim.sampled import (forces_at, held_control, held_inputs, held_noise_std, held_rhs, held_watch,
                                 hold_interval, total_forces, watched_values)
from hierlin.status import Status
from hierlin._util import progress_bar

__all__ = ["SlackFallback", "SlackResult", "simulate_slack", "MAX_ERROR", "MAX_RATE", "TENSION_RTOL"]

#: Events located to this fraction of a substep (Brent's method's xtol, relative).
EVENT_XTOL = 1e-12
#: The taut cable goes slack only where its tension with the input applied is below
#: ``-TENSION_RTOL * m_L * g`` (about -1e-9 N on Table 2's vehicle): a tension between that and 0 is
#: rounding of T = 0, where the taut and the free motions coincide (both bodies falling at g with a
#: level drone and no thrust), and the cable stays taut with T = 0 instead of switching mode at every
#: substep.
TENSION_RTOL = 1e-9


def _vee(S):
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


@dataclass(frozen=True)
class SlackFallback:
    """What flies the drone while the cable is slack: hold the drone above the load.

    A PD law on the drone's position with an attitude PD (Lee, Leok and McClamroch's attitude
    error on SO(3), without feed-forward): the target is the point at cable length above the
    load horizontally (``x_B* = (x_L, y_L)``, velocity ``(v_Lx, v_Ly)``: the cable snaps taut
    vertical, the least swing) and, vertically, the reference's load altitude plus l
    (``z_B* = z_d + l``, ``z_B*' = z_d'``)::

        a* = -k_p (x_B - x_B*) - k_d (v_B - v_B*) + (0, 0, z_d'')
        a*_z >= -descent * g,  |a*_xy| <= tilt_acc * g          (the clipping)
        F = m_B (a* + g e3),  b3 = F / |F|,  R_c = [b1, b3 x b1, b3] with the reference yaw
        f = max((F, R e3), 0),  M = -k_R e_R - k_W Omega + Omega x J Omega

    so the thrust stays positive and the drone never asks for more downward acceleration than
    ``descent * g``: the ballistic load falls faster and the cable re-tautens.

    Parameters
    ----------
    k_p, k_d : float
        Position gains in 1/s^2 and 1/s (default 9 and 6: a double pole at 3 rad/s).
    k_R, k_W : float
        Attitude gains as natural frequency^2 and 2 zeta omega_n in 1/s^2 and 1/s, multiplied by
        J_B (default 625 and 45: 25 rad/s, damping 0.9).
    descent : float
        Largest downward acceleration asked for, as a fraction of g, in [0, 1) (default 0.5).
    tilt_acc : float
        Largest horizontal acceleration asked for, as a fraction of g (default 1).
    """

    k_p: float = 9.0
    k_d: float = 6.0
    k_R: float = 625.0
    k_W: float = 45.0
    descent: float = 0.5
    tilt_acc: float = 1.0

    def __post_init__(self):
        for name in ("k_p", "k_d", "k_R", "k_W", "tilt_acc"):
            positive_number(name, getattr(self, name))
        d = self.descent
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not 0 <= d < 1:
            raise InvalidInputError(f"descent must be a fraction of g in [0, 1) (the thrust stays positive); "
                                    f"got descent={d!r}")

    def control(self, t: float, y: np.ndarray, plant: SlackCableQuadLoad, reference) -> np.ndarray:
        """u = [f, M1, M2, M3] at a free state y = [q, Omega_B, x_B, v_B, x_L, v_L].

        Parameters
        ----------
        t : float
            Time in s (the reference's).
        y : numpy.ndarray, shape (19,)
            The free state.
        plant : SlackCableQuadLoad
        reference : Reference
            The run's reference (the controller's): z_d, its derivatives and psi_d.
        """
        P = plant.params
        jet = reference.derivatives(float(t), 2)
        q, W = y[FREE_QUAT], y[FREE_OMEGA_B]
        xB, vB, xL, vL = y[FREE_X_B], y[FREE_V_B], y[FREE_X_L], y[FREE_V_L]
        target = np.array([xL[0], xL[1], jet[0, 2] + P.l])
        target_v = np.array([vL[0], vL[1], jet[1, 2]])
        a = -self.k_p * (xB - target) - self.k_d * (vB - target_v)
        a[2] += jet[2, 2]
        a[2] = max(a[2], -self.descent * P.g)
        h = math.hypot(a[0], a[1])
        lim = self.tilt_acc * P.g
        if h > lim:
            a[0:2] *= lim / h  # the horizontal (x, y) acceleration
        F = P.m_B * (a + np.array([0.0, 0.0, P.g]))
        R = np.array(quat_to_rot(*q))
        b3 = F / np.linalg.norm(F)
        psi = float(jet[0, 3])
        b1 = np.array([math.cos(psi), math.sin(psi), 0.0])
        b2 = np.cross(b3, b1)
        b2 /= np.linalg.norm(b2)
        Rc = np.column_stack([np.cross(b2, b3), b2, b3])
        e_R = 0.5 * _vee(Rc.T @ R - R.T @ Rc)
        J = P.J
        M = -self.k_R * (J @ e_R) - self.k_W * (J @ W) + np.cross(W, J @ W)
        f = max(float(F @ R[:, 2]), 0.0)
        return np.array([f, M[0], M[1], M[2]])


@dataclass(frozen=True)
class SlackResult:
    """A run of :func:`simulate_slack`.

    Attributes
    ----------
    t : numpy.ndarray, (K,)
        The control instants (and t_end or the stop), s.
    x : numpy.ndarray, (K, 19)
        The taut coordinates [q, Omega_B, x_L, v_L, p, omega] at each sample (while slack: p the
        unit direction drone -> load and omega its rate, :meth:`SlackCableQuadLoad.to_taut`).
    y : numpy.ndarray, (K, 19)
        The free state [q, Omega_B, x_B, v_B, x_L, v_L] at each sample (both modes).
    u : numpy.ndarray, (K, 4)
        The input applied from each instant on (the last repeated at the final sample).
    taut : numpy.ndarray of bool, (K,)
        The mode at each sample.
    fallback : numpy.ndarray of bool, (K,)
        Whether the input from this instant on came from the fallback (slack, or taut where the
        law refused the load in free fall) instead of the controller.
    transitions : tuple of Transition
        Every change of mode, in time order.
    status : Status
    message : str
    t_stop : float
    settings : dict
        control_rate_hz, max_substep, substep, restitution, fallback, integrator, delay (s, as
        applied), limits, noise, disturbance, aero (their reprs or None), max_error, max_rate.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    u: np.ndarray
    taut: np.ndarray
    fallback: np.ndarray
    transitions: tuple
    status: Status
    message: str
    t_stop: float
    settings: dict = field(default_factory=dict)

    @property
    def success(self) -> bool:
        """True when the run completed."""
        return self.status is Status.COMPLETED

    def load_error(self, reference) -> np.ndarray:
        """|x_L - (x_d, y_d, z_d)| at each sample in m, shape (K,)."""
        jet = reference.derivatives(self.t, 0)[:, 0, :]
        return np.linalg.norm(self.x[:, X_L] - jet[:, FLAT_POSITION], axis=1)

    def slack_time(self) -> float:
        """Total time spent slack in s, from the transitions (from the start when it starts
        slack, to t_stop when it ends slack)."""
        total, since = 0.0, (float(self.t[0]) if len(self.t) and not self.taut[0] else None)
        for tr in self.transitions:
            if tr.kind == "slack":
                since = tr.t
            elif tr.kind == "taut" and since is not None:
                total += tr.t - since
                since = None
        if since is not None:
            total += self.t_stop - since
        return total

    def plot(self, reference=None):
        """A figure of the run (matplotlib, Agg; nothing shown): the load's and the drone's
        altitude with z_d, the distance between them against l, the thrust and, with a
        reference, the load's tracking error; the periods flown by the fallback shaded and
        each snap marked.

        Parameters
        ----------
        reference : Reference, optional
            The reference the run tracked (for z_d and the error).

        Returns
        -------
        matplotlib.figure.Figure
        """
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        n = 4 if reference is not None else 3
        fig, axes = plt.subplots(n, 1, sharex=True, figsize=(8, 2.2 * n), layout="constrained")
        t = self.t
        ax = axes[0]
        ax.plot(t, self.y[:, 15], label="load z_L")
        ax.plot(t, self.y[:, 9], label="drone z_B")
        if reference is not None:
            ax.plot(t, reference.derivatives(t, 0)[:, 0, 2], "k--", lw=1, label="z_d")
        ax.set_ylabel("altitude (m)")
        dist = np.linalg.norm(self.y[:, FREE_X_L] - self.y[:, FREE_X_B], axis=1)
        l = float(self.settings["params"]["l"])
        axes[1].plot(t, dist, label="|x_L - x_B|")
        axes[1].axhline(l, color="k", lw=0.8, ls=":", label="l")
        lo = min(float(np.nanmin(dist)), 0.95 * l) if len(dist) else 0.95 * l  # a taut run's rounding not zoomed in
        axes[1].set_ylim(lo - 0.02 * l, 1.02 * l)
        axes[1].set_ylabel("distance (m)")
        axes[2].step(t, self.u[:, 0], where="post", label="thrust f")
        axes[2].axhline(0.0, color="k", lw=0.8)
        axes[2].set_ylabel("f (N)")
        if reference is not None:
            err = self.load_error(reference)
            axes[3].semilogy(t, np.where(err > 0, err, np.nan), label="|x_L - x_d|")
            axes[3].set_ylabel("error (m)")
        dt = 1.0 / float(self.settings["control_rate_hz"])
        snaps = [tr.t for tr in self.transitions if tr.kind != "slack"]
        if snaps:
            axes[1].plot(snaps, np.full(len(snaps), float(self.settings["params"]["l"])), "v", color="tab:red",
                         ms=4, label="snap")
        # one shaded span per stretch of consecutive fallback periods (from its first instant to one
        # period after its last): the same area as a span per period, a few artists instead of hundreds
        flown = np.r_[0, self.fallback[:-1].astype(np.int8), 0]
        firsts, lasts = np.flatnonzero(np.diff(flown) == 1), np.flatnonzero(np.diff(flown) == -1) - 1
        for a in axes:
            for k0, k1 in zip(firsts, lasts):
                a.axvspan(t[k0], t[k1] + dt, color="tab:orange", alpha=0.3, lw=0)
            a.legend(loc="best", fontsize="small")
        axes[-1].set_xlabel("t (s)")
        n_slack = sum(tr.kind == "slack" for tr in self.transitions)
        n_snap = len(self.transitions) - n_slack
        times = lambda n: "once" if n == 1 else f"{n} times"  # noqa: E731
        fig.suptitle(f"{self.status.value}: the cable went slack {times(n_slack)}, snapped taut {times(n_snap)}\n"
                     f"(shaded: the periods flown by the fallback)", fontsize="medium")
        return fig

    def transition_table(self):
        """The transitions as a pandas DataFrame (t, kind, impulse, v_along, energy_lost,
        energy_predicted, momentum_error)."""
        try:
            import pandas as pd
        except ImportError:
            raise HierlinError("transition_table() needs pandas (pip install pandas, or hierlin[test]); "
                               "the transitions themselves are in .transitions") from None
        return pd.DataFrame([{"t": tr.t, "kind": tr.kind, "impulse": tr.impulse, "v_along": tr.v_along,
                              "energy_lost": tr.energy_lost, "energy_predicted": tr.energy_predicted,
                              "momentum_error": tr.momentum_error()} for tr in self.transitions],
                            columns=["t", "kind", "impulse", "v_along", "energy_lost", "energy_predicted",
                                     "momentum_error"])


def _rk4(rhs, x, u, t, h):
    """One classical RK4 step: a substep of the sample-and-hold loop's own
    (:func:`hierlin.sim.sampled.hold_interval`)."""
    return hold_interval(rhs, x, u, t, h, 1)[0]


#: The monitors whose zeros are the slack boundary, not a stop of this loop: the law's N1 (the load
#: in free fall), the thrust and det beta2 that vanish with it (N2 = f p3 (p, R e3)), and the
#: tension, whose sign is the mode; the fallback flies there (module docstring).
FREE_FALL_MONITORS = ("N1", "thrust", "det_beta2", "tension")
#: The state a Stop of this loop carries where none is at hand (the result has the samples).
_NO_STATE = np.zeros(0)


#: The default ``max_error`` of :func:`simulate_slack` in m: a load this far from the reference
#: (or a drone this far plus l) has left it (the paper's saddle starts 5 m off; the worst
#: recapture in docs/slack.md wanders 4.7 m).
MAX_ERROR = 20.0
#: The default ``max_rate`` of :func:`simulate_slack` in rad/s: a drone turning faster tumbles
#: (racing quadrotors reach about 35 rad/s, 2000 deg/s); RK4 at 1 ms substeps then drifts off
#: the unit quaternion within a few periods (NORM_DRIFT), which would hide the cause.
MAX_RATE = 100.0


def simulate_slack(plant: SlackCableQuadLoad, controller, x0, t_end: float, *, control_rate: float,
                   delay: float = 0.0, limits: ActuatorLimits | None = None, noise: MeasurementNoise | None = None,
                   disturbance: Disturbance | None = None, aero=None, max_substep: float = 1e-3,
                   fallback: SlackFallback | None = None, free_start: bool = False, max_error: float = MAX_ERROR,
                   max_rate: float = MAX_RATE,
                   norm_tol: float = 1e-6, singular_margin: float = 1e-6, max_transitions: int = 10_000,
                   throw: bool = False, progress: bool = False) -> SlackResult:
    """Fly ``controller`` on the hybrid plant from ``x0`` on [0, t_end] under sample-and-hold.

    ``control_rate``, ``delay``, ``limits``, ``noise``, ``disturbance``, ``aero`` and
    ``max_substep`` mean what they mean in :func:`hierlin.simulate` (they are validated by the same
    :class:`~hierlin.sim.conditions.SampleAndHold`): at each control instant the measurement is
    the sample ``delay`` periods back with the noise of that instant (one draw of
    ``MeasurementNoise``'s generator per instant, as the held loop draws it); the controller
    (taut) or the fallback (slack) reads it, and the limits bound either's input. The forces act
    in both modes: on the taut model as in :func:`hierlin.simulate`, and while slack ``F_L`` on
    the ballistic load and ``F_B`` on the drone. A run that stays taut is therefore the held
    loop's run with the same conditions, sample for sample.

    While slack the measurement is the noisy taut coordinates of the delayed free state (p the
    direction drone -> load, omega its rate; :meth:`SlackCableQuadLoad.to_taut`) with that
    state's distance |x_L - x_B| and its rate, which the noise has no block for, exact. The
    mode itself (who flies) is the true one: the loop knows whether the cable is taut, as a
    tension sensor would.

    Parameters
    ----------
    plant : SlackCableQuadLoad
    controller : Controller
        Called with the (measured) taut 19-state at the control instants where the cable is taut
        (``control_unchecked(t, x)``); its ``reference`` is also the fallback's. Where its input
        would not pull the cable (tension <= 0 as asked or as limited) the fallback's input is
        applied for that period instead; the cable goes slack only where the input applied gives a
        tension below ``-TENSION_RTOL * m_L * g`` (``settings["tension_tol"]``).
    x0 : array_like, shape (19,)
        The initial taut state, or with ``free_start`` the free state
        [q, Omega_B, x_B, v_B, x_L, v_L] (slack where |x_L - x_B| < l).
    t_end : float
        Final time in s; the last period is cut there.
    control_rate : float
        Control rate in Hz.
    delay : float
        Measurement delay in s, rounded to whole control periods (``SampleAndHold.delay``).
    limits : ActuatorLimits, optional
        Saturation of the input, the controller's and the fallback's.
    noise : MeasurementNoise, optional
        Seeded Gaussian noise on the measured state (both modes, see above).
    disturbance : Disturbance, optional
        External forces on the load and the drone (both modes).
    aero : Aerodynamics, optional
        Drag and wind (:class:`hierlin.vehicles.wind.Aerodynamics`), through each body's own
        velocity in both modes.
    max_substep : float
        Largest RK4 substep in s (default 1 ms, as SampleAndHold).
    fallback : SlackFallback, optional
        The law while slack (default ``SlackFallback()``): any object with
        ``control(t, y, plant, reference) -> u``, y the (measured) free state.
    free_start : bool
        ``x0`` is a free state.
    max_error : float
        The run ends with ``Status.DIVERGED`` at the first control instant where the load is
        farther than this from the reference's position (x_d, y_d, z_d), or the drone farther
        than ``max_error + l``, in m (default :data:`MAX_ERROR`, 20 m; ``inf`` disables it).
        A start already beyond it is refused.
    max_rate : float
        The run also ends with ``Status.DIVERGED`` where the drone's angular rate |Omega_B|
        exceeds this, in rad/s (default :data:`MAX_RATE`, 100 rad/s: a tumbling drone; ``inf``
        disables it). Both are checked at the control instants, before the norm drift.
    norm_tol : float
        Largest |‖q‖ - 1| (and |‖p‖ - 1|, |(p, omega)| while taut) before ``NORM_DRIFT``.
    singular_margin : float
        As for :func:`hierlin.simulate`: over the periods the law flies taut, the shared
        :class:`~hierlin.sim.events.Watch` checks its monitors as every held loop does (a zero
        crossed, or one below this fraction of its value where the law first flew, ends the run
        with the condition's status) — but for those whose zeros are the slack boundary the
        fallback flies (:data:`FREE_FALL_MONITORS`: N1, the thrust, det beta2, the tension).
    max_transitions : int
        A run with more transitions ends with ``SOLVER_FAILURE`` (a chattering cable).
    throw : bool
        Raise :class:`~hierlin.errors.SimulationError` (with the partial result) unless completed.
    progress : bool
        A progress bar.

    Returns
    -------
    SlackResult
    """
    if getattr(plant, "hybrid", False) is not True:
        raise InvalidInputError(f"simulate_slack flies a SlackCableQuadLoad; got plant={type(plant).__name__} "
                                f"(use hierlin.simulate for a QuadLoad)")
    if not callable(getattr(controller, "control_unchecked", None)) or not hasattr(controller, "reference"):
        raise InvalidInputError(f"controller must satisfy the Controller contract (control_unchecked, reference); "
                                f"got {type(controller).__name__}")
    t_end = positive_number("t_end", t_end)
    sampling = SampleAndHold(control_rate=control_rate, delay=delay, limits=limits, noise=noise,
                             disturbance=disturbance, max_substep=max_substep, aero=aero)
    check_held_work(sampling, t_end, "simulate_slack")
    std = held_noise_std(plant, sampling)
    control_rate, max_substep = sampling.control_rate, sampling.max_substep
    delay_steps = sampling.delay_periods
    norm_tol = positive_number("norm_tol", norm_tol)
    if isinstance(singular_margin, bool) or not isinstance(singular_margin, (int, float)) \
            or not 0 <= singular_margin < 1:
        raise InvalidInputError(f"singular_margin must be a number in [0, 1); got singular_margin = "
                                f"{singular_margin!r}")
    max_error = positive_number("max_error", max_error, allow_inf=True)
    max_rate = positive_number("max_rate", max_rate, allow_inf=True)
    fallback = SlackFallback() if fallback is None else fallback
    if not callable(getattr(fallback, "control", None)):
        raise InvalidInputError(f"fallback must have control(t, y, plant, reference) -> u (e.g. a SlackFallback); "
                                f"got {fallback!r}")
    if isinstance(max_transitions, bool) or not isinstance(max_transitions, int) or max_transitions < 1:
        raise InvalidInputError(f"max_transitions must be a positive int; got {max_transitions!r}")
    dt = 1.0 / control_rate
    reference = controller.reference
    P = plant.params
    capture = plant.capture_speed if plant.capture_speed is not None else P.g * min(max_substep, dt)
    tension_tol = TENSION_RTOL * P.m_L * P.g
    dist, aero = sampling.disturbance, sampling.aero
    forced = dist is not None or aero is not None
    rng = np.random.default_rng(sampling.noise.seed) if std is not None else None

    taut_rhs = held_rhs(plant, dist, aero)  # the held loop's own right-hand side
    # ... held in C where the plant declares its taut mode's C form: the held loops' C hold, whose
    # substeps are hold_interval's operations in the same order: a taut run is the held loop's, which holds
    # in C too, bit for bit; the C and the Python hold agree to rounding (bit for bit in test_hold_c's cases)
    c_hold = compiled_hold(plant, dist, t_end, aero, taut=True)

    def taut_step(x, u, t, h):
        """One RK4 substep of length h from t of the taut plant with u held."""
        return c_hold(x, u, t, h, 1)[0] if c_hold is not None else _rk4(taut_rhs, x, u, t, h)

    def free_forces(t, y):
        F_L, F_B = forces_at(dist, t) if dist is not None else (np.zeros(3), np.zeros(3))
        if aero is not None:
            A_L, A_B = aero.forces_at_velocities(t, y[FREE_QUAT], y[FREE_V_L], y[FREE_V_B])
            F_L, F_B = F_L + A_L, F_B + A_B
        return F_L, F_B

    def free_rhs(t, y, u):
        yd = plant.free_dynamics_unchecked(y, u)
        if forced:
            yd = yd + plant.free_force_terms(y, *free_forces(t, y))
        return yd

    def tension(t, x, u):
        if not forced:
            return float(plant.tension_unchecked(x, u))
        return float(plant.monitor_values(t, x, u, forces=total_forces(dist, aero, plant, t, x))[0])

    transitions: list[Transition] = []

    def finite_or_stop(z, t):
        if not np.all(np.isfinite(z)):
            raise Stop(Status.SOLVER_FAILURE, t, _NO_STATE, f"the state became non-finite near t = {t:.4f} s")

    def locate(fun, left, t, what):
        """The event's offset in [0, left] by Brent's method, to EVENT_XTOL of a substep."""
        try:
            return brentq(fun, 0.0, left, xtol=EVENT_XTOL * max_substep, rtol=4 * np.finfo(float).eps)
        except (ValueError, RuntimeError) as exc:  # no sign change (rounding) or no convergence
            raise Stop(Status.SOLVER_FAILURE, t, _NO_STATE, f"the {what} event near t = {t:.6f} s could not be "
                                                            f"located: {exc}") from None

    def record(tr):
        transitions.append(tr)
        if len(transitions) > max_transitions:
            raise Stop(Status.SOLVER_FAILURE, tr.t, _NO_STATE,
                       f"more than max_transitions = {max_transitions} transitions by t = {tr.t:.6f} s: the cable "
                       f"chatters between taut and slack (raise max_transitions or lower max_substep)")

    def go_slack(t, x):
        y = plant.to_free_unchecked(x)
        Pm = tuple(plant.momentum(y).tolist())
        record(Transition(t=t, kind="slack", momentum_before=Pm, momentum_after=Pm))
        return y

    def snap(t, y, u):
        """The impulse, then the mode: (taut?, x or y)."""
        y_after, tr = plant.snap_unchecked(y, t, capture)
        record(tr)
        if tr.kind == "taut":
            x = plant.to_taut_unchecked(y_after)
            if tension(t, x, u) >= -tension_tol:
                return True, x
            # the held input pulls the bodies together: slack again at once
            Pm = tr.momentum_after
            record(Transition(t=t, kind="slack", momentum_before=Pm, momentum_after=Pm))
        return False, y_after

    def errors(t, y):
        """(load error, drone error) in m from the reference's position at t."""
        r_d = np.asarray(reference.derivatives(float(t), 0), dtype=float).reshape(-1)[FLAT_POSITION]
        return float(np.linalg.norm(y[FREE_X_L] - r_d)), float(np.linalg.norm(y[FREE_X_B] - r_d))

    # ------------------------------------------------------------------ the start
    x0 = np.array(x0, dtype=float)
    if free_start:
        y = plant.validate_free_state(x0, "x0")
        sep = plant.separation(y)
        if not sep < 0:
            raise InvalidInputError(f"x0 (free_start=True) must have the cable slack, |x_L - x_B| < l = {P.l:g} m; "
                                    f"got |x_L - x_B| - l = {sep:.3e} m (start a taut run from the taut state)")
        taut, x = False, None
    else:
        x = plant.validate_state(x0, "x0")
        if x.ndim != 1:
            raise InvalidInputError(f"x0 must be one state of shape (19,); got shape {x.shape}")
        taut, y = True, None
    e_L, e_B = errors(0.0, y if y is not None else plant.to_free_unchecked(x))
    rate0 = float(np.linalg.norm(x0[OMEGA_B]))  # (FREE_OMEGA_B is OMEGA_B: either state)
    if not rate0 <= max_rate:
        raise InvalidInputError(f"x0's angular rate |Omega_B| = {rate0:.4g} rad/s is more than max_rate = "
                                f"{max_rate:g} rad/s: pass a larger max_rate (inf disables the check)")
    if e_L > max_error or e_B > max_error + P.l:
        raise InvalidInputError(f"x0 is already {max(e_L, e_B - P.l):.4g} m from the reference at t = 0 (the load "
                                f"{e_L:.4g} m, the drone {e_B:.4g} m), more than max_error = {max_error:g} m: pass a "
                                f"larger max_error (inf disables the check)")

    # the held loops' Watch, over the periods the law flies taut
    watch = held_watch(plant, controller, sampling, singular_margin=float(singular_margin), norm_tol=norm_tol,
                       ignore=FREE_FALL_MONITORS)
    monitors = watched_values(watch, controller)
    g_prev = None   # the monitors at the instant, where the law flew the period before it taut

    if hasattr(controller, "reset"):
        controller.reset()
    n_int = max(1, int(np.ceil(t_end / dt * (1.0 - 1e-12))))
    ts, X, Y, modes, fb, us = [], [], [], [], [], []

    def sample(t):
        ts.append(t)
        if taut:
            X.append(x.copy())
            Y.append(plant.to_free_unchecked(x))
        else:
            Y.append(y.copy())
            X.append(plant.to_taut_unchecked(y))
        modes.append(taut)

    def measure(k):
        """(taut coordinates, free state) measured at instant k: the sample ``delay_steps`` back,
        with this instant's noise (one draw per instant, as :func:`run_sampled` draws it)."""
        j = max(0, k - delay_steps)
        if std is None:
            return X[j], Y[j]
        xm = plant.project(X[j] + std * rng.normal(size=std.size))
        if modes[j]:
            return xm, plant.to_free_unchecked(xm)
        d = Y[j][FREE_X_L] - Y[j][FREE_X_B]
        return xm, plant.to_free_unchecked(xm, math.sqrt(float(d @ d)), plant.separation_rate(Y[j]))

    sample(0.0)
    grace = False
    status, message, t_stop = Status.COMPLETED, f"completed the run to t = {t_end:g} s", t_end
    substep = None
    bar = progress_bar(progress, t_end, unit="s (sim)")
    errstate = np.errstate(over="ignore", invalid="ignore")  # a diverging run is stopped below
    errstate.__enter__()
    try:
        for k in range(n_int):
            t = k * dt
            t_next = min((k + 1) * dt, t_end)
            xm, ym = measure(k)
            flown = not taut  # by the fallback
            if taut:
                u, stop = held_control(controller, t, xm)
                if stop is not None and stop.condition != "N1":
                    raise stop
                flown = stop is not None  # the law refused the load in free fall: the slack boundary
                if not flown:
                    if k == 0 and np.shape(u) != (4,):
                        raise InvalidInputError(f"the controller's input must have shape (4,); got {np.shape(u)}")
                    asked = u
                    if limits is not None:
                        u = limits.apply(u)
                    # the law asks for a cable that does not pull (as it asks for it, before the limits:
                    # a thrust below f_min asks for more downward acceleration than a cable gives, though
                    # the clipped one may leave a tension at rounding level; or as limited): its taut
                    # model does not hold there, so the fallback flies this period. Whether the cable
                    # goes slack is decided below, from the input applied.
                    flown = not (tension(t, x, asked) > 0 and (asked is u or tension(t, x, u) > 0))
            if flown:
                try:
                    u = fallback.control(t, ym, plant, reference)
                except Exception as exc:  # noqa: BLE001 - a reference failed inside the fallback
                    raise Stop(Status.CONTROLLER_ERROR, t, _NO_STATE,
                               f"the slack fallback raised {type(exc).__name__} at t = {t:.4f} s: {exc}") from None
                if np.shape(u) != (4,):
                    raise InvalidInputError(f"the fallback's input must be [f, M1, M2, M3] of shape (4,); got "
                                            f"shape {np.shape(u)} from {type(fallback).__name__}.control")
                if not np.all(np.isfinite(u)):
                    raise Stop(Status.NONFINITE_CONTROL, t, _NO_STATE,
                               f"the slack fallback's input became non-finite at t = {t:.4f} s")
                if limits is not None:
                    u = limits.apply(u)
            watched = taut and not flown   # the law flies this period taut: its monitors are watched
            if watched and g_prev is None:
                g_prev = monitors(t, x, u)
                if watch.g_start is None:   # the first instant the law flies: the margins' reference
                    stop = watch.check_start(t, x, g_prev)
                    if stop is not None:
                        raise stop
            n_transitions = len(transitions)
            # the mode from the input applied (the law's or the fallback's, limited): slack only where the
            # tension it gives is negative beyond rounding; at T = 0 the taut and the free motions are one
            if taut and tension(t, x, u) < -tension_tol:
                y = go_slack(t, x)
                taut, x, grace = False, None, True
            fb.append(flown)
            us.append(np.array(u, dtype=float))
            span = t_next - t
            n_sub = max(1, math.ceil(span / max_substep - 1e-9))
            h = span / n_sub
            substep = h if substep is None else substep
            for j in range(n_sub):
                s0 = t + j * h
                left = h
                while True:
                    if taut:
                        x1 = taut_step(x, u, s0, left)
                        finite_or_stop(x1, s0)
                        if tension(s0 + left, x1, u) >= -tension_tol:
                            x = x1
                            break
                        # the tension's zero (its crossing of -tension_tol where it starts in the band)
                        xs, off = x, (0.0 if tension(s0, x, u) > 0 else tension_tol)
                        s = locate(lambda s: tension(s0 + s, taut_step(xs, u, s0, s), u) + off, left, s0,
                                   "tension")
                        x_e = taut_step(x, u, s0, s)
                        y = go_slack(s0 + s, x_e)
                        taut, x, grace = False, None, True
                    else:
                        y1 = _rk4(free_rhs, y, u, s0, left)
                        finite_or_stop(y1, s0)
                        g0 = plant.separation(y)
                        if plant.separation(y1) < 0 or (g0 >= 0 and (grace or plant.separation_rate(y) <= 0)):
                            y, grace = y1, False  # (at length after a snap that left the cable slack: no event)
                            break
                        if g0 >= 0:
                            s, y_e = 0.0, y
                        else:
                            ys = y
                            s = locate(lambda s: plant.separation(_rk4(free_rhs, ys, u, s0, s)), left, s0,
                                       "distance")
                            y_e = _rk4(free_rhs, y, u, s0, s)
                        taut, z = snap(s0 + s, y_e, u)
                        x, y = (z, None) if taut else (None, z)
                        grace = not taut
                    s0, left = s0 + s, left - s
                    if left <= 0:
                        break
            state = x if taut else y
            drift = abs(float(np.linalg.norm(state[QUAT])) - 1.0)  # (FREE_QUAT is QUAT: either state)
            if taut:
                drift = max(drift, abs(float(np.linalg.norm(x[CABLE])) - 1.0),
                            abs(float(x[CABLE] @ x[OMEGA])) / (1.0 + float(np.linalg.norm(x[OMEGA]))))
            sample(t_next)
            if watched and taut and len(transitions) == n_transitions:   # taut through the period
                g_new = monitors(t_next, x, u)   # (after the sample: a stop keeps it, as the held loop's)
                stop = watch.check_step(t, t_next, g_prev, g_new, x, where="control period")
                if stop is not None:
                    raise stop
                g_prev = g_new
            else:
                g_prev = None
            if max_error < np.inf:
                try:
                    e_L, e_B = errors(t_next, Y[-1])
                except Exception as exc:  # noqa: BLE001 - the user's reference failed
                    raise Stop(Status.CONTROLLER_ERROR, t_next, _NO_STATE,
                               f"the reference raised {type(exc).__name__} at t = {t_next:.4f} s: {exc}") from None
                if e_L > max_error or e_B > max_error + P.l:
                    who = (f"the load is {e_L:.4g} m from the reference" if e_L > max_error
                           else f"the drone is {e_B:.4g} m from the reference's position")
                    raise Stop(Status.DIVERGED, t_next, _NO_STATE,
                               f"{who} at t = {t_next:.4f} s, more than max_error = {max_error:g} m"
                               f"{'' if e_L > max_error else f' + l = {max_error + P.l:g} m'} (raise max_error, "
                               f"inf disables the check)")
            rate = float(np.linalg.norm(state[OMEGA_B]))
            if rate > max_rate:
                raise Stop(Status.DIVERGED, t_next, _NO_STATE,
                           f"the drone turns at |Omega_B| = {rate:.4g} rad/s at t = {t_next:.4f} s, more than "
                           f"max_rate = {max_rate:g} rad/s: it tumbles (raise max_rate, inf disables the check)")
            if drift > norm_tol:
                raise Stop(Status.NORM_DRIFT, t_next, _NO_STATE, f"a unit-norm or orthogonality constraint drifted "
                                                                 f"by {drift:.3e} > norm_tol = {norm_tol:g} at t = "
                                                                 f"{t_next:.4f} s")
            if bar is not None:
                bar.update(t_next - t)
    except Stop as stop:
        status, t_stop = stop.status, stop.t
        message = f"{stop.status.value}: {stop.message}"
    finally:
        errstate.__exit__(None, None, None)
        if bar is not None:
            bar.close()
    U = held_inputs(us, len(ts), 4)
    res = SlackResult(t=np.array(ts), x=np.array(X), y=np.array(Y), u=U, taut=np.array(modes, dtype=bool),
                      fallback=np.array(fb + fb[-1:], dtype=bool)[:len(ts)] if fb else np.zeros(len(ts), bool),
                      transitions=tuple(transitions), status=status, message=message, t_stop=float(t_stop),
                      settings={"control_rate_hz": control_rate, "max_substep": max_substep,
                                "substep": substep if substep is not None else min(dt, max_substep),
                                "restitution": plant.restitution, "capture_speed": capture,
                                "tension_tol": tension_tol,
                                "fallback": repr(fallback),
                                "integrator": "sample-and-hold RK4, hybrid (taut/slack)", "t_end": t_end,
                                "delay": delay_steps / control_rate,
                                "limits": None if limits is None else repr(limits),
                                "noise": None if noise is None else repr(noise),
                                "disturbance": None if dist is None else repr(dist),
                                "aero": None if aero is None else repr(aero),
                                "max_error": max_error, "max_rate": max_rate, "norm_tol": norm_tol, "params": P.as_dict()})
    if throw and status is not Status.COMPLETED:
        raise SimulationError(message, result=res)
    return res
