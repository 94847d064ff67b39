"""Gymnasium environments of the quad-load (the optional extra ``hierlin[gym]``; docs/gym.md).

:class:`QuadLoadEnv` is the quad-load (:class:`~hierlin.quadload.model.QuadLoad`) flown at a
control rate (default 100 Hz) along a reference (default ``Saddle(7.0)``): every step holds the
input over one control period and integrates the plant by the RK4 substeps of the
sample-and-hold loop (:mod:`hierlin.sim.sampled`; at most ``max_substep`` long), in C where a
compiler is available (:func:`hierlin.sim.plant_hold.compiled_hold`), in Python otherwise (the
same numbers). :class:`QuadLoadVectorEnv` runs N of them in lockstep, the N holds in one call of
the batched C hold (:mod:`hierlin.codegen.hold_batch_kernel`), the monitors and rewards in NumPy,
equal to N single environments step for step.

Actions (``mode``):

* ``"fM"``: u = [f, M1, M2, M3] in N and N m, a ``Box`` with ``f`` in [0, ``f_max``] (default 3
  times the hover thrust (m_B + m_L) g) and ``|M_i| <= M_max[i]`` (default (0.1, 0.1, 0.05) N m,
  about five times the moments the hierarchical law asks for on the T = 7 saddle); an action
  outside the box is clipped to it (the applied input is ``info["u"]``).
* ``"residual"``: a in [-1, 1]^4 added, scaled by ``residual_scale`` (default
  (0.5 N, 0.01, 0.01, 0.005 N m)), to the input of a hierlin controller (``controller``: a name
  of :func:`hierlin.studies.factories.make_controller`, default ``"hierarchical"``, or a
  controller object); the sum is clipped to the ``"fM"`` box.
* ``"rotors"``: the four rotor thrusts in N, each in [t_min, t_max] of ``rotors`` (default: the
  X layout of :class:`~hierlin.vehicles.rotors.RotorLayout` and twice the hover thrust per
  rotor, :meth:`~hierlin.vehicles.rotors.RotorLimits.from_hover`), clipped to them and mapped to
  u = [f, M] by the layout's allocation (:func:`~hierlin.vehicles.rotors.wrench`); the motors
  are ideal (no lag: the plant is the QuadLoad).

Observation (float64, ``OBSERVATION_NAMES``, 31 entries): the state x (19, the project's
layout), the reference position x_d and velocity v_d at the step's end time (3 + 3), and the
errors x_L - x_d and v_L - v_d (3 + 3).

Reward per step (:class:`RewardWeights`)::

    r = -(position |x_L - x_d|^2 + velocity |v_L - v_d|^2
          + effort |(u - u_nom) / u_scale|^2 + tension (max(0, T_min - T) / T_min)^2)
        - termination [the step terminated]

(the cost in parentheses capped at ``COST_MAX`` = 1e12), with u_nom the hover input [(m_B + m_L) g, 0, 0, 0] (``"fM"``) or the controller's input
(``"residual"``), u_scale = (f_max, M_max), T the cable tension at the step's end with the held
input and T_min = ``RewardWeights.tension_floor`` (default half the hanging load's weight
m_L g).

Termination by the simulation statuses, decided by :class:`hierlin.sim.events.Watch` as in every
loop (``info["status"]``, a :class:`~hierlin.status.Status`; ``info["message"]`` the reason):
the cable's tension reaching zero or falling below ``singular_margin`` of its start value
(``SLACK_CABLE``), a constraint drifting past ``norm_tol`` (``NORM_DRIFT``), a non-finite state
(``SOLVER_FAILURE``), and in ``"residual"`` mode the controller's own monitors and refusals
(``SINGULAR_DECOUPLING``, ``SINGULAR_BETA1``, ``NONFINITE_CONTROL``, ``CONTROLLER_ERROR``).
Truncation at ``t_end`` (``info["status"]`` then ``Status.COMPLETED``; ``None`` while running).

Seeding: ``reset(seed=s)`` seeds the environment's generator (Gymnasium's ``np_random``); the
initial state is the reference's own state at t = 0
(:func:`hierlin.quadload.flatness.reference_state`) with the load's position and velocity moved
by uniform draws and the drone's attitude and the cable's direction tilted (:class:`InitialSpread`),
projected onto the manifold. The same seed and actions give the same episode, byte for byte.
``reset(options={"state": x0})`` starts from a given state instead.

Registered as ``"hierlin/QuadLoad-v0"`` (``gymnasium.make`` and ``gymnasium.make_vec``, whose
vector entry point is :class:`QuadLoadVectorEnv`) when this module is imported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

try:
    import gymnasium as gym
    from gymnasium import spaces
    from gymnasium.utils import seeding
    from gymnasium.vector import AutoresetMode, VectorEnv
    from gymnasium.vector.utils import batch_space
except ImportError as exc:  # pragma: no cover - the extra is missing
    raise ImportError("hierlin.envs needs Gymnasium: pip install 'hierlin[gym]'") from exc

from hierlin.codegen.abi import FlightStatus
from hierlin.codegen.hold_batch_kernel import hold_batch_module
from hierlin.control.protocols import declared_sampling, state_declaration
from hierlin.errors import HierlinError, InvalidInputError, SingularStateError
from hierlin.quadload.flatness import reference_state
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.state import STATE_DIM, normalize_state
from hierlin.references.base import Saddle
from hierlin.vehicles.rotors import RotorLayout, RotorLimits, wrench
from hierlin.sim.conditions import MAX_SAMPLES, positive_number
from hierlin.sim.events import Stop, Watch, refusal_status
from hierlin.sim.plant_hold import compiled_hold, plant_context
from hierlin.sim.sampled import held_control, held_rhs, hold_interval
from hierlin.status import Status
from hierlin.studies.factories import make_controller

__all__ = ["QuadLoadEnv", "QuadLoadVectorEnv", "RewardWeights", "InitialSpread", "OBSERVATION_NAMES",
           "ENV_ID", "MODES"]

#: The id both environments are registered under.
ENV_ID = "hierlin/QuadLoad-v0"
#: The action modes.
MODES = ("fM", "residual", "rotors")

#: The observation's entries, in order.
OBSERVATION_NAMES = (QuadLoad.state_names + ("x_d", "y_d", "z_d", "vx_d", "vy_d", "vz_d")
                     + ("e_x", "e_y", "e_z", "e_vx", "e_vy", "e_vz"))
OBS_DIM = len(OBSERVATION_NAMES)
#: The largest cost of one step (a diverging state's reward stays finite).
COST_MAX = 1e12


def _weight(name, v):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
            or not math.isfinite(v) or v < 0:
        raise InvalidInputError(f"{name} must be a finite number >= 0; got {name} = {v!r}")
    return float(v)


@dataclass(frozen=True)
class RewardWeights:
    """The weights of the reward's terms (module docstring); all finite and >= 0.

    Parameters
    ----------
    position : float
        Per m^2 of the load's position error.
    velocity : float
        Per (m/s)^2 of the load's velocity error.
    effort : float
        Per unit of the squared scaled input deviation |(u - u_nom) / u_scale|^2.
    tension : float
        Per unit of (max(0, T_min - T) / T_min)^2, the tension's shortfall below the floor.
    termination : float
        Subtracted once, at the step that terminates.
    tension_floor : float or None
        T_min in N (> 0); None: half the hanging load's weight, m_L g / 2.
    """

    position: float = 1.0
    velocity: float = 0.1
    effort: float = 0.01
    tension: float = 1.0
    termination: float = 100.0
    tension_floor: float | None = None

    def __post_init__(self):
        for name in ("position", "velocity", "effort", "tension", "termination"):
            object.__setattr__(self, name, _weight(name, getattr(self, name)))
        if self.tension_floor is not None:
            object.__setattr__(self, "tension_floor", positive_number("tension_floor", self.tension_floor))


@dataclass(frozen=True)
class InitialSpread:
    """How far a seeded initial state lies from the reference's state at t = 0.

    Parameters
    ----------
    position : float
        The load's position moves by a uniform draw in [-position, position] m per axis.
    velocity : float
        The load's velocity moves by a uniform draw in [-velocity, velocity] m/s per axis.
    angle : float
        The drone's attitude and the cable's direction tilt by about this many rad (uniform
        draws in [-angle, angle] on the quaternion's vector part, halved, and on p; then both
        are normalized and omega's component along p removed).
    """

    position: float = 0.1
    velocity: float = 0.1
    angle: float = 0.05

    def __post_init__(self):
        for name in ("position", "velocity", "angle"):
            object.__setattr__(self, name, _weight(name, getattr(self, name)))


def _draw_start(rng, x_ref, spread: InitialSpread) -> np.ndarray:
    """A seeded initial state near ``x_ref`` (one draw of 12 uniforms, in this order)."""
    d = rng.uniform(-1.0, 1.0, size=12)
    x = x_ref.copy()
    x[7:10] += spread.position * d[0:3]
    x[10:13] += spread.velocity * d[3:6]
    x[1:4] += 0.5 * spread.angle * d[6:9]
    x[13:16] += spread.angle * d[9:12]
    return normalize_state(x)


def _check_array(name, value, shape, fix):
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be numbers of shape {shape}; got {name} = {value!r}; {fix}") from None
    if a.shape != shape:
        raise InvalidInputError(f"{name} must have shape {shape}; got shape {a.shape}; {fix}")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{name} must be finite; got {name} = {a.tolist()!r}; {fix}")
    return a


class _Episodes:
    """N quad-load episodes in lockstep: the one implementation behind both environments (so
    that a vector of N equals N single environments by construction, the holds apart)."""

    def __init__(self, n, *, mode, reference, controller, params, control_rate, t_end, f_max, M_max,
                 residual_scale, reward, spread, max_substep, norm_tol, singular_margin, python_hold,
                 nthreads, vector, rotors=None):
        if mode not in MODES:
            raise InvalidInputError(f"mode must be one of {list(MODES)}; got mode = {mode!r}")
        if params is None:
            params = QuadLoadParams()
        if not isinstance(params, QuadLoadParams):
            raise InvalidInputError(f"params must be a QuadLoadParams; got params = {params!r}")
        self.mode, self.n = mode, int(n)
        self.plant = QuadLoad(params)
        self.rate = positive_number("control_rate", control_rate)
        t_end = positive_number("t_end", t_end)
        self.t_end = t_end
        self.max_substep = positive_number("max_substep", max_substep)
        self.norm_tol = positive_number("norm_tol", norm_tol)
        self.singular_margin = _weight("singular_margin", singular_margin)
        if not isinstance(reward, RewardWeights):
            raise InvalidInputError(f"reward must be a RewardWeights; got reward = {reward!r}")
        if not isinstance(spread, InitialSpread):
            raise InvalidInputError(f"spread must be an InitialSpread; got spread = {spread!r}")
        self.reward, self.spread = reward, spread

        # the controller of the residual mode, and the reference
        self.controller = None
        if mode == "residual":
            if controller is None or isinstance(controller, str):
                reference = Saddle(7.0) if reference is None else reference
                controller = make_controller(controller or "hierarchical", self.plant, reference, rate=self.rate)
            elif not callable(getattr(controller, "control_unchecked", None)):
                raise InvalidInputError(f"controller must be a controller name or an object with "
                                        f"control_unchecked(t, x); got controller = {controller!r}")
            declared = declared_sampling(controller)  # the law's own declaration (docs/contracts.md)
            if declared is not None and declared.rate != float(self.rate):
                raise InvalidInputError(
                    f"the {type(controller).__name__} is built for {declared.rate:g} Hz (it acts once a period); "
                    f"the environment steps at control_rate = {self.rate:g} Hz: build the law for "
                    f"rate={self.rate:g} or pass control_rate={declared.rate:g}")
            if declared is not None and declared.delay_periods:
                raise InvalidInputError(
                    f"the {type(controller).__name__} is built for a measurement delay of {declared.delay_periods} "
                    f"period(s); the environment measures without delay: build it with delay=0")
            if reference is None:
                reference = controller.reference
            elif getattr(controller, "reference", reference) is not reference:
                raise InvalidInputError("reference is not the controller's reference; pass the controller "
                                        "alone (the environment tracks controller.reference)")
            state = state_declaration(controller) if vector else False
            if state is not False:
                raise InvalidInputError(
                    f"QuadLoadVectorEnv shares one controller between its environments, which needs a static "
                    f"law; {type(controller).__name__} "
                    + ("declares a state" if state else "declares nothing of its state (a static law says "
                                                        "stateful = False, docs/contracts.md)")
                    + " (use gymnasium.vector.SyncVectorEnv of QuadLoadEnv, one controller each)")
            self.controller = controller
        elif controller is not None:
            raise InvalidInputError(f"controller is used in mode = 'residual' only; got controller = {controller!r} "
                                    "with mode = 'fM'")
        if reference is None:
            reference = Saddle(7.0)
        if not callable(getattr(reference, "derivatives", None)):
            raise InvalidInputError(f"reference must be a hierlin reference (with derivatives(t, order)); "
                                    f"got reference = {reference!r}")
        self.reference = reference

        # the time grid, as the sample-and-hold loop's: t_k = k dt, the last period cut at t_end
        dt = 1.0 / self.rate
        self.n_steps = max(1, int(np.ceil(t_end / dt * (1.0 - 1e-12))))
        if self.n_steps > MAX_SAMPLES:
            raise InvalidInputError(f"t_end * control_rate = {self.n_steps} steps > {MAX_SAMPLES}; shorten "
                                    "t_end or lower control_rate")
        k = np.arange(self.n_steps + 1)
        self.t_grid = np.minimum(k * dt, t_end)
        self.span = np.diff(self.t_grid)
        self.n_sub = np.maximum(1, np.ceil(self.span / self.max_substep - 1e-9))
        jet = np.asarray(reference.derivatives(self.t_grid, 1), dtype=float)
        self.ref_pos = np.ascontiguousarray(jet[:, 0, 0:3])
        self.ref_vel = np.ascontiguousarray(jet[:, 1, 0:3])
        self.x_ref0 = reference_state(reference, 0.0, params)

        # the action's box and the input's bounds
        P = params
        f_hover = P.m_total * P.g
        f_max = 3.0 * f_hover if f_max is None else positive_number("f_max", f_max)
        M_max = _check_array("M_max", M_max, (3,), "give three positive bounds in N m")
        if np.any(M_max <= 0):
            raise InvalidInputError(f"M_max must be positive; got M_max = {M_max.tolist()!r}")
        self.u_low = np.concatenate([[0.0], -M_max])
        self.u_high = np.concatenate([[f_max], M_max])
        self.u_scale = np.concatenate([[f_max], M_max])
        self.u_hover = np.array([f_hover, 0.0, 0.0, 0.0])
        self.rotors = None
        if mode == "rotors":
            if rotors is None:
                rotors = (RotorLayout(), RotorLimits.from_hover(params, ratio=2.0))
            if (not isinstance(rotors, tuple) or len(rotors) != 2 or not isinstance(rotors[0], RotorLayout)
                    or not isinstance(rotors[1], RotorLimits)):
                raise InvalidInputError(f"rotors must be (RotorLayout, RotorLimits); got rotors = {rotors!r}")
            self.rotors = rotors
        elif rotors is not None:
            raise InvalidInputError(f"rotors applies to mode = 'rotors'; got mode = {mode!r}")
        if mode == "fM":
            self.a_low, self.a_high = self.u_low.copy(), self.u_high.copy()
            self.res_scale = None
        elif mode == "rotors":
            lim = self.rotors[1]
            self.a_low, self.a_high = np.full(4, lim.t_min), np.full(4, lim.t_max)
            self.res_scale = None
        else:
            self.a_low, self.a_high = -np.ones(4), np.ones(4)
            self.res_scale = _check_array("residual_scale", residual_scale, (4,),
                                          "give four positive scales (N, N m, N m, N m)")
            if np.any(self.res_scale <= 0):
                raise InvalidInputError(f"residual_scale must be positive; got {self.res_scale.tolist()!r}")
        self.t_floor = (0.5 * P.m_L * P.g if reward.tension_floor is None else reward.tension_floor)

        # the plant held over a period: the batched C hold, or the single one, or Python
        self.watch = Watch(self.plant, self.controller, singular_margin=self.singular_margin,
                           norm_tol=self.norm_tol)
        self.n_mon = len(self.watch.specs)
        self.fctx, _ = plant_context(params, None, t_end)
        self.nthreads = int(nthreads)
        self._batch = None if python_hold or not vector else hold_batch_module()
        self._single = None if python_hold or vector else compiled_hold(self.plant, None, t_end)
        self.hold_kind = "C (batched)" if self._batch is not None else ("C" if self._single is not None else "Python")

        # the episodes' state
        n = self.n
        self.X = np.zeros((n, STATE_DIM))
        self.k = np.zeros(n, dtype=np.int64)
        self.g_prev = np.full((n, self.n_mon), np.nan)
        self.g_start = np.full((n, self.n_mon), np.nan)
        self.ended = np.ones(n, dtype=bool)   # no episode yet: reset first
        self.rngs = [None] * n

    # ------------------------------------------------------------------ pieces
    def observe(self, X, k):
        out = np.empty((len(k), OBS_DIM))
        out[:, 0:19] = X
        rp, rv = self.ref_pos[k], self.ref_vel[k]
        out[:, 19:22] = rp
        out[:, 22:25] = rv
        np.subtract(X[:, 7:10], rp, out=out[:, 25:28])
        np.subtract(X[:, 10:13], rv, out=out[:, 28:31])
        return out

    def start(self, rows, states=None):
        """New episodes in ``rows`` (from ``states``, or drawn from each row's generator)."""
        for j, i in enumerate(rows):
            if states is not None:
                self.X[i] = states[j]
            else:
                self.X[i] = _draw_start(self.rngs[i], self.x_ref0, self.spread)
        self.k[rows] = 0
        self.g_prev[rows] = np.nan
        self.ended[rows] = False
        return self.observe(self.X[rows], self.k[rows])

    def check_states(self, states, name):
        X = self.plant.validate_state(states, name)
        return X.reshape(-1, STATE_DIM)

    def _hold(self, X, U, t, span, nsub):
        """(X_new, finite?) of each row held over its period."""
        if self._batch is not None:
            out, codes = np.empty_like(X), np.empty(len(X))
            self._batch.hold_batch(X, U, t, span, nsub, self.fctx, None, out, codes, self.nthreads)
            bad = codes != int(FlightStatus.COMPLETED)
            if np.any(bad & (codes != int(FlightStatus.NONFINITE_STATE))):
                raise HierlinError("the batched hold met a time beyond its random force table (a bug of "
                                   "hierlin.envs: please report it)")
            return out, ~bad
        out, ok = np.empty_like(X), np.ones(len(X), dtype=bool)
        for i in range(len(X)):
            if self._single is not None:
                out[i], ok[i] = self._single(X[i], U[i], float(t[i]), float(span[i]), int(nsub[i]))
            else:
                out[i], ok[i] = self._python_hold(X[i], U[i], float(t[i]), float(span[i]) / int(nsub[i]),
                                                  int(nsub[i]))
        return out, ok

    def _python_hold(self, x, u, t, h, n_sub):
        """RK4 over one control period with u held: the sample-and-hold loop's Python hold
        (:func:`hierlin.sim.sampled.hold_interval`); (x, finite?)."""
        with np.errstate(over="ignore", invalid="ignore"):
            return hold_interval(held_rhs(self.plant, None), x, u, t, h, n_sub)

    def _monitors(self, t, x, u):
        """The Watch's monitors at one state (the controller's first, then the tension); a
        controller that refuses the state raises Stop, as in the sample-and-hold loop."""
        d = None
        if self.watch.controller_specs:
            try:
                d = self.controller.evaluate_fast(t, np.array(x, dtype=float))
            except SingularStateError as exc:  # the law refuses the true state: that ends the episode
                raise Stop(refusal_status(exc), t, x, str(exc)) from None
            except Exception as exc:  # noqa: BLE001 - a user's law or reference failed there
                raise Stop(Status.CONTROLLER_ERROR, t, x,
                           f"the controller raised {type(exc).__name__} at t = {t:.4f} s: {exc}") from None
        return self.watch.values(t, x, u, d)

    def _monitors_rows(self, T, X, U, rows):
        """The monitors (len(X), n_mon) at the rows ``rows`` (NaN elsewhere), and the Stop of
        each row whose controller refused its state (None elsewhere)."""
        out = np.full((len(X), self.n_mon), np.nan)
        stops = [None] * len(X)
        for i in rows:
            try:
                out[i] = self._monitors(float(T[i]), X[i], U[i])
            except Stop as stop:
                stops[i] = stop
        return out, stops

    def _flagged(self, g0, g1, gs, X):
        """Rows whose step may meet an event: a superset of what Watch.check_step reports (the
        Watch decides each of them)."""
        with np.errstate(all="ignore"):
            bad = np.zeros(len(X), dtype=bool)
            if g1.shape[1]:
                bad |= np.any(~np.isfinite(g1) | (g1 == 0) | (np.sign(g1) != np.sign(g0)), axis=1)
                if self.singular_margin:
                    bad |= np.any(np.abs(g1) < self.singular_margin * np.abs(gs) * (1 + 1e-9), axis=1)
            for c in self.watch.constraints:
                v = c.violation(X)
                bad |= ~np.isfinite(v) | (v > self.norm_tol * (1 - 1e-9))
        return bad

    # ------------------------------------------------------------------ the step
    def step(self, rows, A):
        """Step the episodes ``rows`` (an index array of running episodes) with actions ``A``
        (len(rows), 4), validated. Returns (obs, reward, terminated, truncated, status, message,
        u, tension, t)."""
        m = len(rows)
        k = self.k[rows]
        t, t_next = self.t_grid[k], self.t_grid[k + 1]
        x = self.X[rows]
        stops = [None] * m
        if self.mode == "fM":
            U = np.clip(A, self.u_low, self.u_high)
            U_nom = np.broadcast_to(self.u_hover, U.shape)
        elif self.mode == "rotors":
            U = wrench(np.clip(A, self.a_low, self.a_high), self.rotors[0])
            U_nom = np.broadcast_to(self.u_hover, U.shape)
        else:
            U_nom = np.empty((m, 4))
            for j in range(m):
                u, stop = held_control(self.controller, float(t[j]), x[j])
                U_nom[j] = self.u_hover if stop is not None else u
                stops[j] = stop
            U = np.clip(U_nom + self.res_scale * A, self.u_low, self.u_high)
        # the start of an episode: the Watch's start check (with the first input, as every loop)
        for j in np.flatnonzero(k == 0):
            if stops[j] is not None:
                continue
            i = rows[j]
            try:
                g = self._monitors(float(t[j]), x[j], U[j])
                stops[j] = self.watch.check_start(float(t[j]), x[j], g)
            except Stop as stop:
                stops[j] = stop
            if stops[j] is None:
                self.g_start[i] = self.watch.g_start
                self.g_prev[i] = g
        going = np.array([s is None for s in stops], dtype=bool)
        X_new = x.copy()
        if going.all():
            X_new, ok = self._hold(x, U, t, self.span[k], self.n_sub[k])
        elif going.any():
            g_idx = np.flatnonzero(going)
            X_new[g_idx], ok_g = self._hold(x[g_idx], U[g_idx], t[g_idx], self.span[k[g_idx]], self.n_sub[k[g_idx]])
            ok = np.ones(m, dtype=bool)
            ok[g_idx] = ok_g
        else:
            ok = np.ones(m, dtype=bool)
        for j in np.flatnonzero(going & ~ok):
            stops[j] = Stop(Status.SOLVER_FAILURE, t[j], x[j], f"the state became non-finite near t = {t_next[j]:.4f} s")
            X_new[j] = x[j]
        going &= ok
        # the observed state: the new one, or the last finite one where the step did not run
        stay = ~going
        X_obs = np.where(stay[:, None], x, X_new) if stay.any() else X_new
        k_obs = np.where(stay, k, k + 1)
        with np.errstate(all="ignore"):
            tension = np.asarray(self.plant.tension_unchecked(X_obs, U), dtype=float)
        if not self.watch.controller_specs:  # the tension alone: in NumPy over the rows
            G = tension[:, None]
        else:  # the controller's monitors too, state by state; a refusal ends the episode there
            G, refused = self._monitors_rows(t_next, X_obs, U, np.flatnonzero(going))
            for j in np.flatnonzero(going):
                if refused[j] is not None:
                    stops[j] = refused[j]
                    going[j] = False
        g_prev, g_start = self.g_prev[rows], self.g_start[rows]
        for j in np.flatnonzero(going & self._flagged(g_prev, G, g_start, X_new)):
            self.watch.g_start = g_start[j]
            stops[j] = self.watch.check_step(float(t[j]), float(t_next[j]), g_prev[j], G[j], X_new[j],
                                             where="control period")
        terminated = np.array([s is not None for s in stops], dtype=bool)
        obs = self.observe(X_obs, k_obs)
        with np.errstate(all="ignore"):
            W = self.reward
            e_p, e_v = obs[:, 25:28], obs[:, 28:31]
            du = (U - U_nom) / self.u_scale
            short = np.maximum(0.0, self.t_floor - tension) / self.t_floor
            cost = (W.position * np.sum(e_p * e_p, axis=1) + W.velocity * np.sum(e_v * e_v, axis=1)
                    + W.effort * np.sum(du * du, axis=1) + W.tension * short * short)
            cost = np.where(cost < COST_MAX, cost, COST_MAX)  # a diverging state (inf, NaN): the cap
            reward = -cost - W.termination * terminated
        # the bookkeeping
        self.X[rows] = X_obs
        self.k[rows] = k_obs
        self.g_prev[rows] = G
        truncated = ~terminated & (k_obs >= self.n_steps)
        status = [None] * m
        message = [""] * m
        for j in range(m):
            if stops[j] is not None:
                status[j], message[j] = stops[j].status, f"{stops[j].status.value}: {stops[j].message}"
            elif truncated[j]:
                status[j], message[j] = Status.COMPLETED, f"completed the episode to t = {self.t_end:g} s"
        self.ended[rows] = terminated | truncated
        t_obs = self.t_grid[k_obs]
        return obs, reward, terminated, truncated, status, message, U, tension, t_obs


def _options(mode, reference, controller, params, control_rate, t_end, f_max, M_max, residual_scale,
             reward, spread, max_substep, norm_tol, singular_margin, python_hold, nthreads, rotors=None):
    return dict(rotors=rotors, mode=mode, reference=reference, controller=controller, params=params, control_rate=control_rate,
                t_end=t_end, f_max=f_max, M_max=M_max, residual_scale=residual_scale,
                reward=RewardWeights() if reward is None else reward,
                spread=InitialSpread() if spread is None else spread, max_substep=max_substep,
                norm_tol=norm_tol, singular_margin=singular_margin, python_hold=python_hold, nthreads=nthreads)


def _spaces(core):
    obs = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float64)
    act = spaces.Box(core.a_low, core.a_high, dtype=np.float64)
    return obs, act


def _check_actions(core, action, n, vector):
    shape = (n, 4) if vector else (4,)
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"action must be numbers of shape {shape}; got action = {action!r}") from None
    if a.shape != shape:
        raise InvalidInputError(f"action must have shape {shape} (the action space's); got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"action must be finite; got action = {a.tolist()!r}; pass finite values "
                                "(the environment clips them to the action space)")
    return a.reshape(n, 4)


class QuadLoadEnv(gym.Env):
    """The quad-load as a Gymnasium environment (module docstring: actions, observation,
    reward, termination, seeding).

    Parameters
    ----------
    mode : {"fM", "residual"}
        The action: [f, M] in N, N m, or a residual in [-1, 1]^4 on a controller's input.
    reference : Reference, optional
        What to track (default ``Saddle(7.0)``; in ``"residual"`` mode the controller's).
    controller : str or controller, optional
        ``"residual"`` mode only: a :func:`hierlin.studies.factories.make_controller` name
        (default ``"hierarchical"``, built for the reference at ``control_rate``) or an object.
    params : QuadLoadParams, optional
        The vehicle (default Table 2).
    control_rate : float
        Hz (default 100); one step holds the input over 1 / control_rate s.
    t_end : float
        Episode length in s (default 7.0, one saddle period); truncation there.
    f_max : float, optional
        Thrust bound in N (default 3 (m_B + m_L) g).
    M_max : sequence of 3 floats
        Moment bounds in N m (default (0.1, 0.1, 0.05)).
    residual_scale : sequence of 4 floats
        ``"residual"`` mode: u = u_controller + residual_scale * a (default (0.5, 0.01, 0.01, 0.005)).
    rotors : (RotorLayout, RotorLimits), optional
        ``"rotors"`` mode: the layout whose allocation maps the four thrusts to [f, M] and their
        limits (default: the X layout, twice the hover thrust per rotor).
    reward : RewardWeights, optional
    spread : InitialSpread, optional
        The seeded initial states' distance from the reference's state.
    max_substep : float
        Largest RK4 substep in s (default 1 ms, as :class:`~hierlin.sim.conditions.SampleAndHold`).
    norm_tol, singular_margin : float
        As in :func:`hierlin.simulate` (defaults 1e-6).
    python_hold : bool
        Integrate in Python even where the C hold is available (the same numbers).
    render_mode : None
        No rendering (``hierlin animate`` draws runs).
    """

    metadata = {"render_modes": [], "render_fps": 100}

    def __init__(self, *, mode="fM", reference=None, controller=None, params=None, control_rate=100.0, t_end=7.0,
                 f_max=None, M_max=(0.1, 0.1, 0.05), residual_scale=(0.5, 0.01, 0.01, 0.005), reward=None,
                 spread=None, max_substep=1e-3, norm_tol=1e-6, singular_margin=1e-6, python_hold=False,
                 render_mode=None, rotors=None):
        if render_mode is not None:
            raise InvalidInputError(f"render_mode must be None (the environment does not render); got {render_mode!r}")
        self._core = _Episodes(1, vector=False, **_options(mode, reference, controller, params, control_rate, t_end,
                                                           f_max, M_max, residual_scale, reward, spread, max_substep,
                                                           norm_tol, singular_margin, python_hold, 1, rotors))
        self.observation_space, self.action_space = _spaces(self._core)
        self.metadata = dict(self.metadata, render_fps=self._core.rate)
        self.render_mode = None

    @property
    def plant(self):
        """The :class:`~hierlin.quadload.model.QuadLoad` flown."""
        return self._core.plant

    @property
    def reference(self):
        """The reference tracked."""
        return self._core.reference

    @property
    def controller(self):
        """The controller under the residual (None in ``"fM"`` mode)."""
        return self._core.controller

    @property
    def state(self) -> np.ndarray:
        """The current state (19,), a copy."""
        return self._core.X[0].copy()

    def reset(self, *, seed=None, options=None):
        """Start an episode.

        Parameters
        ----------
        seed : int, optional
            Seeds the environment's generator (the same seed: the same episode).
        options : dict, optional
            ``{"state": x0}``: start from this state (19,) instead of a drawn one.

        Returns
        -------
        (numpy.ndarray, dict)
            The observation (31,) and ``{"t": 0.0}``.
        """
        super().reset(seed=seed)
        core = self._core
        states = None
        if options:
            unknown = set(options) - {"state"}
            if unknown:
                raise InvalidInputError(f"options takes 'state' only; got {sorted(unknown)}")
            states = core.check_states(options["state"], "options['state']")
            if states.shape[0] != 1:
                raise InvalidInputError(f"options['state'] must be one state (19,); got shape {np.shape(options['state'])}")
        core.rngs[0] = self.np_random
        if hasattr(core.controller, "reset"):
            core.controller.reset()
        obs = core.start([0], states)
        return obs[0], {"t": 0.0}

    def step(self, action):
        """Hold ``action`` over one control period.

        Parameters
        ----------
        action : array_like, shape (4,)
            In the action space (clipped to it).

        Returns
        -------
        (observation, reward, terminated, truncated, info)
            ``info``: ``t`` (s), ``u`` (the input applied), ``tension`` (N, at the step's end),
            ``status`` (a Status at the episode's end, else None) and ``message``.
        """
        core = self._core
        if core.ended[0]:
            raise InvalidInputError("step() after the episode ended (or before the first reset()); call reset()")
        a = _check_actions(core, action, 1, False)
        obs, rew, term, trunc, status, message, U, tension, t = core.step(np.array([0]), a)
        info = {"t": float(t[0]), "u": U[0].copy(), "tension": float(tension[0]), "status": status[0],
                "message": message[0]}
        return obs[0], float(rew[0]), bool(term[0]), bool(trunc[0]), info


class QuadLoadVectorEnv(VectorEnv):
    """``num_envs`` quad-load environments in lockstep (Gymnasium's VectorEnv API), the holds in
    one call of the batched C hold, equal to ``num_envs`` :class:`QuadLoadEnv` step for step.

    Autoreset: ``AutoresetMode.NEXT_STEP`` (Gymnasium's default): the step after an
    environment's episode ended resets it (its action is ignored, its reward is 0, neither
    flag set, ``info["reset"]`` True there). ``reset(seed=s)`` seeds environment i with
    ``s + i`` (as ``SyncVectorEnv``), a list seeds each; ``seed=None`` keeps the generators.

    Parameters
    ----------
    num_envs : int
        The number of environments (>= 1).
    mode, reference, controller, params, control_rate, t_end, f_max, M_max, residual_scale, rotors : optional
        As :class:`QuadLoadEnv`; in ``"residual"`` mode the controller must be a static law
        (one object serves every environment).
    reward, spread, max_substep, norm_tol, singular_margin, python_hold, render_mode : optional
        As :class:`QuadLoadEnv`.
    nthreads : int
        OpenMP threads of the batched hold (default 1: on a shared machine a second thread
        that waits for its core slows the step down; docs/gym.md).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs, *, mode="fM", reference=None, controller=None, params=None, control_rate=100.0,
                 t_end=7.0, f_max=None, M_max=(0.1, 0.1, 0.05), residual_scale=(0.5, 0.01, 0.01, 0.005), reward=None,
                 spread=None, max_substep=1e-3, norm_tol=1e-6, singular_margin=1e-6, python_hold=False, nthreads=1,
                 render_mode=None, rotors=None):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise InvalidInputError(f"num_envs must be an integer >= 1; got num_envs = {num_envs!r}")
        if isinstance(nthreads, bool) or not isinstance(nthreads, (int, np.integer)) or nthreads < 1:
            raise InvalidInputError(f"nthreads must be an integer >= 1; got nthreads = {nthreads!r}")
        if render_mode is not None:
            raise InvalidInputError(f"render_mode must be None (the environment does not render); got {render_mode!r}")
        self._core = _Episodes(int(num_envs), vector=True,
                               **_options(mode, reference, controller, params, control_rate, t_end, f_max, M_max,
                                          residual_scale, reward, spread, max_substep, norm_tol, singular_margin,
                                          python_hold, int(nthreads), rotors))
        self.num_envs = int(num_envs)
        self.single_observation_space, self.single_action_space = _spaces(self._core)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = dict(self.metadata, render_fps=self._core.rate)
        self.render_mode = None
        self._all = np.arange(self.num_envs)

    @property
    def hold_kind(self) -> str:
        """Where the plant is integrated: ``"C (batched)"`` or ``"Python"``."""
        return self._core.hold_kind

    @property
    def states(self) -> np.ndarray:
        """The current states (num_envs, 19), a copy."""
        return self._core.X.copy()

    def reset(self, *, seed=None, options=None):
        """Start every environment's episode.

        Parameters
        ----------
        seed : int or list of int, optional
            Environment i gets ``seed + i`` (an int) or ``seed[i]`` (a list of num_envs).
        options : dict, optional
            ``{"state": X0}``: start from these states ((num_envs, 19), or one (19,) for all).

        Returns
        -------
        (numpy.ndarray, dict)
            Observations (num_envs, 31) and ``{"t": zeros, "_t": all True}``.
        """
        core, n = self._core, self.num_envs
        if seed is not None:
            seeds = [seed + i for i in range(n)] if isinstance(seed, (int, np.integer)) else list(seed)
            if len(seeds) != n or not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 0
                                          for s in seeds):
                raise InvalidInputError(f"seed must be a nonnegative int or a list of {n} nonnegative ints; got "
                                        f"seed = {seed!r}")
            self._np_random, self._np_random_seed = seeding.np_random(int(seeds[0]))
            for i, s in enumerate(seeds):
                core.rngs[i] = seeding.np_random(int(s))[0]
        for i in range(n):
            if core.rngs[i] is None:
                core.rngs[i] = seeding.np_random(None)[0]
        states = None
        if options:
            unknown = set(options) - {"state"}
            if unknown:
                raise InvalidInputError(f"options takes 'state' only; got {sorted(unknown)}")
            states = core.check_states(options["state"], "options['state']")
            if states.shape[0] == 1:
                states = np.repeat(states, n, axis=0)
            if states.shape[0] != n:
                raise InvalidInputError(f"options['state'] must be (19,) or ({n}, 19); got shape {states.shape}")
        obs = core.start(self._all, states)
        return obs, {"t": np.zeros(n), "_t": np.ones(n, dtype=bool)}

    def step(self, actions):
        """Step every environment (the ones whose episode ended last step are reset instead).

        Parameters
        ----------
        actions : array_like, shape (num_envs, 4)

        Returns
        -------
        (observations, rewards, terminations, truncations, infos)
            Arrays over the environments; ``infos``: ``t``, ``u``, ``tension``, ``reset``
            (all environments), ``status`` and ``message`` (object arrays, masked by
            ``_status``/``_message`` to the episodes that ended at this step).
        """
        core, n = self._core, self.num_envs
        if core.rngs[0] is None:
            raise InvalidInputError("step() before the first reset(); call reset()")
        A = _check_actions(core, actions, n, True)
        again = core.ended.copy()
        obs = np.empty((n, OBS_DIM))
        rew = np.zeros(n)
        term = np.zeros(n, dtype=bool)
        trunc = np.zeros(n, dtype=bool)
        U = np.zeros((n, 4))
        tension = np.full(n, np.nan)
        t = np.zeros(n)
        status = np.full(n, None, dtype=object)
        message = np.full(n, "", dtype=object)
        if again.any():
            rows = np.flatnonzero(again)
            obs[rows] = core.start(rows)
            run = np.flatnonzero(~again)
        else:
            run = self._all
        if len(run):
            o, r, te, tr, st, msg, u, ten, tt = core.step(run, A[run])
            obs[run], rew[run], term[run], trunc[run], U[run], tension[run], t[run] = o, r, te, tr, u, ten, tt
            ended = te | tr
            if ended.any():
                for j in np.flatnonzero(ended):
                    status[run[j]], message[run[j]] = st[j], msg[j]
        done = term | trunc
        infos = {"t": t, "_t": np.ones(n, dtype=bool), "u": U, "_u": ~again, "tension": tension,
                 "_tension": ~again, "reset": again, "_reset": np.ones(n, dtype=bool),
                 "status": status, "_status": done, "message": message, "_message": done}
        return obs, rew, term, trunc, infos


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="hierlin.envs:QuadLoadEnv",
                 vector_entry_point="hierlin.envs:QuadLoadVectorEnv")
