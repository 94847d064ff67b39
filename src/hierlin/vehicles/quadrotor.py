"""The bare quadrotor (no load), a second system for the same engine (paper ref. [14]).

State x in R^13 (float64)::

    x[0:4]   q = (q0, q1, q2, q3)  unit quaternion, scalar first; R(q) body -> world
    x[4:7]   Omega_B               angular velocity, body frame   [rad/s]
    x[7:10]  x_B                   position, world frame          [m]
    x[10:13] v_B                   velocity, world frame          [m/s]

Input u = [f, M1, M2, M3]. Dynamics: q' = 1/2 q ⊗ (0, Omega_B),
J_B Omega_B' + Omega_B × J_B Omega_B = M, x_B' = v_B, m_B v_B' = f R e3 - m_B g e3.

Hierarchy: layer 1 = altitude h1 = z_B - z_d with f (relative degree 2); layer 2 = h2 = x_B - x_d,
h3 = y_B - y_d (relative degree 4) and h4 = psi - psi_d (2) with the moments; dimension 12.
"""

from __future__ import annotations

import math

import numpy as np
import symengine as se

from hierlin.control.linearizing import LinearizingController
from hierlin.errors import InvalidInputError
from hierlin.constraints import UnitNorm
from hierlin.engine.linearization import Layer, linearize
from hierlin.quadload.model import model_constants, rigid_body_drift
from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.state import (MANIFOLD_TOL, as_float_array, position_yaw_outputs, quat_to_rot,
                                    validate_input, yaw_of_quat)
from hierlin.engine.symbolic import ControlAffineSystem, signal

__all__ = ["Quadrotor", "quadrotor_layers", "quadrotor_controller"]

STATE_NAMES = ("q0", "q1", "q2", "q3", "Omega_B1", "Omega_B2", "Omega_B3",
               "x_B1", "x_B2", "x_B3", "v_B1", "v_B2", "v_B3")


def quadrotor_fields(x, params: QuadLoadParams, exact: bool = False):
    """Drift and input fields of the bare quadrotor, component by component (m_B, J_B, g of
    ``params`` are used; the load parameters are ignored)."""
    q0, q1, q2, q3, W1, W2, W3, _, _, _, vx, vy, vz = x
    m_B, _, _, g, J, Jinv = model_constants(params, exact)
    R = quat_to_rot(q0, q1, q2, q3)
    qdot, Wdot = rigid_body_drift(q0, q1, q2, q3, [W1, W2, W3], J, Jinv)
    f0 = qdot + Wdot + [vx, vy, vz] + [0, 0, -g]
    g_thrust = [0] * 10 + [R[0][2] / m_B, R[1][2] / m_B, R[2][2] / m_B]
    g_moments = [[0] * 4 + [Jinv[0, k], Jinv[1, k], Jinv[2, k]] + [0] * 6 for k in range(3)]
    return f0, [g_thrust] + g_moments


class Quadrotor:
    """The bare quadrotor plant (13 states); parameters from :class:`QuadLoadParams` (m_B, J_B,
    g)."""

    state_dim = 13
    input_dim = 4
    state_names = STATE_NAMES
    input_names = ("f", "M1", "M2", "M3")
    _CONSTRAINTS = (UnitNorm(0, 4, "q"),)

    def __init__(self, params: QuadLoadParams | None = None):
        self.params = params or QuadLoadParams()

    def validate_state(self, x, name: str = "x", *, tol: float = MANIFOLD_TOL) -> np.ndarray:
        """Shape (13,) or (N, 13), finite, | ‖q‖ - 1 | <= tol."""
        arr = as_float_array(x, name)
        if arr.ndim not in (1, 2) or arr.shape[-1] != 13:
            raise InvalidInputError(f"{name} must have shape (13,) or (N, 13) [q, Omega_B, x_B, v_B]; got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise InvalidInputError(f"{name} contains NaN or Inf; pass finite values")
        err = np.abs(np.linalg.norm(arr[..., 0:4], axis=-1) - 1.0)
        if np.any(err > tol):
            raise InvalidInputError(f"{name}: |‖q‖ - 1| = {np.max(err):.3e} exceeds tol = {tol:.1e}; normalize q")
        return arr

    def dynamics(self, x, u) -> np.ndarray:
        """xdot, shape (13,) or (N, 13)."""
        return self.dynamics_unchecked(self.validate_state(x), validate_input(u))

    def dynamics_unchecked(self, x, u):
        if x.ndim == 1:
            f0, g = quadrotor_fields(x.tolist(), self.params)
            uu = u.tolist()
            return np.array([f0[i] + sum(g[k][i] * uu[k] for k in range(4)) for i in range(13)], dtype=float)
        f0, g = quadrotor_fields(list(x.T), self.params)
        out = [f0[i] + sum(g[k][i] * u[:, k] for k in range(4)) for i in range(13)]
        return np.stack([np.broadcast_to(np.asarray(c, float), (x.shape[0],)) for c in out], axis=-1)

    def project(self, x) -> np.ndarray:
        """q scaled to unit norm (a new array)."""
        x = np.array(x, dtype=float)
        x[..., 0:4] /= np.linalg.norm(x[..., 0:4], axis=-1, keepdims=True)
        return x

    def constraints(self) -> tuple:
        """‖q‖ = 1."""
        return self._CONSTRAINTS

    def monitor_specs(self) -> tuple:
        """None of its own (no cable)."""
        return ()

    def monitor_values(self, t, x, u) -> np.ndarray:
        return np.zeros(np.shape(x)[:-1] + (0,))

    def tracking_outputs(self, t, x, reference) -> np.ndarray:
        """(z_B - z_d, x_B - x_d, y_B - y_d, psi - psi_d) (psi wrapped), shape (K, 4)."""
        return position_yaw_outputs(t, x, reference, 7)

    def symbolic(self) -> ControlAffineSystem:
        return ControlAffineSystem.from_fields("quadrotor", STATE_NAMES, ("f", "M1", "M2", "M3"),
                                               lambda xs: quadrotor_fields(xs, self.params, exact=True),
                                               constraints=self._CONSTRAINTS)


def quadrotor_layers(states) -> tuple:
    """Layer 1: z_B - z_d with f; layer 2: x_B - x_d, y_B - y_d, psi - psi_d with M."""
    psi = yaw_of_quat(states[0:4], atan2=se.atan2)
    return (
        Layer((states[9] - signal("z_d"),), ("f",), name="altitude"),
        Layer((states[7] - signal("x_d"), states[8] - signal("y_d"), psi - signal("psi_d")),
              ("M1", "M2", "M3"), name="position and yaw"),
    )


def quadrotor_controller(model: Quadrotor, reference, gains=None, *,
                         backend: str = "auto") -> LinearizingController:
    """The hierarchical-linearization controller of the bare quadrotor, built by the engine
    (``backend`` as for :class:`~hierlin.control.linearizing.LinearizingController`)."""
    system = model.symbolic()
    lin = linearize(system, quadrotor_layers(system.states))
    return LinearizingController(lin, reference, gains, state_validator=model.validate_state,
                                 periodic_outputs={3: 2 * math.pi}, backend=backend,
                                 state_checks={"unit": [(0, 4)], "ortho": [], "tol": MANIFOLD_TOL})
