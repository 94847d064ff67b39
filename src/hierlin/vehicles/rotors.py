"""Rotors and motors of the quadrotor: the layout, the allocation between the four rotor thrusts
and u = [f, M1, M2, M3], per-rotor thrust limits with a saturation policy, and first-order
motor dynamics.

Body frame: x forward, y left, z up (the thrust f R e3 points along body +z). Rotor i sits at
``r_i = d (cos theta_i, sin theta_i, 0)`` with ``theta_i = theta_0 + i * 90 deg``, i = 0..3,
``theta_0 = 45 deg`` for the X layout and 0 for the + layout, and pushes ``t_i e3`` (N, t_i >= 0).
Its propeller spins with ``spin_i = +1`` counter-clockwise seen from above (about +z), -1
clockwise; the air's reaction on a counter-clockwise propeller turns the body clockwise, so
rotor i adds ``-spin_i kappa t_i`` to the yaw moment, ``kappa = k_m / k_f`` (m), the ratio of
the drag-torque coefficient to the thrust coefficient (``Q_i = k_m w_i^2``, ``t_i = k_f w_i^2``).
So ``u = A t`` with the allocation matrix::

    f  = sum_i t_i
    M1 = sum_i  d sin(theta_i) t_i        (r_i × t_i e3, x component)
    M2 = sum_i -d cos(theta_i) t_i        (y component)
    M3 = sum_i -spin_i kappa t_i

Defaults, for the paper's Table 2 vehicle (m_B = 0.2 kg, J_B = diag(2, 2, 4) 1e-3 kg m^2, load
0.1 kg): the radius of gyration sqrt(J_11 / m_B) = 0.1 m puts the vehicle between the
Crazyflie 2.0 (about 30 g, arm 46 mm, k_f = 2.3e-8 N/(rad/s)^2, k_m = 7.8e-11 N m/(rad/s)^2, so
kappa = 3.4e-3 m; the UPenn/rotorpy ``crazyflie_params``, from the Bitcraze thrust
measurements) and the AscTec Hummingbird (0.5 kg, arm 0.17 m, kappa = k_M / k_F = 1.5e-9 /
6.11e-8 = 0.0245 m; Michael, Mellinger, Lindsey, Kumar, "The GRASP multiple micro-UAV
testbed", IEEE RAM 2010). Hence: arm d = 0.1 m, kappa = 0.016 m (inside the 0.01-0.02 m of
small propellers), rotor thrust in [0, 1.5 x hover] with hover = (m_B + m_L) g / 4 = 0.736 N
(a thrust-to-weight ratio of 1.5 with the load), and a motor time constant
tau = 20 ms (small brushless motors respond in some 10-50 ms).

Saturation policy (:func:`saturate`): when the rotor thrusts ``A^-1 u`` leave [t_min, t_max],
**yaw yields first, then roll and pitch, then the total thrust**: (1) f is clipped to
[4 t_min, 4 t_max]; (2) with that f, roll/pitch (M1, M2) are kept if some yaw makes them
feasible, else scaled down along their own direction to the largest feasible fraction (the
tilt direction is kept); (3) the yaw moment is the feasible value closest to the command
given f, M1, M2 (so the yaw may be moved off its command, even off zero, where that lets
roll/pitch keep more: the yaw yields). Steps 1 and 3 are interval computations (each thrust is
affine in the scalar being chosen), step 2 a linear program in (fraction, yaw) solved exactly
in closed form (:func:`_largest_fraction`: the pairs of rows' yaw bounds), so the result is the achievable [f, M] closest to the command under this
priority.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hierlin.errors import InvalidInputError
from hierlin.quadload.params import QuadLoadParams
from hierlin._util import positive_number

__all__ = ["RotorLayout", "RotorLimits", "allocation", "rotor_thrusts", "wrench", "saturate",
           "motor_rates", "HOVER_TABLE2"]

#: Hover thrust of one rotor of the Table 2 vehicle with its load, (0.2 + 0.1) kg * 9.81 / 4, N.
HOVER_TABLE2 = (0.2 + 0.1) * 9.81 / 4


_positive = positive_number  # the project's check: a positive finite number, named in the error


@dataclass(frozen=True)
class RotorLayout:
    """Where the four rotors are and how they turn (see the module docstring).

    Parameters
    ----------
    config : {"x", "+"}
        X (rotors at 45, 135, 225, 315 deg from body x) or + (0, 90, 180, 270 deg).
    arm : float
        Distance d of each rotor from the centre of mass, m (default 0.1).
    kappa : float
        k_m / k_f, the drag-torque to thrust ratio, m (default 0.016).
    spins : tuple of 4 ints
        +1 counter-clockwise seen from above, -1 clockwise (default (1, -1, 1, -1): diagonal
        rotors turn alike).
    """

    config: str = "x"
    arm: float = 0.1
    kappa: float = 0.016
    spins: tuple = (1, -1, 1, -1)

    def __post_init__(self):
        if self.config not in ("x", "+"):
            raise InvalidInputError(f"config must be 'x' or '+'; got config = {self.config!r}")
        object.__setattr__(self, "arm", _positive("arm", self.arm))
        object.__setattr__(self, "kappa", _positive("kappa", self.kappa))
        s = tuple(self.spins) if isinstance(self.spins, (tuple, list)) else None
        if s is None or len(s) != 4 or any(v not in (1, -1) for v in s) or sum(s) != 0:
            raise InvalidInputError(f"spins must be 4 entries of +1 / -1, two of each (else yaw is coupled to "
                                    f"thrust); got spins = {self.spins!r}")
        object.__setattr__(self, "spins", tuple(int(v) for v in s))

    @classmethod
    def from_coefficients(cls, k_f: float, k_m: float, **kwargs) -> "RotorLayout":
        """A layout from the thrust coefficient k_f (N / (rad/s)^2) and the drag-torque
        coefficient k_m (N m / (rad/s)^2): kappa = k_m / k_f."""
        return cls(kappa=_positive("k_m", k_m) / _positive("k_f", k_f), **kwargs)

    def thrusts(self, u) -> np.ndarray:
        """The rotor thrusts t = A^-1 u of inputs u (4,) or (N, 4) (:func:`rotor_thrusts`; a new
        array). The flight envelope (:mod:`hierlin.quadload.envelope`) reads a layout by it."""
        return rotor_thrusts(u, self)

    @property
    def angles(self) -> np.ndarray:
        """theta_i in rad."""
        base = math.pi / 4 if self.config == "x" else 0.0
        return base + np.arange(4) * (math.pi / 2)

    @property
    def positions(self) -> np.ndarray:
        """Rotor positions in the body frame, (4, 3), m."""
        th = self.angles
        return np.stack([self.arm * np.cos(th), self.arm * np.sin(th), np.zeros(4)], axis=1)


def allocation(layout: RotorLayout) -> tuple[np.ndarray, np.ndarray]:
    """The allocation matrix A (4, 4), u = A t, and its inverse, t = A^-1 u.

    Parameters
    ----------
    layout : RotorLayout

    Returns
    -------
    (A, A_inv) : tuple of numpy.ndarray
    """
    if not isinstance(layout, RotorLayout):
        raise InvalidInputError(f"layout must be a RotorLayout; got {layout!r}")
    th = layout.angles
    A = np.array([np.ones(4), layout.arm * np.sin(th), -layout.arm * np.cos(th),
                  -layout.kappa * np.asarray(layout.spins, dtype=float)])
    return A, np.linalg.inv(A)


def rotor_thrusts(u, layout: RotorLayout) -> np.ndarray:
    """t = A^-1 u for u (4,) or (N, 4) (a new array)."""
    _, Ai = allocation(layout)
    return np.asarray(u, dtype=float) @ Ai.T


def wrench(t, layout: RotorLayout) -> np.ndarray:
    """u = A t for rotor thrusts t (4,) or (N, 4) (a new array)."""
    A, _ = allocation(layout)
    return np.asarray(t, dtype=float) @ A.T


@dataclass(frozen=True)
class RotorLimits:
    """Per-rotor thrust limits: t_min <= t_i <= t_max.

    Parameters
    ----------
    t_max : float
        N (default 1.5 x the Table 2 hover thrust per rotor, :data:`HOVER_TABLE2`: 1.104 N).
    t_min : float
        N (default 0).
    """

    t_max: float = 1.5 * HOVER_TABLE2
    t_min: float = 0.0

    def __post_init__(self):
        for name in ("t_max", "t_min"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise InvalidInputError(f"{name} must be a finite thrust in N; got {name} = {v!r}")
        if not self.t_max > self.t_min >= 0:
            raise InvalidInputError(f"rotor limits need t_max > t_min >= 0 (N); got t_min = {self.t_min!r}, "
                                    f"t_max = {self.t_max!r}")
        object.__setattr__(self, "t_max", float(self.t_max))
        object.__setattr__(self, "t_min", float(self.t_min))

    @classmethod
    def from_hover(cls, params=None, ratio: float = 1.5, t_min: float = 0.0) -> "RotorLimits":
        """t_max = ratio x the hover thrust per rotor, (m_B + m_L) g / 4, of ``params``
        (default Table 2)."""
        P = params or QuadLoadParams()
        ratio = _positive("ratio", ratio)
        if ratio <= 1.0:
            raise InvalidInputError(f"ratio must be above 1: at ratio = {ratio:g} the four rotors together give at "
                                    f"most {ratio:g} x the hover thrust and cannot hold the vehicle up (typical: 1.5-3)")
        return cls(t_max=ratio * P.m_total * P.g / 4, t_min=t_min)


def _interval(c, d, lo, hi):
    """[a, b] of the scalar s with lo <= c + d s <= hi for every entry (c, d arrays); None when
    empty."""
    a, b = -math.inf, math.inf
    for ci, di in zip(c.tolist(), d.tolist()):
        if abs(di) < 1e-15:
            if ci < lo - 1e-12 or ci > hi + 1e-12:
                return None
            continue
        s1, s2 = (lo - ci) / di, (hi - ci) / di
        a, b = max(a, min(s1, s2)), min(b, max(s1, s2))
    return (a, b) if a <= b + 1e-15 else None


def saturate(u, layout: RotorLayout, limits: RotorLimits) -> np.ndarray:
    """The achievable [f, M1, M2, M3] closest to ``u`` under the priority thrust, then roll and
    pitch, then yaw (yaw yields first; see the module docstring).

    Parameters
    ----------
    u : array_like, shape (4,)
        Commanded [f, M1, M2, M3] in N and N m.
    layout : RotorLayout
    limits : RotorLimits

    Returns
    -------
    numpy.ndarray, shape (4,)
        u itself (a copy) when its rotor thrusts are within the limits.
    """
    u = np.array(u, dtype=float)
    if u.shape != (4,) or not np.all(np.isfinite(u)):
        raise InvalidInputError(f"u must be 4 finite numbers [f, M1, M2, M3]; got {u!r}")
    _, Ai = allocation(layout)
    lo, hi = limits.t_min, limits.t_max
    t = Ai @ u
    if np.all(t >= lo) and np.all(t <= hi):
        return u
    f = min(max(u[0], 4 * lo), 4 * hi)
    base = Ai[:, 0] * f
    # roll/pitch: the largest fraction s in [0, 1] of (M1, M2) for which some yaw is feasible
    # (the feasible set in (s, M3) is a convex polygon; s = 0 is in it since f is clipped)
    rp = Ai[:, 1] * u[1] + Ai[:, 2] * u[2]
    s = _largest_fraction(base, rp, Ai[:, 3], lo, hi)
    c = base + s * rp
    iv = _interval(c, Ai[:, 3], lo, hi)
    M3 = 0.0 if iv is None else min(max(u[3], iv[0]), iv[1])
    return np.array([f, s * u[1], s * u[2], M3])


def _largest_fraction(base, rp, yaw, lo, hi) -> float:
    """max s in [0, 1] such that lo <= base + s rp + m yaw <= hi for some m: a linear program
    in (s, m) solved exactly. For s given, row i bounds m to [lower_i(s), upper_i(s)], both
    affine in s; some m exists iff lower_i(s) <= upper_j(s) for every pair (i, j), each a
    bound s <= -c / g where its slope g is positive (s = 0 is feasible: f is clipped). A row
    without yaw (|yaw_i| < 1e-15) bounds s itself. The compiled flight (``fl_largest_fraction``
    in ``hierlin/codegen/plant.c``) performs these operations in this order."""
    if _interval(base + rp, yaw, lo, hi) is not None:
        return 1.0
    b, r, y = base.tolist(), rp.tolist(), yaw.tolist()
    s = 1.0
    la, lb, ua, ub = [], [], [], []
    for i in range(4):
        if abs(y[i]) < 1e-15:  # lo <= b_i + s r_i <= hi
            if r[i] > 0.0:
                s = min(s, (hi - b[i]) / r[i])
            elif r[i] < 0.0:
                s = min(s, (lo - b[i]) / r[i])
            continue
        e1, e2, g = (lo - b[i]) / y[i], (hi - b[i]) / y[i], -r[i] / y[i]
        lo_i, hi_i = (e1, e2) if y[i] > 0.0 else (e2, e1)
        la.append(lo_i), lb.append(g), ua.append(hi_i), ub.append(g)
    for i in range(len(la)):
        for j in range(len(ua)):
            g = lb[i] - ub[j]
            if g > 0.0:
                s = min(s, -(la[i] - ua[j]) / g)
    return max(s, 0.0)


def motor_rates(thrust, command, tau: float) -> np.ndarray:
    """First-order motor dynamics, t_i' = (cmd_i - t_i) / tau (N/s), tau in s."""
    return (np.asarray(command, dtype=float) - np.asarray(thrust, dtype=float)) / tau
