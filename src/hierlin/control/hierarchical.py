"""The paper's controller: :class:`HierarchicalController` for the quadrotor with a suspended
load (paper §3.2: layer 1 the load altitude with the thrust, layer 2 the horizontal load
position and the yaw with the three moments), built by the engine and realized by
:class:`~hierlin.control.linearizing.LinearizingController`.

State x in R^19 = [q (4, scalar first), Omega_B (3, body), x_L (3), v_L (3), p (3, unit),
omega (3, (p, omega) = 0)]; input u = [f, M1, M2, M3].
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Sequence

import numpy as np
import symengine as se

from hierlin._version import __version__
from hierlin.codegen.abi import FLIGHT_MONITORS_HIERARCHICAL
from hierlin.codegen.build import cache_key, lookup
from hierlin.constraints import MonitorSpec
from hierlin.engine.linearization import Layer, Linearization, linearize
from hierlin.engine.symbolic import signal
from hierlin.errors import InvalidInputError, SingularStateError
from hierlin.quadload.model import QuadLoad, require_quadload
from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.singularity import CONDITION_TEXT, physical_conditions
from hierlin.quadload.state import MANIFOLD_TOL, QUAT, validate_state, yaw_of_quat
from hierlin.references.base import Reference, reference_jet
from hierlin.status import Status
from hierlin.control.linearizing import Diagnostics, LinearizingController
from hierlin.control.protocols import FlightKernel

__all__ = ["HierarchicalController", "quad_load_layers"]

_TWO_PI = 2.0 * math.pi


def quad_load_layers(states) -> tuple:
    """The paper's layers (§3.2) over the 19 state symbols.

    Layer 1: h1 = x_Lz - z_d with the thrust f. Layer 2: h2 = x_Lx - x_d, h3 = x_Ly - y_d,
    h4 = psi - psi_d with M1, M2, M3.
    """
    q = states[QUAT]
    psi = yaw_of_quat(q, atan2=se.atan2)
    layer1 = Layer(outputs=(states[9] - signal("z_d"),), inputs=("f",), name="layer 1",
                   output_names=("h1",), virtual_inputs=("v1",))
    layer2 = Layer(outputs=(states[7] - signal("x_d"), states[8] - signal("y_d"), psi - signal("psi_d")),
                   inputs=("M1", "M2", "M3"), name="layer 2", output_names=("h2", "h3", "h4"),
                   virtual_inputs=("v2", "v3", "v4"))
    return layer1, layer2


@functools.lru_cache(maxsize=16)
def _quad_load_linearization(params: QuadLoadParams) -> Linearization:
    system = QuadLoad(params).symbolic()
    return linearize(system, quad_load_layers(system.states))


#: Bump when the engine, the paper's layers or the generated code change in a way the package
#: version does not show (the version is in the cache key too).
ENGINE_REVISION = 2

_QL_LAW: dict = {}

#: An input beyond this many hover thrusts (m g, and m g l for the moments) is refused as a
#: singular state: at pitch 90 deg in floating point the law asks for f = -1e16 N, at zero
#: thrust for moments of 1e14 N m; an aggressive real manoeuvre needs tens.
INPUT_BOUND_FACTOR = 1e4


class HierarchicalController(LinearizingController):
    """The paper's controller (eqs. 9, 10, 13, 14) for :class:`~hierlin.quadload.model.QuadLoad`.

    Parameters
    ----------
    model : QuadLoad
    reference : Reference
        E.g. :class:`~hierlin.references.base.Saddle`.
    gains : sequence of 4, optional
        Gains of the chains h1 (r = 2), h2, h3 (r = 6), h4 (r = 2); each None (LQR with Q = I,
        R = 1, the paper's choice), ``LQR(Q, R)``, ``Poles([...])`` or an explicit row.
    singular_tol : float
        See :class:`LinearizingController`.
    condition_tol : float
        A state where |R(3,3)|, R11^2 + R21^2 or the thrust f / (m g) is at most this is singular
        (default 1e-9: far below any flyable state, far above rounding).
    backend : {"auto", "compiled", "python"}
        "compiled": generated C built with the system compiler (cached on disk, see
        :mod:`hierlin.codegen.build`); "python": generated Python only; "auto" (default): compiled
        when a C compiler is available, else Python with a warning.

    Examples
    --------
    >>> import hierlin as hl
    >>> ctrl = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(period=7.0))
    >>> ctrl.relative_degrees, ctrl.dimension
    (((2,), (6, 6, 2)), 16)
    """

    def __init__(self, model: QuadLoad, reference: Reference, gains: Sequence | None = None, *,
                 singular_tol: float = 1e-12, condition_tol: float = 1e-9, backend: str = "auto"):
        require_quadload(model)
        if isinstance(condition_tol, bool) or not isinstance(condition_tol, (int, float)) \
                or not 0 <= condition_tol < 1:
            raise InvalidInputError(f"condition_tol must be in [0, 1); got {condition_tol!r}")
        self.condition_tol = float(condition_tol)
        self.model = model
        params = model.params
        checks = {"unit": [(0, 4), (13, 3)], "ortho": [(13, 16)], "tol": MANIFOLD_TOL}
        scale = params.m_total * params.g  # the hover thrust
        common = dict(state_validator=validate_state, periodic_outputs={3: _TWO_PI},
                      input_bound=(INPUT_BOUND_FACTOR * scale,) + (INPUT_BOUND_FACTOR * scale * params.l,) * 3,
                      singular_tol=singular_tol, state_checks=checks,
                      _lin_factory=lambda: _quad_load_linearization(params))
        key = None
        module = law = None
        if backend != "python":
            key = cache_key({"system": "quad_load", "layers": "paper", "params": params.as_dict(),
                             "version": __version__, "revision": ENGINE_REVISION})
            hit = lookup(key)
            if hit is not None:
                module, meta = hit
                law = _QL_LAW.setdefault(key, meta["law"])
        lin = None if law is not None else _quad_load_linearization(params)
        super().__init__(lin, reference, gains, backend=backend, _law=law, _module=module,
                         _cache_key=key, **common)

    def _check_conditions(self, d: Diagnostics, x):
        """Beyond the determinants: a state within ``condition_tol`` of R(3,3) = 0, of
        R11^2 + R21^2 = 0 or of zero thrust (f / m g) is singular, with its own name: the law's
        input there is not one a vehicle can apply (at pitch 90 deg in floating point R(3,3) =
        -2e-16 and f = -1e16 N)."""
        X = np.atleast_2d(np.asarray(x, dtype=float))
        U = np.atleast_2d(np.asarray(d.u, dtype=float))
        q0, q1, q2, q3 = X[:, 0], X[:, 1], X[:, 2], X[:, 3]
        P = self.model.params
        # the yaw coordinate first: at pitch +-90 deg R(3,3) = cos(pitch) cos(roll) vanishes too,
        # and the undefined yaw angle is the more specific reason
        vals = {"yaw": np.sqrt((1.0 - 2.0 * (q2 ** 2 + q3 ** 2)) ** 2 + (2.0 * (q1 * q2 + q0 * q3)) ** 2),
                "R33": 1.0 - 2.0 * (q1 ** 2 + q2 ** 2),
                "thrust": U[:, 0] / (P.m_total * P.g)}
        for name, v in vals.items():
            bad = np.abs(v) <= self.condition_tol
            if np.any(bad):
                k = int(np.argmax(bad))
                tk = float(np.ravel(np.broadcast_to(d.t, bad.shape))[k])
                where = "" if np.ndim(x) == 1 else f" (row {k})"
                raise SingularStateError(
                    f"the state is singular at t = {tk:.6g}{where}: {CONDITION_TEXT[name]} "
                    f"({name} = {float(v[k]):.3e}, within condition_tol = {self.condition_tol:.0e})",
                    which=name, value=float(v[k]), t=tk, condition=name, state=X[k].copy())

    def singular_condition(self, t, x):
        """The condition of §3.3 nearest to zero at (t, x): N1 = x_Lz'' + g (relative to g),
        p3, R(3,3) or (p, R e3)."""
        P = self.model.params
        ref = self.reference.derivatives(float(t), 2)
        xi1 = np.array([x[9] - ref[0, 2], x[12] - ref[1, 2]])
        N1 = float(self._F[0] @ xi1) + P.g + float(ref[2, 2])
        cond = physical_conditions(x, N1, P)
        scaled = {k: abs(float(v)) / (P.g if k == "N1" else 1.0) for k, v in cond.items()}
        name = min(scaled, key=scaled.get)
        return name, f"{CONDITION_TEXT[name]} ({name} = {float(cond[name]):.3e})"

    _SPECS = (
        MonitorSpec("beta1", Status.SINGULAR_BETA1,
                    "p3 = 0 or (p, R e3) = 0: the load level with the drone or in its rotor plane", sign=1),
        MonitorSpec("det_beta2", Status.SINGULAR_DECOUPLING, "the layer-2 decoupling matrix is singular",
                    sign=1, symbol="det beta2"),
        MonitorSpec("R33", Status.SINGULAR_DECOUPLING, "the thrust lies in the horizontal plane",
                    sign=1, symbol="R(3,3)"),
        MonitorSpec("N1", Status.SINGULAR_DECOUPLING,
                    "N1 = x_Lz'' + g: the load in free fall; the cable goes slack", sign=1),
        MonitorSpec("thrust", Status.SINGULAR_DECOUPLING,
                    "zero thrust: N2 = f p3 (p, R e3) vanishes with f", sign=1, symbol="f / (m g)"),
        MonitorSpec("yaw", Status.SINGULAR_DECOUPLING,
                    "pitch at +-90 deg: the yaw angle is undefined", sign=1, symbol="sqrt(R11^2 + R21^2)"),
    )

    def flight_kernel(self) -> FlightKernel | None:
        """:meth:`LinearizingController.flight_kernel`, the C loop computing this class's
        physical monitors too (not a subclass's, which may change them)."""
        fk = super().flight_kernel()
        if fk is None or type(self) is not HierarchicalController:
            return fk
        return dataclasses.replace(fk, monitors=FLIGHT_MONITORS_HIERARCHICAL)

    def monitor_specs(self) -> tuple:
        """("beta1", "det_beta2", "R33", "N1", "thrust", "yaw"), all positive at hover and on
        regular trajectories: the decoupling determinants; the two conditions of §3.3 that
        det(beta2) does not show by a sign change: R(3,3) = 0 (thrust in the horizontal plane;
        the Z-Y-X yaw output is singular there too, so det beta2 need not vanish) and
        N1 = v1 + g + z_d'' = x_Lz'' + g = 0 (free fall; a double root of det beta2, and on the
        closed loop the tension is m_L N1 / |p3|); and the two the paper's list misses: zero
        thrust f = 0 (N2 = f p3 (p, R e3) = 0 with layer 1 regular) and
        sqrt(R11^2 + R21^2) = |cos(pitch)| = 0 (pitch +-90 deg, the yaw coordinate's own
        singularity; R(3,3) = cos(pitch) cos(roll) vanishes there too, so it never comes first
        in a simulation, but a state there is refused under its own name)."""
        return self._SPECS

    def monitor_values(self, t, x, d: Diagnostics) -> list:
        """[beta1, det beta2, R(3,3), N1, f / (m g), sqrt(R11^2 + R21^2)] at (t, x) from the
        diagnostics d of the same point."""
        vals = super().monitor_values(t, x, d)
        q0, q1, q2, q3 = float(x[0]), float(x[1]), float(x[2]), float(x[3])
        zdd = getattr(d, "zdd", None)   # the robust law's C has it at hand
        if zdd is None:
            zdd = self._zdd(float(t))
        P = self.model.params
        R11, R21 = 1.0 - 2.0 * (q2 * q2 + q3 * q3), 2.0 * (q1 * q2 + q0 * q3)
        return vals + [1.0 - 2.0 * (q1 * q1 + q2 * q2), float(d.v[0]) + P.g + zdd,
                       float(d.u[0]) / (P.m_total * P.g), math.sqrt(R11 * R11 + R21 * R21)]

    monitors = monitor_values

    #: (t, sign of t, reference, z_d''(t)) of the last :meth:`_zdd`.
    _zdd_last = None

    def _zdd(self, t: float) -> float:
        """z_d'' at the instant t, from the reference's jet (:func:`reference_jet`). Under a
        supervised law a held loop asks twice at every control instant (its watch at the end of a
        period, then the hand-back at the start of the next), so the last instant's value is kept
        (one tuple, replaced whole: safe for threads sharing the law)."""
        last = self._zdd_last
        sign = math.copysign(1.0, t)
        if last is not None and last[0] == t and last[1] == sign and last[2] is self.reference:
            return last[3]
        zdd = float(reference_jet(self.reference, t, 2)[2, 2])
        self._zdd_last = (t, sign, self.reference, zdd)
        return zdd

    def monitor_values_batch(self, t, X, traj=None) -> np.ndarray:
        """[beta1, det beta2, R(3,3), N1, f / (m g), sqrt(R11^2 + R21^2)] along samples, (K, 6)."""
        t = np.asarray(t, dtype=float)
        U, xi, dets = traj if traj is not None else self.trajectory_values(t, X)
        zdd = reference_jet(self.reference, t, 2)[:, 2, 2]
        P = self.model.params
        q0, q1, q2, q3 = X[:, 0], X[:, 1], X[:, 2], X[:, 3]
        R33 = 1.0 - 2.0 * (q1 ** 2 + q2 ** 2)
        R11, R21 = 1.0 - 2.0 * (q2 ** 2 + q3 ** 2), 2.0 * (q1 * q2 + q0 * q3)
        N1 = xi[0] @ self._F[0] + P.g + zdd
        return np.column_stack([np.asarray(dets, dtype=float), R33, N1, U[:, 0] / (P.m_total * P.g),
                                np.sqrt(R11 ** 2 + R21 ** 2)])

    def __repr__(self):
        return (f"HierarchicalController(model={self.model!r}, reference={self.reference!r}, "
                f"gains={[F.round(4).tolist() for F in self._F]}, backend={self.backend!r})")
