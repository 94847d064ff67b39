"""Controllers to compare with, on the same interface as the hierarchical controller
(``ctrl(t, x) -> u``, ``ctrl.control_unchecked(t, x)``, ``ctrl.reference``), usable with every
option of :func:`hierlin.simulate`.

* :class:`HoverLQR` — the linearization of eqs. (1)-(7) at hover with an LQR on 16 minimal
  coordinates, tracking the reference's position and velocity: the simple baseline.
* :class:`SampledDataController` — the hierarchical law made aware of the sample-and-hold: the
  held input is the average (Simpson) of the continuous law along the closed-loop trajectory
  that the model predicts over the coming control period (RK4), so that the hold's first-order
  lag (an effective delay of half a period) cancels.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from .errors import InvalidInputError
from .model import QuadLoad
from .references import Reference
from .state import quat_to_rot, validate_state

__all__ = ["HoverLQR", "SampledDataController"]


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


class HoverLQR:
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
    """

    def __init__(self, model: QuadLoad, reference: Reference, Q=None, R=None, *,
                 feedforward: bool = False):
        if not isinstance(model, QuadLoad):
            raise InvalidInputError(f"model must be a QuadLoad; got {type(model).__name__}")
        if not isinstance(reference, Reference):
            raise InvalidInputError(f"reference must be a hierlin Reference; got {type(reference).__name__}")
        self.model = model
        self.reference = reference
        self.feedforward = bool(feedforward)
        P = model.params
        self.u_hover = np.array([P.m_total * P.g, 0.0, 0.0, 0.0])
        if Q is None:
            Q = np.ones(16)
            Q[6:9] = 10.0
        Q = np.diag(Q) if np.ndim(Q) == 1 else np.asarray(Q, dtype=float)
        if R is None:
            R = np.array([1.0, 100.0, 100.0, 100.0])
        R = np.diag(R) if np.ndim(R) == 1 else np.asarray(R, dtype=float)
        A, B = self.linearization()
        S = scipy.linalg.solve_continuous_are(A, B, Q, R)
        self.K = np.linalg.solve(R, B.T @ S)
        self.A, self.B = A, B
        self.gains = (self.K.copy(),)

    @staticmethod
    def _chart(delta, psi=0.0):
        q = _quat_mul(np.array([np.cos(psi / 2), 0, 0, np.sin(psi / 2)]), _quat_exp(delta[0:3]))
        p12 = delta[12:14]
        p = np.array([p12[0], p12[1], -np.sqrt(max(1e-12, 1 - p12 @ p12))])
        w12 = delta[14:16]
        w3 = -(p[0] * w12[0] + p[1] * w12[1]) / p[2]
        return np.concatenate([q, delta[3:6], delta[6:9], delta[9:12], p, [w12[0], w12[1], w3]])

    @staticmethod
    def _coords(x, psi=0.0):
        qy = np.array([np.cos(psi / 2), 0, 0, -np.sin(psi / 2)])
        return np.concatenate([_quat_log(_quat_mul(qy, x[0:4])), x[4:7], x[7:10], x[10:13],
                               x[13:15], x[16:18]])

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
        if self.feedforward:
            from .flatness import flat_to_state

            D = self.reference.derivatives(np.array([float(t)]), 6)
            fs = flat_to_state(D[:, :, 0:3], D[:, 0:3, 3], self.model.params)
            xr, ur = fs.x[0], fs.u[0]
            qr_inv = np.array([xr[0], -xr[1], -xr[2], -xr[3]])
            delta = np.concatenate([_quat_log(_quat_mul(qr_inv, x[0:4])), x[4:7] - xr[4:7],
                                    x[7:10] - xr[7:10], x[10:13] - xr[10:13],
                                    x[13:15] - xr[13:15], x[16:18] - xr[16:18]])
            return ur - self.K @ delta
        r = self.reference.derivatives(float(t), 2)
        psi = r[0, 3]
        delta = self._coords(x, psi)
        delta[6:9] -= r[0, 0:3]
        delta[9:12] -= r[1, 0:3]
        u = self.u_hover - self.K @ delta
        u[0] += self.model.params.m_total * r[2, 2]  # vertical feed-forward
        return u

    def __call__(self, t, x):
        """u = u_hover - K delta(x - x_d(t)) (+ m z_d'' on the thrust)."""
        x = validate_state(x)
        if x.ndim == 2:
            tt = np.broadcast_to(np.asarray(t, dtype=float), (x.shape[0],))
            return np.array([self.control_unchecked(ti, xi) for ti, xi in zip(tt, x)])
        return self.control_unchecked(t, x)

    def __repr__(self):
        return f"HoverLQR(model={self.model!r}, reference={self.reference!r})"


class SampledDataController:
    """The hierarchical law for sample-and-hold at ``rate`` Hz: the held input is the Simpson
    average of the continuous law along the model-predicted closed loop over the next period.

    Parameters
    ----------
    controller : HierarchicalController
    rate : float
        Control rate in Hz (use the same in ``simulate(..., control_rate=rate)``).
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
        n = self.substeps
        w = np.ones(n + 1)
        w[1:-1:2], w[2:-1:2] = 4.0, 2.0
        self._w = w / (3.0 * n)

    def control_unchecked(self, t, x):
        c, m = self.controller, self.model
        h = 1.0 / self.rate / self.substeps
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
