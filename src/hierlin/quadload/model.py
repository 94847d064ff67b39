"""Sreenath's model of a quadrotor carrying a point-mass load on a taut massless cable
(paper §2, eqs. 1-7), in the control-affine form the paper linearizes (§3.2)::

    xdot = f0(x) + g01(x) f + g02(x) M1 + g03(x) M2 + g04(x) M3

with x in R^19 = [q, Omega_B, x_L, v_L, p, omega] (see :mod:`hierlin.quadload.state`) and
u = [f, M1, M2, M3] (thrust magnitude along the body z axis in N, body moments in N m).

The equations, as implemented::

    q'      = 1/2 q ⊗ (0, Omega_B)                                   (quaternion form of 5)
    Omega_B' = J_B^-1 (M - Omega_B × J_B Omega_B)                    (6)
    x_L'    = v_L                                                    (1)
    v_L'    = ((p, f R e3) - m_B l (p', p')) p / (m_B + m_L) - g e3  (2)
    p'      = omega × p                                              (3)
    omega'  = -p × f R e3 / (m_B l)                                  (4)

The vector fields are written once, with plain arithmetic on the 19 components
(:func:`control_affine_fields`), and serve floats, NumPy arrays (batched, component-wise) and
SymEngine symbols (the engine's input) alike.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from hierlin.quadload.params import QuadLoadParams
from hierlin.constraints import MonitorSpec, Orthogonal, UnitNorm
from hierlin.errors import InvalidInputError
from hierlin.quadload.state import (INPUT_DIM, STATE_DIM, normalize_state, position_yaw_outputs, quat_to_rot,
                                    validate_input, validate_state)
from hierlin.status import Status
from hierlin.engine.symbolic import ControlAffineSystem

__all__ = ["QuadLoad", "PlantCForm", "require_quadload", "control_affine_fields", "force_fields", "model_constants", "STATE_NAMES", "INPUT_NAMES"]

STATE_NAMES = (
    "q0", "q1", "q2", "q3",
    "Omega_B1", "Omega_B2", "Omega_B3",
    "x_L1", "x_L2", "x_L3",
    "v_L1", "v_L2", "v_L3",
    "p1", "p2", "p3",
    "omega1", "omega2", "omega3",
)
INPUT_NAMES = ("f", "M1", "M2", "M3")


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def rigid_body_drift(q0, q1, q2, q3, W, J, Jinv):
    """Drift of the attitude: q' = 1/2 q ⊗ (0, W) (eq. 5) and W' = -J^-1 (W × J W) (eq. 6 with
    M = 0), component by component (floats, arrays or symbols)."""
    W1, W2, W3 = W
    qdot = [
        (-q1 * W1 - q2 * W2 - q3 * W3) / 2,
        (q0 * W1 - q3 * W2 + q2 * W3) / 2,
        (q3 * W1 + q0 * W2 - q1 * W3) / 2,
        (-q2 * W1 + q1 * W2 + q0 * W3) / 2,
    ]
    JW = [J[i, 0] * W1 + J[i, 1] * W2 + J[i, 2] * W3 for i in range(3)]
    gyro = _cross(W, JW)
    Wdot = [-(Jinv[i, 0] * gyro[0] + Jinv[i, 1] * gyro[1] + Jinv[i, 2] * gyro[2]) for i in range(3)]
    return qdot, Wdot


@functools.lru_cache(maxsize=64)
def _float_constants(params: QuadLoadParams) -> tuple:
    """(m_B, m_L, l, g, J, J^-1) of ``params`` as floats and read-only arrays, computed once
    per vehicle: the plant's right-hand side asks for them at every evaluation, and inverting
    J there cost a third of it (the same inverse each time: the same numbers)."""
    J = params.J
    Jinv = np.linalg.inv(J)
    J.setflags(write=False)
    Jinv.setflags(write=False)
    return params.m_B, params.m_L, params.l, params.g, J, Jinv


@functools.lru_cache(maxsize=64)
def _scalar_constants(params: QuadLoadParams) -> tuple:
    """:func:`_float_constants` with J and J^-1 as ``{(i, j): float}``: indexable as ``J[i, j]``
    (:func:`control_affine_fields`' ``constants``), Python floats for one state's fields (the
    same IEEE operations as on NumPy's float64 scalars, without their overhead)."""
    m_B, m_L, l, g, J, Jinv = _float_constants(params)
    entries = lambda A: {(i, j): float(A[i, j]) for i in range(3) for j in range(3)}
    return m_B, m_L, l, g, entries(J), entries(Jinv)


def model_constants(params: QuadLoadParams, exact: bool = False):
    """(m_B, m_L, l, g, J, J^-1) as floats and (read-only) arrays, or, with ``exact``, as
    SymEngine rationals equal to the float parameters bit for bit (so that symbolic
    cancellations in the engine are exact, not subject to rounding)."""
    if not exact:
        return _float_constants(params)
    import symengine as se
    from fractions import Fraction

    def rat(v):
        fr = Fraction(float(v))
        return se.Rational(fr.numerator, fr.denominator)

    J = se.DenseMatrix([[rat(v) for v in row] for row in params.J_B])
    return rat(params.m_B), rat(params.m_L), rat(params.l), rat(params.g), J, J.inv()


def control_affine_fields(x, params: QuadLoadParams | None = None, exact: bool = False, *, constants=None):
    """The drift f0 and the four input fields g01..g04 of the model, component by component.

    Parameters
    ----------
    x : sequence of 19 components
        Floats, NumPy arrays of a common shape, or symbols, in the state layout
        [q, Omega_B, x_L, v_L, p, omega].
    params : QuadLoadParams
        The vehicle (ignored when ``constants`` is given).
    exact : bool
        Use exact rational constants (for symbols); see :func:`model_constants`.
    constants : tuple, optional
        (m_B, m_L, l, g, J, J^-1) in place of ``params``, as :func:`model_constants` returns
        them: floats, or symbols (J and J^-1 indexable as ``J[i, j]``), e.g. for C code whose
        parameters are runtime inputs (:func:`hierlin.codegen.c_kernel.quadload_plant_c_source`).

    Returns
    -------
    f0 : list of 19 components
    g : list of 4 lists of 19 components (thrust field, then the three moment fields)
        Components that vanish identically are the integer 0.
    """
    q0, q1, q2, q3, W1, W2, W3, _, _, _, vx, vy, vz, p1, p2, p3, w1, w2, w3 = x
    m_B, m_L, l, g, J, Jinv = model_constants(params, exact) if constants is None else constants
    m = m_B + m_L
    R = quat_to_rot(q0, q1, q2, q3)
    Re3 = [R[0][2], R[1][2], R[2][2]]
    p = [p1, p2, p3]
    W = [W1, W2, W3]
    w = [w1, w2, w3]

    qdot, Wdot = rigid_body_drift(q0, q1, q2, q3, W, J, Jinv)
    pdot = _cross(w, p)
    centripetal = m_B * l * _dot(pdot, pdot) / m
    vdot = [-centripetal * p1, -centripetal * p2, -centripetal * p3 - g]
    f0 = qdot + Wdot + [vx, vy, vz] + vdot + pdot + [0, 0, 0]

    pRe3 = _dot(p, Re3)
    pxRe3 = _cross(p, Re3)
    g_thrust = [0] * 10 + [pRe3 * p1 / m, pRe3 * p2 / m, pRe3 * p3 / m] + [0] * 3 + [
        -pxRe3[0] / (m_B * l), -pxRe3[1] / (m_B * l), -pxRe3[2] / (m_B * l)]
    g_moments = [[0] * 4 + [Jinv[0, k], Jinv[1, k], Jinv[2, k]] + [0] * 12 for k in range(3)]
    return f0, [g_thrust] + g_moments


def force_fields(x, F_L, F_B, constants):
    """What external forces F_L on the load and F_B on the drone (N, world frame) add to xdot,
    component by component (floats or symbols; see :meth:`QuadLoad.force_terms` for the
    derivation).

    Parameters
    ----------
    x : sequence of 19 components
        The state [q, Omega_B, x_L, v_L, p, omega].
    F_L, F_B : sequences of 3 components
        The forces.
    constants : tuple
        (m_B, m_L, l, g, J, J^-1), as :func:`model_constants` returns them (only m_B, m_L and l
        enter).

    Returns
    -------
    list of 19 components
        Components that vanish identically are the integer 0.
    """
    m_B, m_L, l = constants[0], constants[1], constants[2]
    p = [x[13], x[14], x[15]]
    dT = (-m_L * _dot(p, F_B) + m_B * _dot(p, F_L)) / (m_B + m_L)
    a = [F_L[i] / m_L - F_B[i] / m_B for i in range(3)]
    c = _cross(p, a)
    return [0] * 10 + [F_L[i] / m_L - dT * p[i] / m_L for i in range(3)] + [0] * 3 + [c[i] / l for i in range(3)]


def _stack(components, shape):
    return np.stack([np.broadcast_to(np.asarray(c, dtype=float), shape) for c in components], axis=-1)


def _pdot_squared(x) -> float:
    """|p'|^2 with p' = omega x p at one state, as ``np.sum(np.cross(omega, p) ** 2)`` computes it
    (NumPy sums three entries left to right)."""
    p0, p1, p2, w0, w1, w2 = x[13:19].tolist()
    d0, d1, d2 = w1 * p2 - w2 * p1, w2 * p0 - w0 * p2, w0 * p1 - w1 * p0
    return d0 * d0 + d1 * d1 + d2 * d2


def _p_dot_re3(x) -> float:
    """(p, R e3) at one state, R e3 the third column of :func:`quat_to_rot`."""
    q0, q1, q2, q3 = x[0:4].tolist()
    p0, p1, p2 = x[13:16].tolist()
    return (p0 * (2 * (q1 * q3 + q0 * q2)) + p1 * (2 * (q2 * q3 - q0 * q1))
            + p2 * (1 - 2 * (q1 * q1 + q2 * q2)))


@dataclass(frozen=True)
class PlantCForm:
    """A plant as the compiled loops integrate it in C (the plant's ``c_form()``; the
    counterpart of a reference's ``c_form``): eqs. (1)-(7) with ``params``, driven through
    ``rotors`` (the rotor allocation, limits and motor lag of a
    :class:`~hierlin.vehicles.rotorcraft.RotorQuadLoad`, the state then 23 entries) or by u
    itself (None).

    Examples
    --------
    >>> import hierlin as hl
    >>> hl.QuadLoad().c_form().rotors is None
    True
    """

    params: QuadLoadParams
    rotors: object = None

    def __post_init__(self):
        if not isinstance(self.params, QuadLoadParams):
            raise InvalidInputError(f"PlantCForm.params must be a QuadLoadParams; got {self.params!r}")


class QuadLoad:
    """The quadrotor + suspended-load plant (paper §2).

    Parameters
    ----------
    params : QuadLoadParams, optional
        Physical parameters (default: Table 2).

    Examples
    --------
    >>> import hierlin as hl
    >>> model = hl.QuadLoad()
    >>> x = hl.paper_initial_state()
    >>> u = [model.params.m_total * model.params.g, 0, 0, 0]
    >>> abs(model.dynamics(x, u)).max() < 1e-15
    True
    """

    state_dim = STATE_DIM
    input_dim = INPUT_DIM
    state_names = STATE_NAMES
    input_names = INPUT_NAMES

    def __init__(self, params: QuadLoadParams | None = None):
        if params is None:
            params = QuadLoadParams()
        if not isinstance(params, QuadLoadParams):
            raise InvalidInputError(f"params must be a QuadLoadParams; got {type(params).__name__}")
        self.params = params

    def __repr__(self):
        return f"QuadLoad({self.params!r})"

    def c_form(self) -> PlantCForm | None:
        """Its C form (:class:`PlantCForm`, the compiled loops integrate it): eqs. (1)-(7) with
        its parameters; None for a subclass, whose physics the C does not know (it flies in the
        Python loops unless it declares its own)."""
        return PlantCForm(self.params) if type(self) is QuadLoad else None

    def validate_state(self, x, name: str = "x", *, tol: float | None = None) -> np.ndarray:
        """Check a state of shape (19,) or (N, 19); see :func:`hierlin.quadload.state.validate_state`."""
        return validate_state(x, name) if tol is None else validate_state(x, name, tol=tol)

    def fields(self, x):
        """f0(x) (..., 19) and g(x) (..., 19, 4) at validated states."""
        x = self.validate_state(x)
        shape = x.shape[:-1]
        f0, g = control_affine_fields(list(np.moveaxis(x, -1, 0)), self.params)
        return _stack(f0, shape), np.stack([_stack(gi, shape) for gi in g], axis=-1)

    def dynamics(self, x, u) -> np.ndarray:
        """xdot = f0(x) + sum_i g0i(x) u_i.

        Parameters
        ----------
        x : array_like, shape (19,) or (N, 19)
            State [q, Omega_B, x_L, v_L, p, omega].
        u : array_like, shape (4,) or (N, 4)
            Input [f, M1, M2, M3] in N and N m.

        Returns
        -------
        numpy.ndarray, shape (19,) or (N, 19)
        """
        x = self.validate_state(x)
        u = validate_input(u)
        if x.ndim != u.ndim or (x.ndim == 2 and x.shape[0] != u.shape[0]):
            raise InvalidInputError(
                f"x and u must both be single samples or batches of the same length; got shapes "
                f"{x.shape} and {u.shape}"
            )
        return self.dynamics_unchecked(x, u)

    def dynamics_unchecked(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`dynamics` without validation, for integrators (float64 arrays only)."""
        if x.ndim == 1:
            comps = x.tolist()
            f0, g = control_affine_fields(comps, constants=_scalar_constants(self.params))
            uu = u.tolist()
            return np.array([f0[i] + g[0][i] * uu[0] + g[1][i] * uu[1] + g[2][i] * uu[2]
                             + g[3][i] * uu[3] for i in range(STATE_DIM)], dtype=float)
        f0, g = control_affine_fields(list(x.T), constants=model_constants(self.params))
        uT = u.T
        out = [f0[i] + g[0][i] * uT[0] + g[1][i] * uT[1] + g[2][i] * uT[2] + g[3][i] * uT[3]
               for i in range(STATE_DIM)]
        return _stack(out, x.shape[:-1])

    def force_terms(self, x: np.ndarray, F_L, F_B) -> np.ndarray:
        """Change of xdot caused by external forces F_L on the load and F_B on the drone (N,
        world frame), for single states (19,).

        From Newton for both bodies with the tension T an unknown (taut cable):
        T = m_L (m_B l |p'|^2 - (p, f R e3 + F_B)) / m + m_B (p, F_L) / m, so
        v_L' = (F_L - T p) / m_L - g e3 and omega' = p × (F_L / m_L - (f R e3 + F_B) / m_B) / l.
        The terms below are what F_L, F_B add to eqs. (2) and (4).
        """
        # (a diverging run may overflow here; it is stopped)
        F_L = np.asarray(F_L, dtype=float).tolist()
        F_B = np.asarray(F_B, dtype=float).tolist()
        P = self.params
        return np.array(force_fields(np.asarray(x, dtype=float).tolist(), F_L, F_B, (P.m_B, P.m_L, P.l, P.g, None, None)),
                        dtype=float)

    def tension(self, x, u) -> np.ndarray:
        """Cable tension in N: T = m_L (m_B l (p', p') - (p, f R e3)) / (m_B + m_L).

        The model is valid while T > 0 (a taut cable); T = m_L g at hover.
        """
        return self.tension_unchecked(self.validate_state(x), validate_input(u))

    def tension_unchecked(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`tension` without validation (for integrators)."""
        P = self.params
        if x.ndim == 1 and np.ndim(u) == 1 and x.dtype == np.float64:  # one state (the loops' monitors): same floats
            return np.float64(P.m_L * (P.m_B * P.l * _pdot_squared(x) - float(u[0]) * _p_dot_re3(x)) / P.m_total)
        q = np.moveaxis(x[..., 0:4], -1, 0)
        R = quat_to_rot(*q)
        Re3 = np.stack([np.asarray(R[i][2]) for i in range(3)], axis=-1)
        p = x[..., 13:16]
        pdot = np.cross(x[..., 16:19], p)
        f = u[..., 0]
        return P.m_L * (P.m_B * P.l * np.sum(pdot * pdot, axis=-1)
                        - f * np.sum(p * Re3, axis=-1)) / P.m_total

    # ------------------------------------------------------------------ the Plant contract
    _CONSTRAINTS = (UnitNorm(0, 4, "q"), UnitNorm(13, 3, "p"), Orthogonal(13, 16, "(p, omega)"))
    _MONITORS = (MonitorSpec("tension", Status.SLACK_CABLE,
                             "in N; at zero the cable goes slack", sign=1,
                             priority=1),)

    def project(self, x) -> np.ndarray:
        """The nearest state on the manifold: q and p scaled to unit norm, omega's component
        along p removed (a new array)."""
        return normalize_state(x)

    def constraints(self) -> tuple:
        """‖q‖ = 1, ‖p‖ = 1, (p, omega) = 0."""
        return self._CONSTRAINTS

    def monitor_specs(self) -> tuple:
        """The cable tension, positive while the cable is taut (the model's validity)."""
        return self._MONITORS

    def monitor_values(self, t, x: np.ndarray, u: np.ndarray, forces=None) -> np.ndarray:
        """[tension] at a state (1,) or a batch (K, 1); ``forces`` = (F_L, F_B) external forces
        (N, world; (3,) or (K, 3)) change it by (m_B (p, F_L) - m_L (p, F_B)) / (m_B + m_L)."""
        T = np.asarray(self.tension_unchecked(x, u), dtype=float)
        if forces is not None:  # one expression for a state and a batch (the sums in one order)
            P = self.params
            F_L, F_B = (np.asarray(F, dtype=float) for F in forces)
            p = [x[..., 13], x[..., 14], x[..., 15]]
            T = T + (-P.m_L * _dot(p, [F_B[..., i] for i in range(3)])
                     + P.m_B * _dot(p, [F_L[..., i] for i in range(3)])) / P.m_total
        return T[..., None]

    def tracking_outputs(self, t, x: np.ndarray, reference) -> np.ndarray:
        """h = (x_Lz - z_d, x_Lx - x_d, x_Ly - y_d, psi - psi_d) (psi wrapped), shape (K, 4): the
        paper's outputs, for controllers without linearized coordinates."""
        return position_yaw_outputs(t, x, reference, 7)

    def symbolic(self):
        """The model as a :class:`hierlin.engine.symbolic.ControlAffineSystem` of SymEngine expressions."""
        return ControlAffineSystem.from_fields(
            "quad_load", STATE_NAMES, INPUT_NAMES,
            lambda xs: control_affine_fields(xs, self.params, exact=True),
        )


def require_quadload(model, name: str = "model") -> None:
    """Refuse anything but a :class:`QuadLoad` as the model a controller is designed for,
    pointing at the rigid model inside a plant that wraps one (a ``RotorQuadLoad``'s
    ``.model``)."""
    if isinstance(model, QuadLoad):
        return
    inner = getattr(model, "model", None)
    hint = (f": a controller is designed for the rigid quad-load; pass {name}={name}.model (the "
            f"{type(model).__name__}'s QuadLoad) and fly the {type(model).__name__} as the plant"
            if isinstance(inner, QuadLoad) else "")
    raise InvalidInputError(f"{name} must be a QuadLoad; got {type(model).__name__}{hint}")
