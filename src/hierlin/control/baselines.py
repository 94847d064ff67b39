"""Controllers to compare with, on the same interface as the hierarchical controller
(``ctrl(t, x) -> u``, ``ctrl.control_unchecked(t, x)``, ``ctrl.reference``), usable with every
option of :func:`hierlin.simulate`.

* :class:`HoverLQR` — the linearization of eqs. (1)-(7) at hover with an LQR on 16 minimal
  coordinates, tracking the reference's position and velocity: the simple baseline.
* :class:`SampledDataController` — the hierarchical law made aware of the sample-and-hold: the
  held input is the average (Simpson) of the continuous law along the closed-loop trajectory
  that the model predicts over the coming control period (RK4), so that the hold's first-order
  lag (an effective delay of half a period) cancels.
* :class:`GeometricController` — Sreenath, Lee and Kumar's geometric controller.

Backends of the geometric controller and the hover LQR (``backend=``): ``"compiled"`` runs the
law generated from expressions by :mod:`hierlin.codegen.baseline_kernel` (the flatness map
included, the vehicle and the gains as runtime parameters), ``"python"`` the formulas below,
which stay the reference implementation; ``"auto"`` (default) compiles where a C compiler is
available and the reference has a C form (:meth:`~hierlin.references.base.Reference.c_form`),
and otherwise uses Python (a failed build with one ``RuntimeWarning``). Wherever the compiled
law refuses a call (a state off the manifold, a singular flatness map, a non-finite input) the
Python formulas answer it, so the errors are the same on both backends.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import scipy.linalg

from hierlin.codegen.abi import FLIGHT_MONITORS_NONE, pack_ctx
from hierlin.codegen.baseline_kernel import build_baseline, model_vector
from hierlin.constraints import Orthogonal, UnitNorm, check_times
from hierlin.errors import HierlinError, InvalidInputError, SingularStateError
from hierlin.quadload.model import QuadLoad, require_quadload
from hierlin.references.base import FLAT_POSITION, Reference, reference_jet
from hierlin.quadload.state import (CABLE, CABLE_XY, MANIFOLD_TOL, OMEGA, OMEGA_B, OMEGA_XY, QUAT, V_L, X_L,
                                    quat_to_rot, validate_state)
from hierlin.control.protocols import FlightKernel, Sampling, declared_flight_kernel
from hierlin.engine.hold import simpson_weights
from hierlin.quadload.flatness import flat_reference

__all__ = ["HoverLQR", "SampledDataController", "GeometricController", "simpson_weights"]


def _quat_mul(a, b):
    a0, av = a[0], a[1:]
    b0, bv = b[0], b[1:]
    return np.concatenate([[a0 * b0 - av @ bv], a0 * bv + b0 * av + np.cross(av, bv)])


def _quat_exp(theta):
    ang = np.linalg.norm(theta)
    if ang < 1e-12:
        return np.concatenate([[1.0], 0.5 * theta])
    return np.concatenate([[np.cos(ang / 2)], np.sin(ang / 2) * theta / ang])


def _quat_log(q):
    q = q if q[0] >= 0 else -q
    v = q[1:]
    s = np.linalg.norm(v)
    if s < 1e-12:
        return 2 * v
    return 2 * np.arctan2(s, q[0]) * v / s


_BACKENDS = ("auto", "compiled", "python")

#: Where :class:`HoverLQR`'s 16 coordinates live: theta (3), Omega_B (3), x_L (3), v_L (3),
#: (p1, p2) and (omega1, omega2).
_H_THETA, _H_OMEGA_B, _H_X_L, _H_V_L = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
_H_CABLE_XY, _H_OMEGA_XY = slice(12, 14), slice(14, 16)


class _CompiledLaw:
    """A compiled baseline (:mod:`hierlin.codegen.baseline_kernel`) with its ctx: each method
    answers with u, or None where the kernel refuses (the controller then takes the Python
    formulas, which say why)."""

    backend = "compiled"

    def __init__(self, module, ctx):
        self.module, self.ctx = module, ctx
        self.operations = int(module.N_OPERATIONS)
        self._control, self._batch = module.control, module.control_batch

    def call(self, t, x, check: int):
        """u at one state (x a C-contiguous float64 (19,), t a finite float), or None."""
        u = np.empty(4)
        return u if self._control(t, x, u, self.ctx, check) == 0 else None

    def batch(self, t, X, check: int):
        """U (N, 4) for a C-contiguous float64 (N, 19) batch, or None (t not a finite scalar or
        (N,) array, or a row refused)."""
        try:
            T = np.ascontiguousarray(np.asarray(t, dtype=float).reshape(-1))
        except (TypeError, ValueError, OverflowError):
            return None
        N = X.shape[0]
        if N == 0 or T.size not in (1, N) or (np.ndim(t) and np.shape(t) != (N,)) or not np.all(np.isfinite(T)):
            return None
        U = np.empty((N, 4))
        rc, _ = self._batch(T, X, U, self.ctx, check)
        return U if rc == 0 else None


def _compiled_law(law: str, model: QuadLoad, reference: Reference, gains, backend: str):
    """The compiled evaluator of ``law`` for ``backend`` (None: the Python formulas)."""
    if backend not in _BACKENDS:
        raise InvalidInputError(f"backend must be 'auto', 'compiled' or 'python'; got {backend!r}")
    if backend == "python":
        return None
    form = reference.c_form()
    if form is None:
        if backend == "compiled":
            raise InvalidInputError(
                f"backend='compiled' needs a reference with a C form; {type(reference).__name__}.c_form() is None "
                "(see hierlin.references.c_form); pass backend='auto' or 'python'")
        return None
    try:
        module = build_baseline(law)
    except HierlinError as exc:
        if backend == "compiled":
            raise
        warnings.warn(f"hierlin: using the Python backend ({exc})", RuntimeWarning, stacklevel=3)
        return None
    cons = model.constraints()
    checks = {"unit": [(c.start, c.length) for c in cons if isinstance(c, UnitNorm)],
              "ortho": [(c.a, c.b) for c in cons if isinstance(c, Orthogonal)], "tol": MANIFOLD_TOL}
    return _CompiledLaw(module, pack_ctx(form, checks, model_vector(model.params), gains))


def _plain_state(t, x) -> bool:
    """Whether (t, x) can go to the compiled law as they are: one C-contiguous float64 state
    and a finite real time."""
    return (type(x) is np.ndarray and x.shape == (19,) and x.dtype == np.float64 and x.flags.c_contiguous
            and isinstance(t, (float, int)) and not isinstance(t, bool) and abs(t) <= 2 ** 1023
            and math.isfinite(t))


def _plain_batch(x) -> bool:
    return type(x) is np.ndarray and x.ndim == 2 and x.shape[1] == 19 and x.dtype == np.float64 \
        and x.flags.c_contiguous


def _finite(u, t, x, who: str):
    """u, or SingularStateError where it is not finite."""
    if not np.all(np.isfinite(u)):
        raise SingularStateError(f"the {who} has no finite input at t = {float(t):g} (u = {u.tolist()}): the "
                                 "state is where its commanded direction or thrust is undefined; start the "
                                 "run elsewhere", which="controller", t=float(t), state=np.array(x))
    return u


class _CompiledBaseline:
    """The call paths a baseline with a compiled law (``self._ev``, a :class:`_CompiledLaw` or
    None) and Python formulas (``self._python_control(t, x)``) shares; ``_WHO`` names it in a
    refusal."""

    _WHO = "baseline"

    def _evaluate(self, t, x):
        """ctrl(t, x) validated in Python, one state or a batch: the compiled law where it
        answers, else the Python formulas (which name a refusal)."""
        x = np.ascontiguousarray(validate_state(x))
        tt = check_times(t, x)
        ev = self._ev
        if ev is not None:
            got = ev.call(float(tt), x, 0) if x.ndim == 1 else ev.batch(tt, x, 0)
            if got is not None:
                return got
        with np.errstate(all="ignore"):  # a non-finite input is refused by name below
            if x.ndim == 1:
                return _finite(self._python_control(float(tt), x), tt, x, self._WHO)
            tt = np.broadcast_to(tt, (x.shape[0],))
            U = np.empty((x.shape[0], 4))
            for i in range(x.shape[0]):
                U[i] = _finite(self._python_control(float(tt[i]), x[i]), tt[i], x[i], self._WHO)
        return U

    def _dispatch(self, t, x):
        """ctrl(t, x): a plain float64 state or batch goes straight to the compiled law (which
        checks it), anything else (or a refusal) through :meth:`_evaluate`."""
        ev = self._ev
        if ev is not None:
            if _plain_state(t, x):
                u = ev.call(float(t), x, 1)
                if u is not None:
                    return u
            elif _plain_batch(x):
                U = ev.batch(t, x, 1)
                if U is not None:
                    return U
        return self._evaluate(t, x)

    def _unchecked(self, t, x):
        """ctrl.control_unchecked(t, x): no state validation on the compiled law."""
        ev = self._ev
        if ev is not None and _plain_state(t, x):
            u = ev.call(float(t), x, 0)
            if u is not None:
                return u
        with np.errstate(all="ignore"):  # a non-finite input is refused by name
            return _finite(self._python_control(float(t), x), t, x, self._WHO)


class HoverLQR(_CompiledBaseline):
    """LQR on the linearization at hover, tracking a reference's position and velocity.

    Coordinates (16): attitude error theta (rotation vector, body), Omega_B, x_L - x_d,
    v_L - v_d, (p1, p2), (omega1, omega2). The linearization is computed by central differences
    of the model through this chart (step 1e-6).

    Parameters
    ----------
    model : QuadLoad
        The model the controller believes in.
    reference : Reference
    Q : array_like (16,) or (16, 16), optional
        State weight (default: 10 on position, 1 elsewhere).
    R : array_like (4,) or (4, 4), optional
        Input weight (default: 1 on thrust, 100 on the moments).
    feedforward : bool
        False (default): regulate x_L - x_d, v_L - v_d around hover with the thrust
        feed-forward m z_d'' (the plain baseline). True: feed-forward state and input from the
        flatness map of the reference, u = u_ref(t) - K delta(x, x_ref(t)).
    backend : {"auto", "compiled", "python"}
        The compiled law (:mod:`hierlin.codegen.baseline_kernel`) or the Python formulas;
        "auto" (default) compiles where a C compiler is available and the reference has a C
        form (see the module docstring).
    """

    #: A static state feedback: it keeps no state between calls (docs/contracts.md).
    stateful = False

    _WHO = "hover LQR"

    def __init__(self, model: QuadLoad, reference: Reference, Q=None, R=None, *,
                 feedforward: bool = False, backend: str = "auto"):
        require_quadload(model)
        if not isinstance(reference, Reference):
            raise InvalidInputError(f"reference must be a hierlin Reference; got {type(reference).__name__}")
        self.model = model
        self.reference = reference
        self.feedforward = bool(feedforward)
        P = model.params
        self.u_hover = np.array([P.m_total * P.g, 0.0, 0.0, 0.0])
        if Q is None:
            Q = np.ones(16)
            Q[_H_X_L] = 10.0
        Q = np.diag(Q) if np.ndim(Q) == 1 else np.asarray(Q, dtype=float)
        if R is None:
            R = np.array([1.0, 100.0, 100.0, 100.0])
        R = np.diag(R) if np.ndim(R) == 1 else np.asarray(R, dtype=float)
        A, B = self.linearization()
        S = scipy.linalg.solve_continuous_are(A, B, Q, R)
        self.K = np.linalg.solve(R, B.T @ S)
        self.A, self.B = A, B
        self.gains = (self.K.copy(),)
        self._ev = _compiled_law("hover_lqr_ff" if self.feedforward else "hover_lqr", model, reference,
                                 self.K.ravel(), backend)

    @property
    def backend(self) -> str:
        """"compiled" (the generated C answers the calls) or "python"."""
        return "python" if self._ev is None else "compiled"

    @staticmethod
    def _chart(delta, psi=0.0):
        q = _quat_mul(np.array([np.cos(psi / 2), 0, 0, np.sin(psi / 2)]), _quat_exp(delta[_H_THETA]))
        p12 = delta[_H_CABLE_XY]
        p = np.array([p12[0], p12[1], -np.sqrt(max(1e-12, 1 - p12 @ p12))])
        w12 = delta[_H_OMEGA_XY]
        w3 = -(p[0] * w12[0] + p[1] * w12[1]) / p[2]
        return np.concatenate([q, delta[_H_OMEGA_B], delta[_H_X_L], delta[_H_V_L], p, [w12[0], w12[1], w3]])

    @staticmethod
    def _coords(x, psi=0.0):
        qy = np.array([np.cos(psi / 2), 0, 0, -np.sin(psi / 2)])
        return np.concatenate([_quat_log(_quat_mul(qy, x[QUAT])), x[OMEGA_B], x[X_L], x[V_L],
                               x[CABLE_XY], x[OMEGA_XY]])

    def linearization(self):
        """(A, B) of the 16 hover coordinates, by central differences (step 1e-6)."""
        eps = 1e-6
        m = self.model

        def ddt(delta, u):
            x = self._chart(delta)
            xd = m.dynamics_unchecked(x, u)
            return (self._coords(x + eps * xd) - self._coords(x - eps * xd)) / (2 * eps)

        A = np.zeros((16, 16))
        B = np.zeros((16, 4))
        z = np.zeros(16)
        for i in range(16):
            d = np.zeros(16)
            d[i] = eps
            A[:, i] = (ddt(z + d, self.u_hover) - ddt(z - d, self.u_hover)) / (2 * eps)
        for i in range(4):
            du = np.zeros(4)
            du[i] = eps
            B[:, i] = (ddt(z, self.u_hover + du) - ddt(z, self.u_hover - du)) / (2 * eps)
        return A, B

    def control_unchecked(self, t, x):
        """u at (t, x) without validating x: for a loop that validated its state (x a
        C-contiguous float64 array of shape (19,), t a float)."""
        return self._unchecked(t, x)

    def _python_control(self, t, x):
        if self.feedforward:
            fs = flat_reference(self.reference, float(t), self.model.params)
            xr, ur = fs.x[0], fs.u[0]
            qr_inv = np.array([xr[0], -xr[1], -xr[2], -xr[3]])
            delta = np.concatenate([_quat_log(_quat_mul(qr_inv, x[QUAT])), x[OMEGA_B] - xr[OMEGA_B],
                                    x[X_L] - xr[X_L], x[V_L] - xr[V_L],
                                    x[CABLE_XY] - xr[CABLE_XY], x[OMEGA_XY] - xr[OMEGA_XY]])
            return ur - self.K @ delta
        r = reference_jet(self.reference, float(t), 2)
        psi = r[0, 3]
        delta = self._coords(x, psi)
        delta[_H_X_L] -= r[0, FLAT_POSITION]
        delta[_H_V_L] -= r[1, FLAT_POSITION]
        u = self.u_hover - self.K @ delta
        u[0] += self.model.params.m_total * r[2, 2]  # vertical feed-forward
        return u

    def __call__(self, t, x):
        """u = u_hover - K delta(x - x_d(t)) (+ m z_d'' on the thrust); t and x as for
        :meth:`GeometricController.__call__` (one state or a batch, the same errors)."""
        return self._dispatch(t, x)

    def __repr__(self):
        return f"HoverLQR(model={self.model!r}, reference={self.reference!r})"



class SampledDataController:
    """The hierarchical law for sample-and-hold at ``rate`` Hz: the held input is the Simpson
    average of the continuous law along the model-predicted closed loop over the next period.

    Parameters
    ----------
    controller : HierarchicalController
    rate : float
        Control rate in Hz (use the same in ``fly(..., control_rate=rate)`` (``simulate(..., sampling=SampleAndHold(rate))``)).
    substeps : int
        RK4 steps of the prediction over one period (even; default 4).
    """

    def __init__(self, controller, rate: float, substeps: int = 4):
        if not (np.isfinite(rate) and rate > 0):
            raise InvalidInputError(f"rate must be a positive number of Hz; got {rate!r}")
        if substeps < 2 or substeps % 2:
            raise InvalidInputError(f"substeps must be an even integer >= 2; got {substeps!r}")
        self.controller = controller
        self.model = controller.model
        self.reference = controller.reference
        self.rate = float(rate)
        self.substeps = int(substeps)
        self.gains = controller.gains
        self._w = simpson_weights(self.substeps)

    @property
    def sampling(self) -> Sampling:
        """Its sampling (:class:`~hierlin.control.protocols.Sampling`): ``rate``, no state (it
        may fly in continuous time, averaging over a predicted period at every call)."""
        return Sampling(rate=self.rate, rebuild="SampledDataController(ctrl, rate=")

    @property
    def weights(self) -> np.ndarray:
        """Simpson's weights of the average over the period's substeps + 1 points (a copy)."""
        return self._w.copy()

    @property
    def prediction_step(self) -> float:
        """The RK4 step of the prediction in s: 1 / rate / substeps."""
        return 1.0 / self.rate / self.substeps

    def flight_kernel(self) -> FlightKernel | None:
        """Its :class:`~hierlin.control.protocols.FlightKernel`: its controller's compiled
        kernel, averaged over the period's predicted ``substeps`` (no monitors of its own); None
        for a subclass, or where its controller declares none."""
        inner = declared_flight_kernel(self.controller)
        if type(self) is not SampledDataController or inner is None or inner.substeps:
            return None
        return FlightKernel(inner.law, self.substeps, FLIGHT_MONITORS_NONE, model_params=inner.model_params,
                            prediction_step=self.prediction_step, weights=tuple(self._w.tolist()))

    def control_unchecked(self, t, x):
        c, m = self.controller, self.model
        h = self.prediction_step
        f = lambda tt, xx: m.dynamics_unchecked(xx, c.control_unchecked(tt, xx))
        us = [c.control_unchecked(t, x)]
        for j in range(self.substeps):
            tj = t + j * h
            k1 = m.dynamics_unchecked(x, us[-1])
            k2 = f(tj + h / 2, x + h / 2 * k1)
            k3 = f(tj + h / 2, x + h / 2 * k2)
            k4 = f(tj + h, x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            us.append(c.control_unchecked(tj + h, x))
        return self._w @ np.array(us)

    def __call__(self, t, x):
        return self.control_unchecked(float(t), validate_state(x))

    def __repr__(self):
        return f"SampledDataController({self.controller!r}, rate={self.rate:g})"


def _vee(S):
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def _hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


class GeometricController(_CompiledBaseline):
    """The geometric controller of Sreenath, Lee and Kumar ("Geometric control and
    differential flatness of a quadrotor UAV with a cable-suspended load", CDC 2013; the
    paper's refs. [6, 7]): load position on R^3 -> cable attitude on S^2 -> quadrotor attitude
    on SO(3), with feed-forward from the flatness map of the reference.

    With e_x = x_L - x_d, e_v = v_L - v_d (load position loop),
    ``A = -k_x e_x - k_v e_v + (m_B + m_L)(a_d + g e3) + m_B l (p', p') p`` and the commanded cable
    direction ``p_c = -A / ‖A‖``. On S^2, ``e_p = p × (p × p_c)``,
    ``e_p' = p' - (p_c × p_c') × p``, and the force the drone must apply is
    ``F = (A, p) p - F_pd - F_ff`` with ``F_pd = -k_q e_p - k_w e_p'`` and
    ``F_ff = m_B l (p, p_c × p_c') (p × p') + m_B l (p_c × p_c'') × p``. Thrust
    ``f = (F, R e3)``; the commanded attitude has ``b3 = F / ‖F‖`` and the reference yaw (Z-Y-X,
    as in :mod:`hierlin.quadload.flatness`). On SO(3) (Lee, Leok and McClamroch 2010):
    ``e_R = 1/2 vee(R_c^T R - R^T R_c)``, ``e_W = Omega - R^T R_c Omega_c`` and
    ``M = -k_R e_R - k_W e_W + Omega × J Omega - J (hat(Omega) R^T R_c Omega_c - R^T R_c Omega_c')``.

    The derivatives of the commanded quantities (p_c', p_c'', Omega_c, Omega_c') are taken from
    the reference's flatness map (the feed-forward), not by differentiating the controller.

    Parameters
    ----------
    model : QuadLoad
    reference : Reference
    k_x, k_v, k_q, k_w, k_R, k_W : float, optional
        Gains; the defaults give natural frequencies of about 2, 6 and 25 rad/s for the load,
        cable and attitude loops (damping 0.9) on the vehicle's masses and inertia.
    backend : {"auto", "compiled", "python"}
        The compiled law (:mod:`hierlin.codegen.baseline_kernel`) or the Python formulas;
        "auto" (default) compiles where a C compiler is available and the reference has a C
        form (see the module docstring).
    """

    #: A static state feedback: it keeps no state between calls (docs/contracts.md).
    stateful = False

    _WHO = "geometric controller"

    def __init__(self, model: QuadLoad, reference: Reference, *, k_x=None, k_v=None, k_q=None,
                 k_w=None, k_R=None, k_W=None, backend: str = "auto"):
        require_quadload(model)
        if not isinstance(reference, Reference):
            raise InvalidInputError(f"reference must be a hierlin Reference; got {type(reference).__name__}")
        self.model, self.reference = model, reference
        P = model.params
        m, mBl = P.m_total, P.m_B * P.l
        J = np.diag(P.J)
        z = 0.9
        self.k_x = 4.0 * m if k_x is None else float(k_x)
        self.k_v = 2 * z * 2.0 * m if k_v is None else float(k_v)
        self.k_q = 36.0 * mBl if k_q is None else float(k_q)
        self.k_w = 2 * z * 6.0 * mBl if k_w is None else float(k_w)
        self.k_R = 625.0 * J if k_R is None else np.broadcast_to(np.asarray(k_R, dtype=float), (3,))
        self.k_W = 2 * z * 25.0 * J if k_W is None else np.broadcast_to(np.asarray(k_W, dtype=float), (3,))
        self.gains = (np.array([self.k_x, self.k_v]), np.array([self.k_q, self.k_w]),
                      np.concatenate([self.k_R, self.k_W]))
        self._ev = _compiled_law("geometric", model, reference, np.concatenate(
            [[self.k_x, self.k_v, self.k_q, self.k_w], self.k_R, self.k_W]), backend)

    @property
    def backend(self) -> str:
        """"compiled" (the generated C answers the calls) or "python"."""
        return "python" if self._ev is None else "compiled"

    def control_unchecked(self, t, x):
        """u at (t, x) without validating x: for a loop that validated its state (x a
        C-contiguous float64 array of shape (19,), t a float)."""
        return self._unchecked(t, x)

    def _python_control(self, t, x):
        P = self.model.params
        D = reference_jet(self.reference, np.array([float(t)]), 6)
        fs = flat_reference(self.reference, float(t), P)
        xr = fs.x[0]
        R = np.array(quat_to_rot(*x[QUAT]))
        W, xL, vL, p, w = x[OMEGA_B], x[X_L], x[V_L], x[CABLE], x[OMEGA]
        pdot = np.cross(w, p)
        e3 = np.array([0, 0, 1.0])
        # load position on R^3
        A = (-self.k_x * (xL - D[0, 0, FLAT_POSITION]) - self.k_v * (vL - D[0, 1, FLAT_POSITION])
             + P.m_total * (D[0, 2, FLAT_POSITION] + P.g * e3) + P.m_B * P.l * (pdot @ pdot) * p)
        p_c = -A / np.linalg.norm(A)
        pc_d, pc_dd = fs.p_derivs[0, 1], fs.p_derivs[0, 2]  # feed-forward from the flatness map
        # cable attitude on S^2
        e_p = np.cross(p, np.cross(p, p_c))
        e_pd = pdot - np.cross(np.cross(p_c, pc_d), p)
        F_pd = -self.k_q * e_p - self.k_w * e_pd
        F_ff = (P.m_B * P.l * (p @ np.cross(p_c, pc_d)) * np.cross(p, pdot)
                + P.m_B * P.l * np.cross(np.cross(p_c, pc_dd), p))
        F = (A @ p) * p - F_pd - F_ff
        f = float(F @ R[:, 2])
        # quadrotor attitude on SO(3)
        b3 = F / np.linalg.norm(F)
        psi = D[0, 0, 3]
        n = np.array([-np.sin(psi), np.cos(psi), 0.0])
        b1 = np.cross(n, b3)
        b1 /= np.linalg.norm(b1)
        R_c = np.column_stack([b1, np.cross(b3, b1), b3])
        W_c, Wd_c = xr[OMEGA_B], fs.Omega_dot[0]
        J = P.J
        e_R = 0.5 * _vee(R_c.T @ R - R.T @ R_c)
        RtRc = R.T @ R_c
        e_W = W - RtRc @ W_c
        M = (-self.k_R * e_R - self.k_W * e_W + np.cross(W, J @ W)
             - J @ (_hat(W) @ RtRc @ W_c - RtRc @ Wd_c))
        return np.concatenate([[f], M])

    def __call__(self, t, x):
        """u = [f, M] at (t, x).

        Parameters
        ----------
        t : float or array_like, (N,)
            Time in s (a scalar for a batch: one time for all states).
        x : array_like, (19,) or (N, 19)

        Returns
        -------
        numpy.ndarray, (4,) or (N, 4)

        Raises
        ------
        InvalidInputError
            A bad state or time.
        SingularStateError
            The reference's flatness map is singular at t, or u is not finite (the commanded
            cable direction or thrust direction is undefined at x).
        """
        return self._dispatch(t, x)

    def __repr__(self):
        return f"GeometricController(model={self.model!r}, reference={self.reference!r})"
