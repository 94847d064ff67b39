"""A user's own system as a plant: :class:`SystemPlant` wraps a
:class:`~hierlin.engine.symbolic.ControlAffineSystem` (the same object the engine linearizes)
in the Plant contract of :mod:`hierlin.control.protocols`, with numeric dynamics generated from
its expressions and the constraints it declares — and no others.

``simulate(system, ctrl, x0, t_end)`` wraps a ControlAffineSystem this way by itself; see
``docs/own-system.md`` (a planar quadrotor with a thrust extension).
"""

from __future__ import annotations

import numpy as np
import symengine as se

from hierlin.codegen.python import generate_python
from hierlin.constraints import Orthogonal, UnitNorm, check_constraints
from hierlin.engine.symbolic import ControlAffineSystem
from hierlin.errors import InvalidInputError

__all__ = ["SystemPlant", "MANIFOLD_TOL"]

#: Largest constraint violation a state may have (as for the quad-load).
MANIFOLD_TOL = 1e-9


class SystemPlant:
    """The Plant of a :class:`~hierlin.engine.symbolic.ControlAffineSystem`.

    Parameters
    ----------
    system : ControlAffineSystem
        xdot = f(x) + sum_i g_i(x) u_i; its ``constraints`` are the plant's.

    Examples
    --------
    >>> import hierlin as hl
    >>> sys = hl.ControlAffineSystem.from_fields("integrator", ["p", "v"], ["a"],
    ...                                          lambda x: ([x[1], 0], [[0, 1]]))
    >>> SystemPlant(sys).dynamics_unchecked(np.array([0.0, 2.0]), np.array([3.0])).tolist()
    [2.0, 3.0]
    """

    def __init__(self, system: ControlAffineSystem):
        if not isinstance(system, ControlAffineSystem):
            raise InvalidInputError(f"system must be a ControlAffineSystem; got {type(system).__name__}")
        self.system = system
        self.state_dim = len(system.states)
        self.input_dim = len(system.inputs)
        self.state_names = tuple(str(s) for s in system.states)
        self.input_names = tuple(system.inputs)
        us = [se.Symbol(f"u_in{i}") for i in range(self.input_dim)]
        exprs = [d + sum((g[k] * us[i] for i, g in enumerate(system.fields)), se.Integer(0))
                 for k, d in enumerate(system.drift)]
        self._fn = generate_python(exprs, list(system.states) + us, name="dynamics")

    def __repr__(self):
        return f"SystemPlant({self.system.name!r}, states={self.state_names}, inputs={self.input_names})"

    def validate_state(self, x, name: str = "x", *, tol: float = MANIFOLD_TOL) -> np.ndarray:
        """A float64 copy of x, shape (n,) or (N, n), finite, within ``tol`` of the constraints."""
        try:
            arr = np.array(x, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"{name} must be an array of {self.state_dim} numbers {self.state_names}; "
                                    f"got {x!r}") from exc
        if arr.ndim not in (1, 2) or arr.shape[-1] != self.state_dim:
            raise InvalidInputError(f"{name} must have shape ({self.state_dim},) or (N, {self.state_dim}) "
                                    f"{list(self.state_names)}; got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise InvalidInputError(f"{name} contains NaN or Inf; pass finite values")
        check_constraints(self.system.constraints, arr, name, tol)
        return arr

    def dynamics_unchecked(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """xdot for a state (n,) and an input (m,), or batches (K, n), (K, m)."""
        if x.ndim == 1:
            return np.array(self._fn.scalar(*x.tolist(), *np.asarray(u, dtype=float).tolist()), dtype=float)
        out = self._fn.vector(*x.T, *np.asarray(u, dtype=float).T)
        return np.stack([np.broadcast_to(np.asarray(c, dtype=float), (x.shape[0],)) for c in out], axis=-1)

    def dynamics(self, x, u) -> np.ndarray:
        """xdot with x and u validated."""
        x = self.validate_state(x)
        u = np.array(u, dtype=float)
        if u.shape[-1:] != (self.input_dim,) or not np.all(np.isfinite(u)):
            raise InvalidInputError(f"u must be finite with {self.input_dim} entries {self.input_names}; got {u!r}")
        return self.dynamics_unchecked(x, u)

    def project(self, x) -> np.ndarray:
        """The nearest state on the declared constraints (unit blocks scaled, orthogonal
        components removed); a new array."""
        x = np.array(x, dtype=float)
        for c in self.system.constraints:
            if isinstance(c, UnitNorm):
                blk = x[..., c.start:c.start + c.length]
                x[..., c.start:c.start + c.length] = blk / np.linalg.norm(blk, axis=-1, keepdims=True)
        for c in self.system.constraints:
            if isinstance(c, Orthogonal):
                a, b = x[..., c.a:c.a + 3], x[..., c.b:c.b + 3]
                x[..., c.b:c.b + 3] = b - np.sum(a * b, axis=-1, keepdims=True) * a / np.sum(a * a, axis=-1, keepdims=True)
        return x

    def constraints(self) -> tuple:
        """The system's declared constraints."""
        return self.system.constraints

    def monitor_specs(self) -> tuple:
        """None: a user's system declares its conditions through its controller's monitors."""
        return ()

    def monitor_values(self, t, x, u) -> np.ndarray:
        return np.zeros(np.shape(x)[:-1] + (0,))

    def symbolic(self) -> ControlAffineSystem:
        """The system itself."""
        return self.system
