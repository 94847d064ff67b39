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


def _windowed_chain(M, Ma, a0, tau, w):
    """(jets (K, 7), xi (K, r)) of one chain under conditional integration: closed by
    (z, xi) -> Ma while it integrates (z = 0 at each start), by M otherwise; it starts
    integrating where |h| <= w and stops where |h| > 2 w (switches located to the samples tau,
    times from t0, nondecreasing)."""
    K, r = len(tau), len(a0)
    jets, xi = np.empty((K, 7)), np.empty((K, r))
    k, start, state, on = 0, 0.0, np.asarray(a0, dtype=float), abs(float(a0[0])) <= w
    while k < K:
        seg = tau[k:] - start
        if on:
            s = linear_response(Ma, np.concatenate([[0.0], state]), seg)
            J, X = output_jets(Ma, s, 7)[:, 1:], s[:, 1:]
            switch = np.abs(X[:, 0]) > 2.0 * w
        else:
            X = linear_response(M, state, seg)
            J = output_jets(M, X, 6)
            switch = np.abs(X[:, 0]) <= w
        j = max(1, int(np.argmax(switch))) if switch.any() else len(seg)
        jets[k:k + j], xi[k:k + j] = J[:j], X[:j]
        if k + j < K:
            start, state, on = float(tau[k + j]), X[j], not on
        k += j
    return jets, xi


def analytic_solution(controller, x0, t, *, t0: float = 0.0, augmented=None, integral_window=None,
                      xi0=None) -> AnalyticSolution:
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
    augmented : sequence of 4, optional
        Per chain None (the chain closed by the controller's row F_i) or the (r_i + 1)-square
        closed-loop matrix of (z_i, xi_i) under integral action, z_i' = h_i, z_i(t0) = 0 (the
        robust law's chains from a reset: :func:`hierlin.control.robust.integral_gains`); the
        outputs' derivatives are then h_i^(k) = z_i^(k+1) of that system.
    integral_window : sequence of 4 floats, optional
        With ``augmented``: conditional integration as the robust law does it (its
        ``integral_window``): a chain integrates (from z_i = 0) while |h_i| is within the window
        and stops beyond twice it, closed by F_i until it comes back within the window; the
        switches are located to the samples ``t``. Without it an augmented chain integrates
        throughout.
    xi0 : sequence of 4 arrays, optional
        The chain states at t0 (default: the controller's at x0, eqs. 19-22). Another law on the
        same chains realizes them otherwise: layer 2's h^(4), h^(5) read the thrust's
        derivatives, i.e. layer 1's law (the robust law's, :meth:`hierlin.control.robust.
        RobustController.chain_state`).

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
        which = "nonnegative times" if t0 == 0 else f"times >= t0 = {t0:g} s"
        raise InvalidInputError(f"t must be a 1-D array of finite {which}; got shape {t.shape}"
                                + ("" if t.ndim != 1 or not np.all(np.isfinite(t)) else f", min {t.min():g} s"))
    if xi0 is None:
        xi0 = tuple(np.array(a) for a in controller.diagnostics(t0, x0).xi)
    else:
        xi0 = tuple(np.array(a, dtype=float) for a in xi0)
        want = tuple(M.shape[0] for M in controller.closed_loop)
        if tuple(a.shape for a in xi0) != tuple((r,) for r in want) or not all(np.all(np.isfinite(a)) for a in xi0):
            raise InvalidInputError(f"xi0 must be {len(want)} finite chain states of lengths {list(want)}; got shapes "
                                    f"{[a.shape for a in xi0]}")
    Ms = controller.closed_loop
    ref = controller.reference.derivatives(t, 6)              # (K, 7, 4)
    flat = ref.copy()
    xis, hs = [], []
    if augmented is None:
        augmented = (None,) * len(Ms)
    if integral_window is not None and (len(integral_window) != len(Ms)
                                        or not all(float(w) > 0 for w in integral_window)):
        raise InvalidInputError(f"integral_window must be {len(Ms)} positive numbers (one per chain); "
                                f"got {integral_window!r}")
    if len(augmented) != len(Ms):
        raise InvalidInputError(f"augmented must give one entry (None or a matrix) per chain ({len(Ms)}); "
                                f"got {len(augmented)}")
    for i, (M, a0, Ma) in enumerate(zip(Ms, xi0, augmented)):
        if Ma is None:
            xi = linear_response(M, a0, t - t0)  # exp(M t) xi(0): eigendecomposition, or expm where ill-conditioned
            jets = output_jets(M, xi, 6)                            # (K, 7)
        else:
            Ma = np.asarray(Ma, dtype=float)
            if Ma.shape != (len(a0) + 1,) * 2:
                raise InvalidInputError(f"augmented[{i}] must be the ({len(a0) + 1}, {len(a0) + 1}) matrix of (z, xi) "
                                        f"of chain {i + 1}; got shape {Ma.shape}")
            if integral_window is not None:
                jets, xi = _windowed_chain(M, Ma, a0, t - t0, float(integral_window[i]))
            else:
                s = linear_response(Ma, np.concatenate([[0.0], a0]), t - t0)
                jets = output_jets(Ma, s, 7)[:, 1:]                    # h^(k) = z^(k+1)
                xi = s[:, 1:]
        flat[:, :, _OUTPUT_COLUMN[i]] += jets
        xis.append(xi)
        hs.append(xi[:, 0])
    x_L_derivs = flat[:, :, 0:3]
    psi_derivs = flat[:, 0:3, 3]
    fs = flat_to_state(x_L_derivs, psi_derivs, controller.model.params, t=t)
    return AnalyticSolution(t=t, x=fs.x, u=fs.u, xi=tuple(xis), h=np.stack(hs, axis=-1), flat=fs,
                            x_L_derivs=x_L_derivs, psi_derivs=psi_derivs, xi0=xi0)
