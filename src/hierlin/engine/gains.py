"""Gains for the Brunovsky chains: LQR (the paper's default, Q = I, R = 1), pole placement, or
explicit rows.

A chain of relative degree r is ``xi' = A xi + B v`` with A the r x r upper shift and
B = e_r (eqs. 8, 15-17); the law is ``v = F xi`` with F a row of length r.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from hierlin.errors import InvalidInputError

__all__ = ["brunovsky", "linear_response", "lqr_gain", "pole_gain", "LQR", "Poles", "resolve_gain", "resolve_gains",
           "closed_loop_matrix", "LQR_RATIO_RANGE", "MAX_POLE"]

#: The range of R / lambda_max(Q) in which the Riccati solve is accurate: at both ends the gain
#: is still the optimum to 1e-6 (tests/test_gains.py); far beyond it SciPy's solve loses its
#: accuracy and then fails outright (docs/bad-inputs.md has the measured residuals).
LQR_RATIO_RANGE = (1e-8, 1e8)
#: The largest |pole| accepted, in rad/s (a chain's gain grows like |pole|^r).
MAX_POLE = 1e6


def _real_number(v) -> bool:
    return not isinstance(v, (bool, np.bool_)) and isinstance(v, (int, float, np.integer, np.floating))


def _lqr_weights(Q, R, r: int | None = None) -> tuple[np.ndarray | None, float]:
    """Q (as a float array, or None for the identity) and R validated; with ``r``, Q's shape
    checked against the chain length."""
    if not _real_number(R) or not np.isfinite(R) or R <= 0:
        raise InvalidInputError(
            f"R must be a positive number; got R = {R!r} (R weighs v^2 in the LQR cost)")
    R = float(R)
    if Q is not None:
        try:
            Qa = np.array(Q, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(
                f"Q must be a symmetric positive semidefinite matrix of numbers or a vector of its "
                f"diagonal; got Q = {Q!r:.200}") from exc
        if Qa.ndim == 1:
            Qa = np.diag(Qa)
        if Qa.ndim != 2 or Qa.shape[0] != Qa.shape[1] or Qa.size == 0 or not np.all(np.isfinite(Qa)):
            raise InvalidInputError(
                f"Q must be a finite square matrix or a vector of its diagonal; got shape "
                f"{np.shape(Q)}")
        if r is not None and Qa.shape != (r, r):
            raise InvalidInputError(f"Q must be {r}x{r} for a chain of length {r}; got {Qa.shape}")
        if not np.allclose(Qa, Qa.T, rtol=1e-12, atol=0):
            raise InvalidInputError(f"Q must be symmetric; got {Qa.tolist()}")
        eig = np.linalg.eigvalsh(Qa)
        if eig.min() < -1e-12 * max(eig.max(), 0.0) or eig.max() <= 0:
            raise InvalidInputError(
                f"Q must be positive semidefinite and nonzero (Q = 0 gives the gain 0, which "
                f"does not stabilize); its eigenvalues are {eig.tolist()}")
        q = float(eig.max())
    else:
        Qa, q = None, 1.0
    lo, hi = LQR_RATIO_RANGE
    if not lo <= R / q <= hi:
        raise InvalidInputError(
            f"R = {R!r} is out of range for Q (R / lambda_max(Q) = {R / q:.3g}); the Riccati "
            f"equation is solved accurately only for R / lambda_max(Q) in [{lo:g}, {hi:g}]: "
            f"bring R and Q closer (only their ratio matters), or give the gain as Poles(...)")
    return Qa, R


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
    Qa, R = _lqr_weights(Q, R, r)
    Qa = np.eye(r) if Qa is None else Qa
    q = float(np.linalg.eigvalsh(Qa).max())
    Qn, Rn = Qa / q, R / q                # the same gain; P scaled by 1/q
    try:
        P = scipy.linalg.solve_continuous_are(A, B, Qn, np.array([[Rn]]))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise InvalidInputError(
            f"the LQR Riccati equation has no stabilizing solution for Q = {Qa.tolist()}, "
            f"R = {R!r} ({exc}); check that (A, Q) is detectable, or give the gain as Poles(...)"
        ) from exc
    F = -(B.T @ P / Rn).ravel()
    res = A.T @ P + P @ A - P @ B @ B.T @ P / Rn + Qn
    scale = 1.0 + np.abs(P @ B @ B.T @ P / Rn).max()
    if not np.all(np.isfinite(F)) or np.abs(res).max() > 1e-6 * scale:
        raise InvalidInputError(
            f"the LQR Riccati solution for Q = {Qa.tolist()}, R = {R!r} is inaccurate (relative "
            f"residual {np.abs(res).max() / scale:.1e}); bring R / lambda_max(Q) nearer 1")
    return F


def _poles_array(poles) -> np.ndarray:
    """Poles as a 1-D complex array, refused unless numbers with negative real parts, at most
    MAX_POLE in magnitude, complex ones in conjugate pairs."""
    arr = np.atleast_1d(np.asarray(poles, dtype=object))
    if arr.ndim != 1 or arr.size == 0 or not all(
            isinstance(p, (int, float, complex, np.number)) and not isinstance(p, (bool, np.bool_))
            for p in arr):
        raise InvalidInputError(
            f"poles must be a nonempty list of numbers (eigenvalues of A + B F, in rad/s); got "
            f"{poles!r:.200}")
    arr = arr.astype(complex)
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"poles must be finite; got {arr.tolist()}")
    if np.any(arr.real >= 0):
        raise InvalidInputError(
            f"poles must have negative real parts (a stable chain); got {arr.tolist()}")
    if np.abs(arr).max() > MAX_POLE:
        raise InvalidInputError(
            f"poles must be at most {MAX_POLE:g} rad/s in magnitude (the gain grows like "
            f"|pole|^r); got {arr.tolist()}")
    return arr


def pole_gain(poles) -> np.ndarray:
    """Gain F placing the eigenvalues of A + B F at ``poles`` (complex poles in conjugate
    pairs; repeated poles allowed). For a chain, the characteristic polynomial of A + B F is
    s^r - F[r-1] s^(r-1) - ... - F[0], so F is minus the coefficients of prod (s - p_k).

    Parameters
    ----------
    poles : sequence of complex
        Negative real parts, magnitudes at most ``MAX_POLE`` (1e6 rad/s).
    """
    poles = _poles_array(poles)
    coeffs = np.poly(poles)
    if np.max(np.abs(coeffs.imag)) > 1e-9 * np.max(np.abs(coeffs)):
        raise InvalidInputError(f"complex poles must come in conjugate pairs; got {poles.tolist()}")
    return -coeffs.real[1:][::-1].copy()


@dataclass(frozen=True)
class LQR:
    """Gain design by LQR for one chain, validated when built.

    Parameters
    ----------
    Q : array_like, optional
        State weight, symmetric positive semidefinite and nonzero, (r, r) or its diagonal
        (r,) (default None: the identity).
    R : float
        Input weight, positive; R / lambda_max(Q) in ``LQR_RATIO_RANGE`` ([1e-8, 1e8]).
    """

    Q: object = None
    R: float = 1.0

    def __post_init__(self):
        Qa, R = _lqr_weights(self.Q, self.R)
        object.__setattr__(self, "R", R)
        if Qa is not None:
            q = np.asarray(self.Q, dtype=float)
            object.__setattr__(self, "Q", tuple(q.tolist()) if q.ndim == 1
                               else tuple(map(tuple, q.tolist())))


@dataclass(frozen=True)
class Poles:
    """Gain design by pole placement for one chain.

    Parameters
    ----------
    poles : sequence of complex
        The eigenvalues of A + B F (as many as the chain's length; complex ones in pairs), in
        rad/s: negative real parts, magnitudes at most ``MAX_POLE`` (1e6).
    """

    poles: tuple

    def __post_init__(self):
        object.__setattr__(self, "poles", tuple(complex(p) for p in _poles_array(self.poles)))


@functools.lru_cache(maxsize=None)
def _default_lqr_gain(r: int) -> np.ndarray:
    """lqr_gain(r) with the default weights (Q = I, R = 1), solved once per chain length: every
    controller built with the default gains asks for the same few (read-only; callers copy)."""
    F = lqr_gain(r)
    F.flags.writeable = False
    return F


_GAIN_FORMS = "None (LQR with Q = I, R = 1), hl.LQR(Q, R), hl.Poles([...]) or a row of numbers"


def resolve_gain(spec, r: int, name: str) -> np.ndarray:
    """Turn a gain spec (None, LQR, Poles or an explicit row) into a Hurwitz row of length r."""
    if spec is None:
        F = _default_lqr_gain(int(r)).copy()
    elif isinstance(spec, LQR):
        F = lqr_gain(r, spec.Q, spec.R)
    elif isinstance(spec, Poles):
        if len(spec.poles) != r:
            raise InvalidInputError(
                f"{name}: {len(spec.poles)} poles given for a chain of length {r}; give {r}")
        F = pole_gain(spec.poles)
    elif isinstance(spec, (str, bytes)):
        raise InvalidInputError(
            f"{name}: a gain is {_GAIN_FORMS}; got the string {spec!r}"
            + (" (for LQR, pass None or hl.LQR())" if str(spec).lower().strip() == "lqr" else ""))
    else:
        try:
            F = np.array(spec, dtype=float).ravel()
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(
                f"{name}: a gain is {_GAIN_FORMS} (of length {r}); got {spec!r:.200}") from exc
        if F.size != r or not np.all(np.isfinite(F)):
            raise InvalidInputError(
                f"{name}: gain must be a finite row of length {r} (the relative degree); got {spec!r}"
            )
    if not np.all(np.isfinite(F)):
        raise InvalidInputError(f"{name}: the gain {F.tolist()} is not finite; use smaller poles or weights")
    eig = np.linalg.eigvals(closed_loop_matrix(F))
    if np.max(eig.real) >= 0:
        raise InvalidInputError(
            f"{name}: gain {F.tolist()} does not make A + B F Hurwitz (eigenvalues "
            f"{np.round(eig, 4).tolist()}); the exact linearization would then be unstable"
        )
    return F


def resolve_gains(gains, degrees, names) -> tuple:
    """The ``gains=`` argument of a controller as one Hurwitz row per output.

    Parameters
    ----------
    gains : None or sequence
        None (LQR with Q = I, R = 1 on every chain) or one entry per output, in order, each
        None, :class:`LQR`, :class:`Poles` or an explicit row of length r_i.
    degrees : sequence of int
        The relative degrees r_i.
    names : sequence of str
        The outputs' names (for the messages).

    Returns
    -------
    tuple of numpy.ndarray
    """
    n = len(degrees)
    expect = (f"gains must be None or a list with one entry per output ({n}: "
              f"{', '.join(map(str, names))}), each {_GAIN_FORMS}")
    if gains is None:
        gains = [None] * n
    elif isinstance(gains, (str, bytes)):
        raise InvalidInputError(
            f"{expect}; got the string {gains!r}"
            + (f" (for LQR on every chain, pass gains=None or [hl.LQR()] * {n})"
               if str(gains).lower().strip() == "lqr" else ""))
    elif isinstance(gains, (LQR, Poles)):
        raise InvalidInputError(f"{expect}; got a single {type(gains).__name__} (for every chain: "
                                f"[{type(gains).__name__}(...)] * {n})")
    elif isinstance(gains, dict) or not hasattr(gains, "__iter__"):
        raise InvalidInputError(f"{expect}; got {gains!r:.200}")
    gains = list(gains)
    if len(gains) != n:
        raise InvalidInputError(f"gains must have one entry per output ({n}); got {len(gains)}")
    return tuple(resolve_gain(g, r, f"gains[{i}] ({names[i]})")
                 for i, (g, r) in enumerate(zip(gains, degrees)))


@functools.lru_cache(maxsize=1024)
def _expm_of_step(h: str, M_bytes: bytes, shape: tuple) -> np.ndarray:
    """scipy.linalg.expm(h * M) of the step h (``float.hex``: -0.0 is its own key) and the matrix
    M (float64, C order, given by its bytes), kept: the closed forms of the supervised law's
    capture tests step the same few chains over the same grid of spacings at every test
    (read-only; callers only multiply by it)."""
    M = np.frombuffer(M_bytes, dtype=np.float64).reshape(shape)
    E = scipy.linalg.expm(float.fromhex(h) * M)
    E.flags.writeable = False
    return E


def linear_response(closed_loop: np.ndarray, xi0: np.ndarray, t: np.ndarray) -> np.ndarray:
    """exp(M t) xi0 for each time in t; returns (len(t), r).

    By the eigendecomposition M = V diag(w) V^-1 when V is well conditioned (cond <= 1e3: the
    error is then below ~1e-13 |xi0|, checked against scipy.linalg.expm in the tests), else by
    scipy.linalg.expm (repeated or close poles, e.g. Poles([-1, -1])): stepping from sample to
    sample with one exponential per distinct spacing when the times have few distinct spacings
    (a grid; K steps add ~K 1e-16 relative), at every time otherwise.
    """
    t = np.asarray(t, dtype=float)
    M = np.asarray(closed_loop, dtype=float)
    xi0 = np.asarray(xi0, dtype=float)
    w, V = np.linalg.eig(M)
    if np.linalg.cond(V) <= 1e3:
        c = np.linalg.solve(V, xi0.astype(complex))
        return ((np.exp(np.outer(t, w)) * c) @ V.T).real
    if t.size > 1:
        steps, which = np.unique(np.diff(t), return_inverse=True)
        if steps.size <= 64:
            key = (M.tobytes(), M.shape)
            E = [_expm_of_step(float(h).hex(), *key) for h in steps]
            out = np.empty((t.size, xi0.size))
            out[0] = _expm_of_step(float(t[0]).hex(), *key) @ xi0
            for k, j in enumerate(which):
                out[k + 1] = E[j] @ out[k]
            return out
    E = scipy.linalg.expm(t[:, None, None] * M[None])
    return E @ xi0
