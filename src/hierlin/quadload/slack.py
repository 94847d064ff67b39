"""A cable that can go slack: the hybrid plant :class:`SlackCableQuadLoad`.

Two modes.

* **Taut**: Sreenath's model, eqs. (1)-(7), exactly as :class:`~hierlin.quadload.model.QuadLoad`
  (the class inherits it), on the 19-state ``[q, Omega_B, x_L, v_L, p, omega]``. Valid while the
  tension ``T(x, u) = m_L (m_B l |p'|^2 - (p, f R e3)) / (m_B + m_L)`` is positive.
* **Slack**: the two bodies are free. The drone is a rigid body under its thrust and weight,
  ``m_B v_B' = f R e3 - m_B g e3`` with eqs. (5)-(6) for the attitude; the load is ballistic,
  ``v_L' = -g e3``; the cable length bounds the distance, ``|x_L - x_B| < l``.

Both modes live in one **free state** of 19 numbers, ``y = [q, Omega_B, x_B, v_B, x_L, v_L]``
(:data:`FREE_SLICES`; no cable coordinates), with the conversions :meth:`SlackCableQuadLoad.to_free`
(taut -> free: ``x_B = x_L - l p``, ``v_B = v_L - l omega x p``, eq. 7) and
:meth:`SlackCableQuadLoad.to_taut` (free -> taut: ``p = (x_L - x_B) / |x_L - x_B|``,
``omega = p x (v_L - v_B) / |x_L - x_B|``, the relative velocity's part perpendicular to the
cable; its part along the cable is what the taut coordinates cannot hold).

Events (located in time by the loop, :func:`hierlin.sim.slack.simulate_slack`):

* taut -> slack when the tension reaches zero, decreasing (:meth:`tension`);
* slack -> taut when the distance reaches l while separating (:meth:`separation`, zero at
  ``|x_L - x_B| = l``, increasing).

**The re-tautening impulse** (:meth:`snap`): an impulse ``j`` along the cable direction ``n``,
equal and opposite on the two bodies (``-j n`` on the load, ``+j n`` on the drone), inelastic
with restitution coefficient ``e`` in [0, 1]: with the relative velocity along the cable
``w = (v_L - v_B, n) > 0`` and the reduced mass ``mu = m_B m_L / (m_B + m_L)``,
``j = (1 + e) mu w``, after which the relative velocity along the cable is ``-e w``. Linear
momentum ``m_B v_B + m_L v_L`` is unchanged; the kinetic energy lost is
``mu (1 - e^2) w^2 / 2``. With e = 0 the cable stays taut (the motion goes on in the taut
coordinates); with e > 0 the load bounces back and the cable is slack again at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hierlin.errors import InvalidInputError
from hierlin.quadload.model import PlantCForm, QuadLoad, rigid_body_drift
from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.state import OMEGA_B, QUAT, normalize_state, quat_to_rot

__all__ = ["SlackCableQuadLoad", "Transition", "FREE_SLICES", "FREE_DIM", "FREE_STATE_NAMES", "FREE_QUAT",
           "FREE_OMEGA_B", "FREE_X_B", "FREE_V_B", "FREE_X_L", "FREE_V_L"]

#: Where each part of the free state y lives (both modes; world frame except Omega_B): q and
#: Omega_B where the taut state has them, then the two bodies' positions and velocities.
FREE_QUAT, FREE_OMEGA_B = QUAT, OMEGA_B
FREE_X_B = slice(7, 10)
FREE_V_B = slice(10, 13)
FREE_X_L = slice(13, 16)
FREE_V_L = slice(16, 19)
FREE_SLICES = {"q": FREE_QUAT, "Omega_B": FREE_OMEGA_B, "x_B": FREE_X_B, "v_B": FREE_V_B, "x_L": FREE_X_L,
               "v_L": FREE_V_L}
FREE_DIM = 19
FREE_STATE_NAMES = ("q0", "q1", "q2", "q3", "Omega_B1", "Omega_B2", "Omega_B3",
                    "x_B1", "x_B2", "x_B3", "v_B1", "v_B2", "v_B3",
                    "x_L1", "x_L2", "x_L3", "v_L1", "v_L2", "v_L3")


@dataclass(frozen=True)
class Transition:
    """One change of mode, as the plant records it.

    Attributes
    ----------
    t : float
        Time of the event in s (located by root finding).
    kind : str
        ``"slack"`` (the tension reached zero), ``"taut"`` (the distance reached l; an impulse
        with e = 0 or one after which the cable holds) or ``"bounce"`` (the distance reached l,
        the impulse with e > 0 sent the load back: slack again).
    impulse : float
        Magnitude j of the impulse along the cable in N s (0 for ``"slack"``).
    v_along : float
        Relative velocity (v_L - v_B, n) along the cable before the impulse in m/s (0 for
        ``"slack"``).
    restitution : float
        The coefficient the impulse applied (the plant's, or 0 for a bounce slower than its
        ``capture_speed``).
    energy_lost : float
        Kinetic energy before minus after the impulse in J, from the velocities.
    energy_predicted : float
        The impulse's prediction mu (1 - e^2) v_along^2 / 2 in J.
    momentum_before, momentum_after : tuple of 3 floats
        Linear momentum m_B v_B + m_L v_L in kg m/s just before and just after.
    """

    t: float
    kind: str
    impulse: float = 0.0
    v_along: float = 0.0
    restitution: float = 0.0
    energy_lost: float = 0.0
    energy_predicted: float = 0.0
    momentum_before: tuple = (0.0, 0.0, 0.0)
    momentum_after: tuple = (0.0, 0.0, 0.0)

    def momentum_error(self) -> float:
        """|P_after - P_before| / max(|P_before|, 1e-300): relative change of momentum."""
        a, b = np.array(self.momentum_after), np.array(self.momentum_before)
        return float(np.linalg.norm(a - b) / max(float(np.linalg.norm(b)), 1e-300))


class SlackCableQuadLoad(QuadLoad):
    """The quad-load whose cable may go slack (see the module docstring).

    In the taut mode it *is* :class:`~hierlin.quadload.model.QuadLoad` (same methods, same
    numbers); the slack mode, the conversions and the impulse are its own. Fly it with
    :func:`hierlin.sim.slack.simulate_slack` (``hl.simulate`` routes there).

    Parameters
    ----------
    params : QuadLoadParams, optional
        The vehicle (default: Table 2).
    restitution : float
        The coefficient e in [0, 1] of the re-tautening impulse (default 0: perfectly
        inelastic, the cable stays taut after it).
    capture_speed : float or None
        A bounce that would send the load back slower than this (e w < capture_speed, in m/s)
        is made inelastic instead: the cable holds. Without it the bounces of an e > 0 cable
        under a steady pull, like a bouncing ball's, pile up without end in a finite time
        (Zeno), one per substep. Default None: ``g * substep`` in
        :func:`~hierlin.sim.slack.simulate_slack` (the speed a pull of about g builds in one
        substep: a bounce it undoes within a substep is a resting cable), 0 in :meth:`snap`.
        0 disables it.

    Examples
    --------
    >>> import hierlin as hl
    >>> from hierlin.quadload.slack import SlackCableQuadLoad
    >>> plant = SlackCableQuadLoad()
    >>> y = plant.to_free(hl.paper_initial_state())
    >>> plant.separation(y)
    0.0
    """

    #: It switches between modes (the cable taut or slack): ``hl.simulate`` hands it to the
    #: hybrid loop, :func:`~hierlin.sim.slack.simulate_slack` (the Plant contract's ``hybrid``).
    hybrid = True

    def __init__(self, params: QuadLoadParams | None = None, *, restitution: float = 0.0,
                 capture_speed: float | None = None):
        super().__init__(params)
        if capture_speed is not None and (
                isinstance(capture_speed, bool) or not isinstance(capture_speed, (int, float))
                or not (math.isfinite(capture_speed) and capture_speed >= 0)):
            raise InvalidInputError(f"capture_speed must be None or a speed >= 0 in m/s; got "
                                    f"capture_speed={capture_speed!r}")
        self.capture_speed = None if capture_speed is None else float(capture_speed)
        if isinstance(restitution, bool) or not isinstance(restitution, (int, float)) \
                or not (0.0 <= float(restitution) <= 1.0):
            raise InvalidInputError(f"restitution must be a number in [0, 1] (0: inelastic, 1: elastic); "
                                    f"got restitution={restitution!r}")
        self.restitution = float(restitution)
        P = self.params
        self._J = P.J
        self._Jinv = np.linalg.inv(P.J)
        self.reduced_mass = P.m_B * P.m_L / P.m_total

    def __repr__(self):
        return (f"SlackCableQuadLoad({self.params!r}, restitution={self.restitution!r}, "
                f"capture_speed={self.capture_speed!r})")

    def taut_c_form(self) -> PlantCForm | None:
        """The C form of the taut mode (:class:`~hierlin.quadload.model.PlantCForm`): taut, this
        plant *is* the quad-load of its parameters, so the hybrid loop holds its taut stretches
        in C (the held loops' own hold); None for a subclass, whose taut physics the
        C does not know. (:meth:`c_form` stays None: the hybrid plant as a whole has no C form.)"""
        return PlantCForm(self.params) if type(self) is SlackCableQuadLoad else None

    # ------------------------------------------------------------------ conversions
    def to_free(self, x) -> np.ndarray:
        """The free state [q, Omega_B, x_B, v_B, x_L, v_L] of a taut state (eq. 7 and its
        derivative: x_B = x_L - l p, v_B = v_L - l omega x p).

        Parameters
        ----------
        x : array_like, shape (19,)
            Taut state [q, Omega_B, x_L, v_L, p, omega] (validated).

        Returns
        -------
        numpy.ndarray, shape (19,)
        """
        x = self.validate_state(x)
        if x.ndim != 1:
            raise InvalidInputError(f"x must be one state of shape (19,); got shape {x.shape}")
        return self.to_free_unchecked(x)

    def to_free_unchecked(self, x: np.ndarray, distance: float | None = None, rate: float = 0.0) -> np.ndarray:
        """The free state of taut coordinates x; with ``distance`` (r = |x_L - x_B| in m) and
        ``rate`` (r' = (v_L - v_B, p) in m/s) that of a slack cable's coordinates:
        x_B = x_L - r p, v_B = v_L - r omega x p - r' p (the inverse of :meth:`to_taut` with the
        two numbers it drops; without them r = l, r' = 0, eq. 7)."""
        r = self.params.l if distance is None else distance
        p, w = x[13:16], x[16:19]
        y = np.empty(19)
        y[0:7] = x[0:7]
        y[7:10] = x[7:10] - r * p
        y[10:13] = x[10:13] - r * np.cross(w, p)
        if distance is not None:
            y[10:13] -= rate * p
        y[13:16] = x[7:10]
        y[16:19] = x[10:13]
        return y

    def to_taut(self, y) -> np.ndarray:
        """The taut coordinates of a free state: p the unit direction from the drone to the load,
        omega = p x (v_L - v_B) / |x_L - x_B| (so p' = omega x p is the direction's rate); the
        relative velocity along p is dropped (it is zero on a taut cable). x_L and v_L are
        kept; the drone's position implied by eq. (7) is x_L - l p, which is the true one when
        |x_L - x_B| = l.

        Parameters
        ----------
        y : array_like, shape (19,)
            Free state [q, Omega_B, x_B, v_B, x_L, v_L].

        Returns
        -------
        numpy.ndarray, shape (19,)
            [q, Omega_B, x_L, v_L, p, omega], q normalized.
        """
        y = self.validate_free_state(y)
        return self.to_taut_unchecked(y)

    def to_taut_unchecked(self, y: np.ndarray) -> np.ndarray:
        """:meth:`to_taut` of a free state already checked (the loops' hot path); refuses only
        a free state with the drone and the load at one point."""
        d = y[13:16] - y[7:10]
        r = math.sqrt(float(d @ d))
        if not r > 0:
            raise InvalidInputError("to_taut: the drone and the load are at one point; the cable direction is "
                                    f"undefined (x_B = x_L = {y[7:10].tolist()})")
        p = d / r
        vrel = y[16:19] - y[10:13]
        w = np.cross(p, vrel - (vrel @ p) * p) / r
        x = np.concatenate([y[0:7], y[13:16], y[16:19], p, w])
        return normalize_state(x)

    def validate_free_state(self, y, name: str = "y") -> np.ndarray:
        """A float64 copy of a free state [q, Omega_B, x_B, v_B, x_L, v_L] (19,), finite with a
        unit quaternion; else an :class:`~hierlin.errors.InvalidInputError` naming ``name``."""
        y = np.array(y, dtype=float)
        if y.shape != (FREE_DIM,) or not np.all(np.isfinite(y)):
            raise InvalidInputError(f"{name} must be a finite free state [q, Omega_B, x_B, v_B, x_L, v_L] of "
                                    f"shape (19,); got shape {y.shape}")
        nq = float(np.linalg.norm(y[0:4]))
        if abs(nq - 1.0) > 1e-6:
            raise InvalidInputError(f"{name}[0:4] must be a unit quaternion; got norm {nq:.9g}: normalize it")
        return y

    # ------------------------------------------------------------------ slack mode
    def free_dynamics(self, y, u) -> np.ndarray:
        """y' in the slack mode: the drone a free rigid body (thrust f R e3, weight, moments M),
        the load ballistic.

        Parameters
        ----------
        y : array_like, shape (19,)
            Free state [q, Omega_B, x_B, v_B, x_L, v_L].
        u : array_like, shape (4,)
            [f, M1, M2, M3] in N and N m.

        Returns
        -------
        numpy.ndarray, shape (19,)
        """
        y = self.validate_free_state(y)
        u = np.array(u, dtype=float)
        if u.shape != (4,) or not np.all(np.isfinite(u)):
            raise InvalidInputError(f"u must be 4 finite numbers [f, M1, M2, M3]; got {u!r}")
        return self.free_dynamics_unchecked(y, u)

    def free_dynamics_unchecked(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`free_dynamics` without validation (the loop's hot path)."""
        P = self.params
        q0, q1, q2, q3, W1, W2, W3 = y[0:7].tolist()
        f, M1, M2, M3 = u.tolist()
        qdot, Wdot = rigid_body_drift(q0, q1, q2, q3, [W1, W2, W3], self._J, self._Jinv)
        Ji = self._Jinv
        Wdot = [Wdot[i] + Ji[i, 0] * M1 + Ji[i, 1] * M2 + Ji[i, 2] * M3 for i in range(3)]
        R = quat_to_rot(q0, q1, q2, q3)
        a = f / P.m_B
        vB = y[10:13].tolist()
        vL = y[16:19].tolist()
        return np.array(qdot + Wdot + vB + [a * R[0][2], a * R[1][2], a * R[2][2] - P.g]
                        + vL + [0.0, 0.0, -P.g], dtype=float)

    def free_force_terms(self, y: np.ndarray, F_L, F_B) -> np.ndarray:
        """Change of y' in the slack mode caused by external forces F_L on the load and F_B on
        the drone (N, world frame): F_B / m_B on v_B', F_L / m_L on v_L' (the bodies are free;
        :meth:`force_terms` is the taut mode's).

        Parameters
        ----------
        y : numpy.ndarray, shape (19,)
            Free state (not read: the forces enter linearly).
        F_L, F_B : array_like, shape (3,)

        Returns
        -------
        numpy.ndarray, shape (19,)
        """
        P = self.params
        out = np.zeros(19)
        out[10:13] = np.asarray(F_B, dtype=float) / P.m_B
        out[16:19] = np.asarray(F_L, dtype=float) / P.m_L
        return out

    def separation(self, y) -> float:
        """|x_L - x_B| - l in m: negative while the cable is slack, zero when it is taut."""
        y = np.asarray(y, dtype=float)
        d = y[13:16] - y[7:10]
        return float(math.sqrt(float(d @ d)) - self.params.l)

    def separation_rate(self, y) -> float:
        """(v_L - v_B, n) in m/s with n = (x_L - x_B) / |x_L - x_B|: positive while separating."""
        y = np.asarray(y, dtype=float)
        d = y[13:16] - y[7:10]
        return float((y[16:19] - y[10:13]) @ d / math.sqrt(float(d @ d)))

    def momentum(self, y) -> np.ndarray:
        """Linear momentum m_B v_B + m_L v_L of a free state in kg m/s."""
        P = self.params
        y = np.asarray(y, dtype=float)
        return P.m_B * y[10:13] + P.m_L * y[16:19]

    def energy(self, y) -> float:
        """Total mechanical energy of a free state in J: translational and rotational kinetic
        energy plus the potential energy m g z of both bodies."""
        P = self.params
        y = np.asarray(y, dtype=float)
        W = y[4:7]
        return float(self.kinetic_energy(y) + 0.5 * W @ (self._J @ W) + P.m_B * P.g * y[9] + P.m_L * P.g * y[15])

    def kinetic_energy(self, y) -> float:
        """Translational kinetic energy 1/2 (m_B |v_B|^2 + m_L |v_L|^2) in J (what an impulse
        between the bodies changes)."""
        P = self.params
        y = np.asarray(y, dtype=float)
        return float(0.5 * P.m_B * (y[10:13] @ y[10:13]) + 0.5 * P.m_L * (y[16:19] @ y[16:19]))

    def snap(self, y, t: float = math.nan):
        """The re-tautening impulse at a free state where the distance has reached l.

        Parameters
        ----------
        y : array_like, shape (19,)
            Free state with the bodies separating along the cable ((v_L - v_B, n) >= 0).
        t : float
            Time, for the record.

        Returns
        -------
        y_after : numpy.ndarray, shape (19,)
            The free state just after (positions and attitude unchanged).
        transition : Transition
            kind ``"taut"`` for e = 0 (or a bounce slower than ``capture_speed``),
            ``"bounce"`` for e > 0; impulse, energy lost and its prediction, momentum before and
            after.
        """
        y = self.validate_free_state(y)
        d = y[13:16] - y[7:10]
        w = float((y[16:19] - y[10:13]) @ d) / math.sqrt(float(d @ d))
        if w < 0:
            raise InvalidInputError(f"snap: the bodies approach each other along the cable "
                                    f"((v_L - v_B, n) = {w:.3e} m/s < 0); the impulse acts only when they separate")
        return self.snap_unchecked(y, t, self.capture_speed or 0.0)

    def snap_unchecked(self, y: np.ndarray, t: float, capture_speed: float):
        """:meth:`snap` without validation; a relative velocity along the cable below zero (a
        located touch at rounding level) is taken as zero (no impulse)."""
        P = self.params
        d = y[13:16] - y[7:10]
        n = d / math.sqrt(float(d @ d))
        w = max(float((y[16:19] - y[10:13]) @ n), 0.0)
        e = self.restitution if self.restitution * w >= capture_speed else 0.0
        mu = self.reduced_mass
        j = (1.0 + e) * mu * w
        out = y.copy()
        out[16:19] = y[16:19] - (j / P.m_L) * n
        out[10:13] = y[10:13] + (j / P.m_B) * n
        P0, P1 = self.momentum(y), self.momentum(out)
        tr = Transition(t=float(t), kind="bounce" if e > 0 else "taut", impulse=j, v_along=w, restitution=e,
                        energy_lost=self.kinetic_energy(y) - self.kinetic_energy(out),
                        energy_predicted=0.5 * mu * (1.0 - e * e) * w * w,
                        momentum_before=tuple(P0.tolist()), momentum_after=tuple(P1.tolist()))
        return out, tr
