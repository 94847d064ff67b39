"""The differential-flatness map of the quadrotor with a suspended load (paper ref. [6]).

From the flat outputs — the load position x_L with its derivatives up to order 6 and the yaw
psi with its derivatives up to order 2 — to the full 19-dimensional state and the input
u = [f, M]::

    A      = x_L'' + g e3                 (load acceleration plus gravity; N1 = A_z)
    p      = -A / ‖A‖,  T = m_L ‖A‖        (eq. 2: a_L + g e3 = tau p, tau = -T / m_L)
    x_B    = x_L - l p                    (eq. 7)
    f R e3 = m_B (x_B'' + g e3) + m_L A   (Newton for the drone, the cable pulling along p)
    b3 = R e3 = f R e3 / f,  f = ‖f R e3‖
    b1 = n × b3 / ‖n × b3‖, n = (-sin psi, cos psi, 0);  b2 = b3 × b1;  R = [b1 b2 b3]
         (so that psi is the Z-Y-X yaw of R whenever R(3,3) > 0)
    Omega_B = vee(R^T R'),  M = J_B Omega_B' + Omega_B × J_B Omega_B      (eqs. 5, 6)
    omega = p × p'                        (p' = omega × p with (p, omega) = 0)

All time derivatives are propagated exactly with truncated Taylor series ("jets"), so there is
no numerical differentiation. The map is singular, and :class:`~hierlin.errors.SingularStateError`
is raised, where

* ‖A‖ = 0: free fall (the load accelerates at -g e3, the cable is slack: T = 0);
* ‖f R e3‖ = 0: zero thrust, the attitude is undefined;
* n × b3 = 0 or b3_z = 0 (R(3,3) = 0): thrust in the horizontal plane, where the Z-Y-X yaw is
  undefined (gimbal lock).

The quaternion is returned with q0 >= 0 (q and -q are the same attitude).

The map itself (:func:`flat_map`) is written once, on jets whose coefficients are floats,
arrays or SymEngine expressions: :func:`flat_to_state` evaluates it on numbers (and checks the
singular conditions), :mod:`hierlin.codegen.baseline_kernel` on symbols (and prints it to C).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import symengine as se

from hierlin.errors import InvalidInputError, SingularStateError
from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.state import rot_to_quat
from hierlin.quadload.state import validate_state, yaw_of_quat

__all__ = ["Jet", "FlatJets", "FlatState", "flat_map", "flat_to_state", "flat_reference", "reference_state", "state_to_flat"]

#: np.sum without its wrapper (np.sum(a, axis) is np.add.reduce(a, axis) for arrays): the jets'
#: products call it per coefficient.
_sum = np.add.reduce

#: Relative size below which a norm is treated as zero by the flatness map.
SINGULAR_EPS = 1e-9


class Jet:
    """A truncated Taylor series c_0 + c_1 s + ... + c_K s^K, batched: ``c`` has shape
    ``(..., K + 1)`` with c_k = (k-th derivative) / k!.

    Supports +, -, *, / with jets and numbers, :meth:`sqrt`, :meth:`derivative`. The
    coefficients are float64, or SymEngine expressions (an object array) for the symbolic map.
    """

    __slots__ = ("c",)

    def __init__(self, c):
        self.c = _coefficients(c)

    @classmethod
    def from_derivatives(cls, d) -> "Jet":
        """From derivatives d[..., k] = value^(k)."""
        d = _coefficients(d)
        K = d.shape[-1] - 1
        return cls(d / _factorials(K))

    @property
    def order(self) -> int:
        return self.c.shape[-1] - 1

    def derivatives(self) -> np.ndarray:
        """d[..., k] = value^(k)."""
        K = self.order
        return self.c * _factorials(K)

    def value(self) -> np.ndarray:
        return self.c[..., 0]

    def truncate(self, order: int) -> "Jet":
        return Jet(self.c[..., : order + 1])

    def derivative(self) -> "Jet":
        """The jet of the time derivative (one order less)."""
        k = np.arange(1, self.order + 1)
        return Jet(self.c[..., 1:] * k)

    def _coerce(self, other):
        if isinstance(other, Jet):
            K = min(self.order, other.order)
            return self.c[..., : K + 1], other.c[..., : K + 1]
        c = np.zeros_like(self.c)
        c[..., 0] = other
        return self.c, c

    def __add__(self, other):
        a, b = self._coerce(other)
        return Jet(a + b)

    __radd__ = __add__

    def __sub__(self, other):
        a, b = self._coerce(other)
        return Jet(a - b)

    def __rsub__(self, other):
        a, b = self._coerce(other)
        return Jet(b - a)

    def __neg__(self):
        return Jet(-self.c)

    def __mul__(self, other):
        if not isinstance(other, Jet):
            return Jet(self.c * _coefficients(other)[..., None])
        a, b = self._coerce(other)
        K = a.shape[-1] - 1
        out = np.zeros(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
        for k in range(K + 1):
            out[..., k] = _sum(a[..., : k + 1] * b[..., k::-1], axis=-1)
        return Jet(out)

    __rmul__ = __mul__

    def __truediv__(self, other):
        if not isinstance(other, Jet):
            return Jet(self.c / _coefficients(other)[..., None])
        a, b = self._coerce(other)
        K = a.shape[-1] - 1
        out = np.zeros(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
        for k in range(K + 1):
            acc = a[..., k] - _sum(b[..., 1:k + 1] * out[..., k - 1::-1][..., :k], axis=-1) if k else a[..., 0]
            out[..., k] = acc / b[..., 0]
        return Jet(out)

    def __rtruediv__(self, other):
        one = np.zeros_like(self.c)
        one[..., 0] = other
        return Jet(one) / self

    def sqrt(self) -> "Jet":
        a = self.c
        K = self.order
        out = np.zeros_like(a)
        out[..., 0] = _elementwise(np.sqrt, se.sqrt, a[..., 0])
        for k in range(1, K + 1):
            acc = a[..., k] - _sum(out[..., 1:k] * out[..., k - 1:0:-1], axis=-1)
            out[..., k] = acc / (2 * out[..., 0])
        return Jet(out)

    def cos_sin(self):
        """(cos, sin) of this jet: k c_k = -sum_j j a_j s_(k-j), k s_k = sum_j j a_j c_(k-j)."""
        a = self.c
        K = self.order
        c = np.zeros_like(a)
        s = np.zeros_like(a)
        c[..., 0] = _elementwise(np.cos, se.cos, a[..., 0])
        s[..., 0] = _elementwise(np.sin, se.sin, a[..., 0])
        for k in range(1, K + 1):
            j = np.arange(1, k + 1)
            c[..., k] = -_sum(j * a[..., 1:k + 1] * s[..., k - 1::-1][..., :k], axis=-1) / k
            s[..., k] = _sum(j * a[..., 1:k + 1] * c[..., k - 1::-1][..., :k], axis=-1) / k
        return Jet(c), Jet(s)


def _factorials(K: int) -> np.ndarray:
    """0!, ..., K! as integers (exact in float64 and exact rationals for symbols)."""
    return np.array([math.factorial(k) for k in range(K + 1)])


def _coefficients(values) -> np.ndarray:
    """float64 coefficients, or an object array where any entry is a SymEngine expression."""
    arr = np.asarray(values)
    if arr.dtype == object and any(isinstance(v, se.Basic) for v in arr.flat):
        return arr
    return np.asarray(arr, dtype=float)


def _elementwise(numeric, symbolic, a):
    """``numeric(a)`` for floats, ``symbolic`` entry by entry for SymEngine expressions."""
    a = np.asarray(a)
    if a.dtype != object:
        return numeric(a)
    return np.frompyfunc(symbolic, 1, 1)(a)


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _check_nonzero(value: np.ndarray, scale, what: str, fix: str, t=None):
    bad = ~(np.abs(value) > SINGULAR_EPS * scale)
    if np.any(bad):
        k = np.unravel_index(int(np.argmax(bad)), np.shape(bad)) if np.ndim(bad) else ()
        where = "" if not np.ndim(bad) else f" at sample {tuple(int(i) for i in k)}"
        tk = float(np.asarray(t)[k]) if t is not None and np.ndim(t) else (float(t) if t is not None else float("nan"))
        raise SingularStateError(f"the flatness map is singular{where}: {what} = "
                                 f"{float(np.asarray(value)[k]):.3e}; {fix}", which=what,
                                 value=float(np.asarray(value)[k]), t=tk)


@dataclass(frozen=True)
class FlatState:
    """The output of :func:`flat_to_state`; arrays carry the sample axes of the input.

    Attributes
    ----------
    x : numpy.ndarray, (..., 19)
        State [q, Omega_B, x_L, v_L, p, omega].
    u : numpy.ndarray, (..., 4)
        Input [f, M1, M2, M3].
    tension : numpy.ndarray, (...)
        Cable tension T = m_L ‖x_L'' + g e3‖ in N.
    x_B : numpy.ndarray, (..., 3)
        Drone position in m.
    R : numpy.ndarray, (..., 3, 3)
        Attitude.
    N1 : numpy.ndarray, (...)
        x_Lz'' + g, the free-fall condition of §3.3.
    p_derivs : numpy.ndarray, (..., 3, 3)
        p, p', p'' (rows).
    Omega_dot : numpy.ndarray, (..., 3)
        Omega_B', rad/s^2.
    """

    x: np.ndarray
    u: np.ndarray
    tension: np.ndarray
    x_B: np.ndarray
    R: np.ndarray
    N1: np.ndarray
    p_derivs: np.ndarray = None
    Omega_dot: np.ndarray = None


def flat_to_state(x_L_derivs, psi_derivs, params: QuadLoadParams | None = None, *, t=None) -> FlatState:
    """State and input from the flat outputs.

    Parameters
    ----------
    x_L_derivs : array_like, shape (..., 7, 3)
        x_L and its derivatives 1..6 (m, m/s, ..., m/s^6), world frame.
    psi_derivs : array_like, shape (..., 3)
        psi, psi', psi'' (rad, rad/s, rad/s^2).
    params : QuadLoadParams, optional
    t : array_like, optional
        Sample times, only used to name the time in error messages.

    Returns
    -------
    FlatState

    Raises
    ------
    InvalidInputError
        Wrong shapes or non-finite values.
    SingularStateError
        Free fall (‖x_L'' + g e3‖ = 0), zero thrust, or thrust in the horizontal plane.
    """
    P = params or QuadLoadParams()
    XL = np.asarray(x_L_derivs, dtype=float)
    PS = np.asarray(psi_derivs, dtype=float)
    if XL.shape[-2:] != (7, 3):
        raise InvalidInputError(f"x_L_derivs must have shape (..., 7, 3) (x_L and 6 derivatives); got {XL.shape}")
    if PS.shape[-1] != 3 or PS.shape[:-1] != XL.shape[:-2]:
        raise InvalidInputError(f"psi_derivs must have shape {XL.shape[:-2] + (3,)}; got {PS.shape}")
    if not (np.all(np.isfinite(XL)) and np.all(np.isfinite(PS))):
        raise InvalidInputError("the flat outputs contain NaN or Inf")
    with np.errstate(all="ignore"):  # a singular map is refused below, in the order of its steps
        fj = flat_map(XL, PS, P.g, P.m_B, P.m_L, P.l, P.J)
    _check_nonzero(fj.A_norm.value(), P.g, "‖x_L'' + g e3‖ (free fall: the cable would be slack)",
                   "the reference asks the load to fall freely; slow it down", t)
    _check_nonzero(fj.f.value(), (P.m_B + P.m_L) * P.g, "the thrust f",
                   "the attitude is undefined at zero thrust", t)
    _check_nonzero(fj.R[2][2].value(), 1.0, "R(3,3) (the thrust lies in the horizontal plane)",
                   "the Z-Y-X yaw is undefined there", t)
    _check_nonzero(fj.n_b3_norm.value(), 1.0, "‖n × R e3‖ (the thrust axis is horizontal, "
                   "perpendicular to the yaw heading)", "the Z-Y-X yaw is undefined there", t)
    stack = lambda jets, k=0: np.stack([_nth(c, k) for c in jets], axis=-1)
    Wv, Wd = stack(fj.Omega), stack(fj.Omega, 1)
    Rm = np.stack([np.stack([col[i].value() for col in fj.R], axis=-1) for i in range(3)], axis=-2)
    q = rot_to_quat(Rm)
    pv, pd = stack(fj.p), stack(fj.p, 1)
    x = np.concatenate([q, Wv, XL[..., 0, :], XL[..., 1, :], pv, np.cross(pv, pd)], axis=-1)
    u = np.concatenate([fj.f.value()[..., None], np.stack(fj.M, axis=-1)], axis=-1)
    return FlatState(x=x, u=u, tension=P.m_L * fj.A_norm.value(), x_B=stack(fj.x_B), R=Rm,
                     N1=fj.A[2].value(), p_derivs=np.stack([pv, pd, stack(fj.p, 2)], axis=-2), Omega_dot=Wd)


def _nth(jet: "Jet", k: int):
    """The k-th derivative of a jet at s = 0."""
    return jet.c[..., k] * math.factorial(k)


@dataclass(frozen=True)
class FlatJets:
    """The steps of the flatness map (:func:`flat_map`) as jets in time; vectors are lists of
    3 components, ``R`` a list of its 3 columns, each a list of 3 jets.

    Attributes
    ----------
    A : list of Jet
        x_L'' + g e3 (order 4), m/s^2.
    A_norm : Jet
        ‖A‖ (order 4); the tension is m_L ‖A‖.
    p : list of Jet
        The cable direction -A / ‖A‖ (order 4).
    x_B : list of Jet
        The drone position x_L - l p (order 4), m.
    f : Jet
        The thrust ‖f R e3‖ (order 2), N.
    n_b3_norm : Jet
        ‖n × R e3‖ (order 2), n = (-sin psi, cos psi, 0).
    R : list of list of Jet
        The attitude's columns b1, b2, b3 (order 2).
    Omega : list of Jet
        Omega_B = vee(R^T R') (order 1), rad/s.
    M : list
        The moment J_B Omega_B' + Omega_B × J_B Omega_B (values, not jets), N m.
    """

    A: list
    A_norm: Jet
    p: list
    x_B: list
    f: Jet
    n_b3_norm: Jet
    R: list
    Omega: list
    M: list


def flat_map(x_L_derivs, psi_derivs, g, m_B, m_L, l, J) -> FlatJets:
    """The flatness map (the module docstring), step by step, without any check.

    The one writing of the map: its arguments may be floats and arrays (sample axes first,
    as in :func:`flat_to_state`, which checks the singular conditions on the result) or
    SymEngine expressions (the compiled baselines print the map to C).

    Parameters
    ----------
    x_L_derivs : array_like, shape (..., 7, 3)
        x_L and its derivatives 1..6, world frame (m, m/s, ..., m/s^6).
    psi_derivs : array_like, shape (..., 3)
        psi, psi', psi'' (rad, rad/s, rad/s^2).
    g, m_B, m_L, l : float or SymEngine expression
        Gravity (m/s^2), the drone's and the load's masses (kg), the cable length (m).
    J : array_like, (3, 3)
        The drone's inertia J_B (kg m^2), numbers or expressions.

    Returns
    -------
    FlatJets
        Where the map is singular (free fall, zero thrust, horizontal thrust) its values are
        infinite or NaN; :func:`flat_to_state` names the condition.
    """
    XL, PS = _coefficients(x_L_derivs), _coefficients(psi_derivs)
    xL = [Jet.from_derivatives(XL[..., :, i]) for i in range(3)]          # order 6
    acc = [c.derivative().derivative() for c in xL]                        # order 4
    A = [acc[0], acc[1], acc[2] + g]
    nA = _dot(A, A).sqrt()
    p = [-(a / nA) for a in A]                                             # order 4
    xB = [xL[i].truncate(4) - l * p[i] for i in range(3)]                  # order 4
    aB = [c.derivative().derivative() for c in xB]                         # order 2
    F = [m_B * aB[i] + m_L * A[i].truncate(2) for i in range(3)]
    F[2] = F[2] + m_B * g
    f = _dot(F, F).sqrt()
    b3 = [c / f for c in F]                                                # order 2
    psi = Jet.from_derivatives(PS)
    cpsi, spsi = psi.cos_sin()
    n = [-spsi, cpsi, Jet(np.zeros_like(cpsi.c))]
    nb = _cross(n, b3)
    nn = _dot(nb, nb).sqrt()
    b1 = [c / nn for c in nb]
    b2 = _cross(b3, b1)
    R = [b1, b2, b3]  # columns
    dR = [[c.derivative() for c in col] for col in R]
    W = [_dot(b3, dR[1]), _dot(b1, dR[2]), _dot(b2, dR[0])]                # order 1 jets
    Wv = [w.value() for w in W]
    Wd = [w.derivative().value() for w in W]
    J = np.asarray(J)
    JW = [_dot(J[i], Wv) for i in range(3)]
    M = [a + b for a, b in zip([_dot(J[i], Wd) for i in range(3)], _cross(Wv, JW))]
    return FlatJets(A=A, A_norm=nA, p=p, x_B=xB, f=f, n_b3_norm=nn, R=R, Omega=W, M=M)


def flat_reference(reference, t, params: QuadLoadParams | None = None) -> FlatState:
    """The flatness map of a reference at times t (the closed loop started on it, xi = 0).

    Parameters
    ----------
    reference : Reference
    t : float or array_like, (K,)
    params : QuadLoadParams, optional

    Returns
    -------
    FlatState
        With a leading sample axis of length K (1 for a scalar t).
    """
    tt = np.atleast_1d(np.asarray(t, dtype=float))
    D = reference.derivatives(tt, 6)
    return flat_to_state(D[:, :, 0:3], D[:, 0:3, 3], params, t=tt)


def reference_state(reference, t: float = 0.0, params: QuadLoadParams | None = None,
                    offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The state (19,) on the reference at time t, with the load moved by ``offset`` (m)."""
    x = flat_reference(reference, t, params).x[0].copy()
    x[7:10] += np.asarray(offset, dtype=float)
    return x


def state_to_flat(x, params: QuadLoadParams | None = None):
    """The flat outputs that a state determines directly: (x_L, v_L) and psi (Z-Y-X yaw).

    The higher derivatives of x_L (acceleration to 6th derivative) depend on the input and its
    derivatives, so they are not functions of the state alone; for the closed loop they follow
    from the controller (see :mod:`hierlin.quadload.analytic`).
    """
    x = validate_state(x)
    return x[..., 7:10].copy(), x[..., 10:13].copy(), yaw_of_quat(x[..., 0:4])
