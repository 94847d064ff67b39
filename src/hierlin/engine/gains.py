"""Gains for the Brunovsky chains: LQR (the paper's default, Q = I, R = 1), pole placement, or
explicit rows.

A chain of relative degree r is ``xi' = A xi + B v`` with A the r x r upper shift and
B = e_r (eqs. 8, 15-17); the law is ``v = F xi`` with F a row of length r.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from hierlin.errors import InvalidInputError

__all__ = ["brunovsky", "lqr_gain", "pole_gain", "LQR", "Poles", "resolve_gain",
           "closed_loop_matrix"]


def brunovsky(r: int) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the r-th order integrator chain (Brunovsky canonical form).

    Parameters
    ----------
    r : int
        Chain length (the relative degree), at least 1.

    Returns
    -------
    (numpy.ndarray (r, r), numpy.ndarray (r, 1))
        A with ones on the superdiagonal, B = e_r.
    """
    if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or r < 1:
        raise InvalidInputError(f"relative degree r must be a positive integer; got {r!r}")
    A = np.eye(r, k=1)
    B = np.zeros((r, 1))
    B[-1, 0] = 1.0
    return A, B


def closed_loop_matrix(F) -> np.ndarray:
    """A + B F for the chain whose length is len(F)."""
    F = np.asarray(F, dtype=float)
    A, B = brunovsky(F.size)
    return A + B @ F[None, :]


def lqr_gain(r: int, Q=None, R: float = 1.0) -> np.ndarray:
    """LQR gain F (v = F xi) of the r-th order chain minimizing the integral of
    xi^T Q xi + R v^2.

    Parameters
    ----------
    r : int
        Chain length (relative degree).
    Q : array_like, shape (r, r) or (r,), optional
        State weight, symmetric positive semidefinite (default identity, as in the paper);
        a vector is a diagonal.
    R : float
        Input weight, positive (default 1).

    Returns
    -------
    numpy.ndarray, shape (r,)
        For r = 2 and the defaults: [-1, -sqrt(3)].
    """
    A, B = brunovsky(r)
    Q = np.eye(r) if Q is None else np.asarray(Q, dtype=float)
    if Q.ndim == 1:
        Q = np.diag(Q)
    if Q.shape != (r, r) or not np.all(np.isfinite(Q)) or not np.allclose(Q, Q.T):
        raise InvalidInputError(f"Q must be a symmetric finite {r}x{r} matrix; got {Q.tolist()}")
    if np.linalg.eigvalsh(Q).min() < -1e-12:
        raise InvalidInputError("Q must be positive semidefinite")
    if isinstance(R, bool) or not np.isscalar(R) or not np.isfinite(R) or R <= 0:
        raise InvalidInputError(f"R must be a positive number; got R = {R!r}")
    P = scipy.linalg.solve_continuous_are(A, B, Q, np.array([[float(R)]]))
    return -(B.T @ P / float(R)).ravel()


def pole_gain(poles) -> np.ndarray:
    """Gain F placing the eigenvalues of A + B F at ``poles`` (complex poles in conjugate
    pairs; repeated poles allowed). For a chain, the characteristic polynomial of A + B F is
    s^r - F[r-1] s^(r-1) - ... - F[0], so F is minus the coefficients of prod (s - p_k).

    Parameters
    ----------
    poles : sequence of complex
        The eigenvalues of A + B F, one per chain state (complex ones in conjugate pairs).

    Returns
    -------
    numpy.ndarray, shape (len(poles),)
    """
    poles = np.atleast_1d(np.asarray(poles, dtype=complex))
    if poles.ndim != 1 or poles.size == 0 or not np.all(np.isfinite(poles)):
        raise InvalidInputError(f"poles must be a nonempty list of finite numbers; got {poles!r}")
    coeffs = np.poly(poles)
    if np.max(np.abs(coeffs.imag)) > 1e-9 * np.max(np.abs(coeffs)):
        raise InvalidInputError(f"complex poles must come in conjugate pairs; got {poles.tolist()}")
    return -coeffs.real[1:][::-1].copy()


@dataclass(frozen=True)
class LQR:
    """Gain design by LQR for one chain (:func:`lqr_gain`).

    Parameters
    ----------
    Q : array_like, shape (r, r) or (r,), optional
        State weight, symmetric positive semidefinite; None: the identity (as in the paper), a
        vector: a diagonal.
    R : float
        Input weight, positive (default 1).
    """

    Q: object = None
    R: float = 1.0


@dataclass(frozen=True)
class Poles:
    """Gain design by pole placement for one chain.

    Parameters
    ----------
    poles : sequence of complex
        The eigenvalues of A + B F (as many as the chain's length; complex ones in pairs).
    """

    poles: tuple

    def __post_init__(self):
        object.__setattr__(self, "poles", tuple(complex(p) for p in np.atleast_1d(self.poles)))


def resolve_gain(spec, r: int, name: str) -> np.ndarray:
    """Turn a gain spec (None, LQR, Poles or an explicit row) into a Hurwitz row of length r."""
    if spec is None:
        F = lqr_gain(r)
    elif isinstance(spec, LQR):
        F = lqr_gain(r, spec.Q, spec.R)
    elif isinstance(spec, Poles):
        if len(spec.poles) != r:
            raise InvalidInputError(f"{name}: {len(spec.poles)} poles given for a chain of length {r}")
        F = pole_gain(spec.poles)
    else:
        try:
            F = np.array(spec, dtype=float).ravel()
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"{name}: gain must be a row of {r} numbers, LQR(...) or Poles(...); got {spec!r}") from exc
        if F.size != r or not np.all(np.isfinite(F)):
            raise InvalidInputError(
                f"{name}: gain must be a finite row of length {r} (the relative degree); got {spec!r}"
            )
    eig = np.linalg.eigvals(closed_loop_matrix(F))
    if np.max(eig.real) >= 0:
        raise InvalidInputError(
            f"{name}: gain {F.tolist()} does not make A + B F Hurwitz (eigenvalues "
            f"{np.round(eig, 4).tolist()}); the exact linearization would then be unstable"
        )
    return F
