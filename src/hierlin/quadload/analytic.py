"""The closed-loop solution in closed form (paper §4).

Because the closed loop *is* four linear systems, ``xi_i(t) = exp((A_i + B_i F_i) t) xi_i(0)``,
and every derivative of every output follows, ``h_i^(k)(t) = e1^T (A_i + B_i F_i)^k xi_i(t)``.
Adding the reference gives the flat outputs (x_L and six derivatives, psi and two), and the
flatness map (:mod:`hierlin.quadload.flatness`) gives the full state and the input: the trajectory of
the nonlinear closed loop, without integrating it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hierlin.engine.gains import linear_response
from hierlin.errors import InvalidInputError
from hierlin.quadload.flatness import FlatState, flat_to_state

__all__ = ["AnalyticSolution", "analytic_solution", "output_jets"]

#: Outputs of the quad-load controller -> flat output columns (x, y, z, psi): h1 is z, h2 x, h3 y, h4 psi.
_OUTPUT_COLUMN = (2, 0, 1, 3)


@dataclass(frozen=True)
class AnalyticSolution:
    """The closed-loop solution from the linear responses and the flatness map.

    Attributes
    ----------
    t : numpy.ndarray, (K,)
    x : numpy.ndarray, (K, 19)
    u : numpy.ndarray, (K, 4)
    xi : tuple of numpy.ndarray
        xi_i(t), shapes (K, 2), (K, 6), (K, 6), (K, 2).
    h : numpy.ndarray, (K, 4)
    flat : FlatState
        The flatness map's output (tension, x_B, R, N1 besides x and u).
    x_L_derivs : numpy.ndarray, (K, 7, 3)
    psi_derivs : numpy.ndarray, (K, 3)
    xi0 : tuple of numpy.ndarray
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    xi: tuple
    h: np.ndarray
    flat: FlatState
    x_L_derivs: np.ndarray
    psi_derivs: np.ndarray
    xi0: tuple


def output_jets(closed_loop: np.ndarray, xi: np.ndarray, order: int) -> np.ndarray:
    """h^(k) = e1^T M^k xi for k = 0..order; xi (K, r) -> (K, order + 1)."""
    r = closed_loop.shape[0]
    rows, P = [], np.eye(r)
    for _ in range(order + 1):
        rows.append(P[0])
        P = closed_loop @ P
    return xi @ np.array(rows).T


def analytic_solution(controller, x0, t, *, t0: float = 0.0) -> AnalyticSolution:
    """Closed-loop trajectory of the paper's controller from ``x0`` at times ``t``.

    Parameters
    ----------
    controller : HierarchicalController
    x0 : array_like, (19,)
        Initial state, at time ``t0``; xi_i(t0) are computed from it by the controller (eqs.
        19-22).
    t : array_like, (K,)
        Times in s (>= t0).
    t0 : float
        The time of ``x0`` (default 0): the closed loop from a state met later in a flight,
        ``xi_i(t) = exp((A_i + B_i F_i)(t - t0)) xi_i(t0)`` against the reference at t (the
        supervisor's capture test, :mod:`hierlin.control.supervised`).

    Returns
    -------
    AnalyticSolution

    Raises
    ------
    SingularStateError
        When the solution meets a singularity of the flatness map (free fall, zero thrust,
        thrust in the horizontal plane).
    """
    t = np.asarray(t, dtype=float)
    if isinstance(t0, bool) or not isinstance(t0, (int, float, np.floating, np.integer)) or not np.isfinite(t0):
        raise InvalidInputError(f"t0 must be a finite time in s (the time of x0); got t0 = {t0!r}")
    t0 = float(t0)
    if t.ndim != 1 or not np.all(np.isfinite(t)) or np.any(t < t0):
        raise InvalidInputError(f"t must be a 1-D array of finite times >= t0 = {t0:g} s; got shape {t.shape}"
                                + ("" if t.ndim != 1 or not np.all(np.isfinite(t)) else f", min {t.min():g} s"))
    d0 = controller.diagnostics(t0, x0)
    xi0 = tuple(np.array(a) for a in d0.xi)
    Ms = controller.closed_loop
    ref = controller.reference.derivatives(t, 6)              # (K, 7, 4)
    flat = ref.copy()
    xis, hs = [], []
    for i, (M, a0) in enumerate(zip(Ms, xi0)):
        xi = linear_response(M, a0, t - t0)  # exp(M t) xi(0): eigendecomposition, or expm where ill-conditioned
        jets = output_jets(M, xi, 6)                            # (K, 7)
        flat[:, :, _OUTPUT_COLUMN[i]] += jets
        xis.append(xi)
        hs.append(xi[:, 0])
    x_L_derivs = flat[:, :, 0:3]
    psi_derivs = flat[:, 0:3, 3]
    fs = flat_to_state(x_L_derivs, psi_derivs, controller.model.params, t=t)
    return AnalyticSolution(t=t, x=fs.x, u=fs.u, xi=tuple(xis), h=np.stack(hs, axis=-1), flat=fs,
                            x_L_derivs=x_L_derivs, psi_derivs=psi_derivs, xi0=xi0)
