"""References beyond the saddle: circle, figure-eight, a smooth step, and piecewise polynomials
through waypoints. All supply analytic derivatives to any order.

Smoothness the controller needs (measured by the engine, ``Linearization.signal_orders``): the
law uses x_d, y_d and z_d with derivatives up to order 6 and psi_d up to order 2. For u(t) to be
continuous, x_d, y_d, z_d must be C^6 and psi_d C^2. (z_d enters layer 1's thrust with its
second derivative and is differentiated four more times by layer 2, so order 6, like x and y;
v1's derivatives come from eq. 13 and ask nothing more of the reference.)

:class:`Waypoints` builds, per axis, the piecewise polynomial of degree 2r - 1 that minimizes
the integral of the squared r-th derivative through the waypoints, rest to rest (derivatives
1..r-1 zero at both ends). Its optimality conditions make it C^(2r-2) at interior waypoints; it
is then held at the last waypoint, so the junction with the hold is C^(r-1). The default r = 7
("minimum 7th derivative", degree 13) is therefore C^6 everywhere — what the law needs; r = 4
(minimum snap) would leave jumps in the 5th and 6th derivatives at the ends.
"""

from __future__ import annotations

import csv
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.linalg

from hierlin.errors import InvalidInputError, PlausibilityWarning
from hierlin.references.base import (Reference, check_period, cos_derivatives, validate_order, validate_time,
                                     validate_yaw, MAX_ABS_YAW)
from hierlin.references.c_form import piecewise_polynomial_c_form, sinusoids_c_form

__all__ = ["Circle", "FigureEight", "Step", "Waypoints", "min_derivative_spline", "load_waypoints", "optimal_times",
           "spline_cost", "excursion", "ALLOCATIONS", "MAX_PLAUSIBLE_YAW_RATE"]


def _positive(name, v):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v) or v <= 0:
        raise InvalidInputError(f"{name} must be a positive finite number; got {name} = {v!r}")
    return float(v)


def _finite(name, v):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v):
        raise InvalidInputError(f"{name} must be a finite number; got {name} = {v!r}")
    return float(v)


@dataclass(frozen=True)
class Circle(Reference):
    """A horizontal circle: x_d = c_x + r cos(2 pi t / T), y_d = c_y + r sin(2 pi t / T),
    z_d = height, psi_d = yaw.

    Parameters
    ----------
    period : float
        T in s.
    radius : float
        r in m.
    center : tuple of 2 floats
        (c_x, c_y) in m.
    height : float
        z_d in m.
    yaw : float
        psi_d in rad, |yaw| <= 2 pi (a larger value is refused as probably in degrees).
    """

    period: float = 8.0
    radius: float = 2.0
    center: tuple = (0.0, 0.0)
    height: float = 0.0
    yaw: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "period", check_period(self.period))
        object.__setattr__(self, "radius", _positive("radius", self.radius))
        c = np.asarray(self.center, dtype=float)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise InvalidInputError(f"center must be 2 finite numbers in m; got {self.center!r}")
        object.__setattr__(self, "center", tuple(float(v) for v in c))
        object.__setattr__(self, "height", _finite("height", self.height))
        object.__setattr__(self, "yaw", validate_yaw(self.yaw))

    def c_form(self) -> tuple[int, np.ndarray]:
        """Sum of sinusoids (:func:`~hierlin.references.c_form.sinusoids_c_form`): x = c_x +
        r cos(w t), y = c_y + r cos(w t - pi/2), z and psi constant."""
        w = 2 * np.pi / self.period
        return sinusoids_c_form([(self.center[0], [(self.radius, w, 0.0)]),
                                 (self.center[1], [(self.radius, w, -np.pi / 2)]),
                                 (self.height, []), (self.yaw, [])])

    def derivatives(self, t, order: int) -> np.ndarray:
        t, order = validate_time(t), validate_order(order)
        w = 2 * np.pi / self.period
        out = np.zeros(t.shape + (order + 1, 4))
        out[..., 0] = cos_derivatives(t, self.radius, w, 0.0, order)
        out[..., 1] = cos_derivatives(t, self.radius, w, -np.pi / 2, order)
        out[..., 0, 0] += self.center[0]
        out[..., 0, 1] += self.center[1]
        out[..., 0, 2] = self.height
        out[..., 0, 3] = self.yaw
        return out

    def with_period(self, period: float) -> "Circle":
        return Circle(period, self.radius, self.center, self.height, self.yaw)


@dataclass(frozen=True)
class FigureEight(Reference):
    """A figure-eight (lemniscate of Gerono): x_d = a sin(w t), y_d = (a/2) sin(2 w t),
    z_d = height + b sin(w t), w = 2 pi / T, psi_d = yaw.

    Parameters
    ----------
    period : float
        T in s.
    size : float
        a in m.
    height : float
        Mean altitude in m.
    climb : float
        b in m (vertical amplitude, default 0).
    yaw : float
        psi_d in rad, |yaw| <= 2 pi (a larger value is refused as probably in degrees).
    """

    period: float = 10.0
    size: float = 2.0
    height: float = 0.0
    climb: float = 0.0
    yaw: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "period", check_period(self.period))
        object.__setattr__(self, "size", _positive("size", self.size))
        for name in ("height", "climb"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))
        object.__setattr__(self, "yaw", validate_yaw(self.yaw))

    def c_form(self) -> tuple[int, np.ndarray]:
        """Sum of sinusoids (:func:`~hierlin.references.c_form.sinusoids_c_form`), each sine
        written sin(a) = cos(a - pi/2) as in :meth:`derivatives`."""
        w = 2 * np.pi / self.period
        return sinusoids_c_form([(0.0, [(self.size, w, -np.pi / 2)]),
                                 (0.0, [(self.size / 2, 2 * w, -np.pi / 2)]),
                                 (self.height, [(self.climb, w, -np.pi / 2)]),
                                 (self.yaw, [])])

    def derivatives(self, t, order: int) -> np.ndarray:
        t, order = validate_time(t), validate_order(order)
        w = 2 * np.pi / self.period
        out = np.zeros(t.shape + (order + 1, 4))
        out[..., 0] = cos_derivatives(t, self.size, w, -np.pi / 2, order)
        out[..., 1] = cos_derivatives(t, self.size / 2, 2 * w, -np.pi / 2, order)
        out[..., 2] = cos_derivatives(t, self.climb, w, -np.pi / 2, order)
        out[..., 0, 2] += self.height
        out[..., 0, 3] = self.yaw
        return out

    def with_period(self, period: float) -> "FigureEight":
        return FigureEight(period, self.size, self.height, self.climb, self.yaw)


# ---------------------------------------------------------------------------------------------
# Minimum-derivative splines, solved as a banded system
# ---------------------------------------------------------------------------------------------

#: Largest minimized derivative r accepted (polynomial degree 2r - 1 = 19 in the monomial basis
#: on [0, 1]; beyond it the refined solve stops converging on some even knots; default 7).
R_MAX = 10
#: Largest |coordinate| of a waypoint (m for x, y, z; rad for psi).
MAX_COORDINATE = 1e6
#: Shortest segment, relative to the total time of the path.
MIN_SEGMENT_FRACTION = 1e-9
#: Shortest segment in s.
MIN_SEGMENT_DURATION = 1e-6
#: Largest derivative (any order up to the degree, SI units) a waypoint spline may reach.
MAX_DERIVATIVE = 1e100
#: Iterative refinement of the spline solve: at most this many steps, until the error left
#: (the last correction times the observed contraction rate) is at most REFINE_TOL of the
#: largest coefficient of each column.
REFINE_STEPS = 10
REFINE_TOL = 1e-13


def _available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux: MemAvailable), or None if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


def spline_memory_estimate(n_points: int, r: int = 7, n_columns: int = 4) -> int:
    """Bytes that building a spline through ``n_points`` waypoints needs at its peak, an upper
    estimate (6.1 kB per waypoint for r = 7 and 4 columns, 10.2 kB for r = 10; checked against
    tracemalloc in tests/test_references_bad_inputs.py and docs/trajectories.md).

    Per segment: the LU band, (3r + 1) x 2r doubles; the right-hand side, solution,
    correction, residual and coefficients, 5 x 2r x n_columns doubles; three rows of 2r - 1
    extended-precision weights; about 200 bytes of Python tuples (``points``, ``times``)."""
    nc = 2 * r
    per_segment = 8 * nc * (3 * r + 1) + 8 * nc * n_columns * 5 + 16 * (nc - 1) * 3 + 200
    return int(1.1 * per_segment * max(n_points - 1, 1)) + (1 << 20)


def _check_memory(n_points: int, r: int, n_columns: int) -> None:
    need = spline_memory_estimate(n_points, r, n_columns)
    have = _available_memory()
    if have is not None and need > have:
        raise InvalidInputError(
            f"{n_points} waypoints need about {need / 2**30:.1f} GiB for the spline solve "
            f"(r = {r}), but only {have / 2**30:.1f} GiB of memory is available; thin the "
            f"waypoints or split the path into several shorter Waypoints references")


def _validate_r(r) -> int:
    if isinstance(r, bool) or not isinstance(r, (int, np.integer)):
        if isinstance(r, (float, np.floating)) and np.isfinite(r) and float(r).is_integer():
            r = int(r)
        else:
            raise InvalidInputError(
                f"r must be a whole number between 1 and {R_MAX} (the derivative minimized; "
                f"7 gives C^6); got r = {r!r}")
    if not 1 <= r <= R_MAX:
        raise InvalidInputError(
            f"r must be a whole number between 1 and {R_MAX} (the derivative minimized; 7 gives "
            f"C^6); got r = {r!r}")
    return int(r)


def _derivatives_at_one(X: np.ndarray) -> np.ndarray:
    """T[k] = sum_j j!/(j-k)! X[j]: the derivatives at tau = 1 of the polynomials
    sum_j X[j] tau^j (coefficients along axis 0), computed in X's dtype by repeated synthetic
    division (the Taylor coefficients at 1) times k!."""
    T = X.copy()
    nc = X.shape[0]
    for k in range(nc - 1):
        for j in range(nc - 2, k - 1, -1):
            T[j] += T[j + 1]
    for k in range(2, nc):
        T[k] *= math.factorial(k)
    return T


def _solve_spline(h: np.ndarray, V: np.ndarray, r: int) -> np.ndarray:
    """The minimum-r-th-derivative splines of the columns of V (n + 1, m) on segments of
    durations ``h`` (n,): coefficients (m, n, 2r), segment i in tau = (t - t_i) / h_i.

    The optimality conditions form the collocation system of the dense formulation: per
    segment p_i(0) = v_i and p_i(1) = v_{i+1}; at each interior knot the derivatives 1..2r-2
    continuous; rest to rest at both ends. Continuity of order k at knot i + 1 is written in
    the time unit hbar = mean segment duration, sum_j j!/(j-k)! c_ij / (h_i/hbar)^k =
    k! c_{i+1,k} / (h_{i+1}/hbar)^k: the same equations for any time unit, free of overflow
    for long or many-knot paths. Rows are ordered segment by segment (the r - 1 start
    conditions, then per segment its two values and the continuity at its end; the end
    conditions last), so that the matrix is banded with r sub- and r superdiagonals; it is
    solved by banded LU with partial pivoting (LAPACK gbtrf/gbtrs), one factorization for all
    columns: O(n r^2) time and memory, where the dense solve took O(n^3) and O(n^2).

    The monomial basis of degree 2r - 1 is poorly conditioned and uneven knots make it worse:
    the solve is refined iteratively with residuals in extended precision
    (``numpy.longdouble``, 80-bit on x86-64) until the error left is below REFINE_TOL of the
    largest coefficient of each column; where it does not get there, _NotSolved is raised
    (never a spline that is not the minimizer). Unrefined, the derivatives err by up to 1e-9
    relative for r = 7 on even knots and by 100 % on uneven ones, as the dense solve did.
    Where numpy.longdouble is plain double (some ARM platforms) the refinement gains less and
    more uneven knot sequences are refused."""
    n = h.size
    ncol = V.shape[1]
    nc = 2 * r
    N = n * nc
    kl = ku = r
    ld = np.longdouble
    perm = [[float(math.perm(j, k)) for j in range(nc)] for k in range(nc)]
    h = h.astype(ld)
    hn = h / (h.sum() / n)                                    # durations in units of the mean
    fact = [math.factorial(k) for k in range(nc - 1)]
    w = np.empty((nc - 1, n), dtype=ld)                       # w[k, i] = k! / hn_i^k
    w[0] = 1.0
    for k in range(1, nc - 1):
        w[k] = w[k - 1] * (k / hn)
    wf = w.astype(float)
    wl = w[1:, :-1] / np.array(fact[1:], dtype=ld)[:, None]  # 1 / hn_i^k, k = 1..2r-2
    wr = w[1:, 1:]                                            # k! / hn_{i+1}^k
    wl_end = w[1:r, -1] / np.array(fact[1:r], dtype=ld)      # 1 / hn_{n-1}^k, k = 1..r-1
    # LAPACK band storage ab[kl + ku + row - col, col]; row r - 1 + i nc + l is equation l of
    # segment i (l = 0: p_i(0) = v_i; l = 1: p_i(1) = v_{i+1}; l = 1 + k: continuity of order
    # k at its end, or, for the last segment, rest to rest), column i nc + j is c[i, j]
    ldab = 2 * kl + ku + 1
    band = kl + ku + r - 1                # + l - j = band index of (equation l, coefficient j)
    # B[i, j] is column i nc + j of ab, so B.reshape(N, ldab).T is ab in Fortran order (which
    # gbtrf factors in place); filled segment-block by segment-block for memory locality
    B = np.zeros((n, nc, ldab))
    B[:, 0, band] = 1.0                   # p_i(0) = v_i
    for j in range(nc):
        B[:, j, band + 1 - j] = 1.0       # p_i(1) = v_{i+1}
    jj, rr, kk, cc = [], [], [], []
    for k in range(1, nc - 1):            # continuity of order k at the end of segment i
        for j in range(k, nc):
            jj.append(j), rr.append(band + 1 + k - j), kk.append(k), cc.append(perm[k][j] / fact[k])
    jj, rr, kk = (np.array(a, dtype=int) for a in (jj, rr, kk))
    cc = np.array(cc, dtype=float)
    wfT = np.ascontiguousarray(wf.T)     # (n, 2r - 1): wfT[i, k] = k! / hn_i^k
    Bflat = B.reshape(n, nc * ldab)
    Bflat[:-1, jj * ldab + rr] = cc[None, :] * wfT[:-1, kk]
    last = kk < r                         # the last segment: rest to rest, in units of hbar
    Bflat[-1, (jj * ldab + rr)[last]] = cc[last] * wfT[-1, kk[last]]
    B[1:, 1:nc - 1, kl] = -wfT[1:, 1:]    # -k! / hn_{i+1}^k at c[i + 1, k]
    B[0, 1:r, kl + ku - 1] = wfT[0, 1:r]  # rest at the start: k! c[0, k] / hn_0^k = 0, rows 0..r-2
    del wfT, Bflat
    ab = B.reshape(N, ldab).T
    del B
    rhs = np.zeros((N, ncol))
    rhs[r - 1::nc][:n] = V[:-1]
    rhs[r::nc][:n] = V[1:]
    lu, piv, info = scipy.linalg.lapack.dgbtrf(ab, kl, ku, overwrite_ab=True)
    del ab                                # (lu is the memory of ab)
    if info != 0:
        raise _NotSolved(np.inf)
    x, info = scipy.linalg.lapack.dgbtrs(lu, kl, ku, rhs, piv)
    err = np.inf
    buf = np.zeros((N + r - 1, ncol))     # the residual; rows past N belong to no equation
    eqs = buf[r - 1:].reshape(n, nc, ncol)    # eqs[i, l]: equation l of segment i
    for _ in range(REFINE_STEPS):
        scale = np.abs(x).max(axis=0)     # per column
        xs = x.reshape(n, nc, ncol)
        for c in range(ncol):             # column by column: small extended-precision arrays
            X = np.ascontiguousarray(xs[:, :, c].T).astype(ld)     # X[j, i] = c[i, j]
            T = _derivatives_at_one(X)    # T[k, i] = p_i^(k)(1) (in tau)
            v = V[:, c].astype(ld)
            buf[:r - 1, c] = -w[1:r, 0] * X[1:r, 0]
            eqs[:, 0, c] = v[:-1] - X[0]
            eqs[:, 1, c] = v[1:] - T[0]
            for k in range(1, nc - 1):
                eqs[:-1, 1 + k, c] = wr[k - 1] * X[k, 1:] - wl[k - 1] * T[k, :-1]
            eqs[-1, 2:r + 1, c] = -wl_end * T[1:r, -1]
            del X, T
        res = buf[:N]
        dx, info = scipy.linalg.lapack.dgbtrs(lu, kl, ku, res, piv)
        x += dx
        # the error left: refinement contracts it by rate = cond * eps each step, and the
        # first correction (the initial solve's error) is itself about rate times x
        prev, err = err, float(np.max(np.abs(dx).max(axis=0) / np.where(scale > 0, scale, 1.0)))
        rate = err if not np.isfinite(prev) else err / prev if prev > 0 else 0.0
        left = err * min(rate, 1.0)
        if not left > REFINE_TOL:         # converged (or NaN: refused below)
            break
    if not left <= REFINE_TOL or not np.all(np.isfinite(x)):
        raise _NotSolved(left)
    return np.moveaxis(x.reshape(n, nc, ncol), -1, 0)


class _NotSolved(Exception):
    """The banded solve did not converge (``args[0]``: the relative error estimate left, inf
    for a singular factorization)."""


def _spline_columns(times: np.ndarray, V: np.ndarray, r: int) -> np.ndarray:
    """The minimum-r-th-derivative splines of the columns of V (n + 1, m) on the knots
    ``times``: coefficients (m, n, 2r), segment i in tau = (t - t_i) / (t_{i+1} - t_i).

    Solved by :func:`_solve_spline`; where that does not converge, the time-reversed problem
    is solved (the elimination runs from the start, and a short segment at the end is harder
    for it than one at the start) and mapped back, p_i(tau) = q_{n-1-i}(1 - tau), in extended
    precision. Refused (InvalidInputError) when neither converges."""
    h = np.diff(times)
    try:
        return _solve_spline(h, V, r)
    except _NotSolved as exc:
        err = exc.args[0]
    try:
        q = _solve_spline(h[::-1], V[::-1], r)[:, ::-1]                    # (m, n, nc)
    except _NotSolved as exc:
        err = min(err, exc.args[0])
    else:
        nc = 2 * r
        flip = np.array([[math.comb(j, k) * (-1) ** k for k in range(nc)] for j in range(nc)],
                        dtype=np.longdouble)                                  # tau^j -> (1 - tau)^j
        return np.matmul(q.astype(np.longdouble), flip).astype(float)
    hn = h / h.mean()
    ratio = float(np.max(np.maximum(h[1:] / h[:-1], h[:-1] / h[1:]), initial=1.0))
    why = (f"its error estimate after refinement is still {err:.1e} of the coefficients"
           if np.isfinite(err) else "the system is singular in floating point")
    raise InvalidInputError(
        f"the waypoint spline cannot be computed accurately in floating point ({why}, solved "
        f"forwards and backwards in time): the knot times are too uneven (shortest segment {hn.min():.3g}, longest {hn.max():.3g} "
        f"times the mean; neighbours differ by up to {ratio:.3g}x); space them more evenly (or "
        f"leave them out: Waypoints then chooses them, see its allocation), or lower r")


def min_derivative_spline(times, values, r: int = 7) -> np.ndarray:
    """Coefficients of the piecewise polynomial through (times[i], values[i]) minimizing the
    integral of the squared r-th derivative, rest to rest.

    Parameters
    ----------
    times : array_like, (n + 1,)
        Strictly increasing knot times in s; every segment at least ``MIN_SEGMENT_FRACTION``
        (1e-9) of the total time and ``MIN_SEGMENT_DURATION`` (1e-6 s).
    values : array_like, (n + 1,)
        The values at the knots, each at most ``MAX_COORDINATE`` (1e6) in magnitude.
    r : int
        Derivative minimized (2r - 1 = polynomial degree); 1 <= r <= ``R_MAX`` (10).

    Returns
    -------
    numpy.ndarray, (n, 2r)
        Segment i is sum_j c[i, j] tau^j with tau = (t - times[i]) / (times[i+1] - times[i]).

    Notes
    -----
    Solved as a banded system with iterative refinement in extended precision (O(n) time and
    memory: 10^5 points in 1.5-2.5 s, see ``docs/trajectories.md``); knot times too uneven to
    solve accurately are refused (InvalidInputError), as are sizes that do not fit in the
    available memory.
    """
    r = _validate_r(r)
    times = _float_array("times", times)
    values = _float_array("values", values)
    if times.ndim != 1 or times.size < 2 or values.shape != times.shape:
        raise InvalidInputError(
            f"times and values must be 1-D arrays of one length (at least 2 points); got shapes "
            f"{times.shape} and {values.shape}")
    _check_knots(times)
    _check_coordinates("values", values)
    _check_memory(times.size, r, 1)
    c = _spline_columns(times, values[:, None], r)
    _check_coefficients(c, times)
    return c[0]


def _float_array(name, values) -> np.ndarray:
    try:
        return np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be an array of real numbers; got {values!r:.200}") from exc


def _check_knots(times: np.ndarray) -> None:
    """Finite, strictly increasing, no segment below the documented minimum."""
    if not np.all(np.isfinite(times)):
        raise InvalidInputError(f"times must be finite; got {times.tolist()!r:.200}")
    h = np.diff(times)
    if np.any(h <= 0):
        i = int(np.argmax(h <= 0))
        raise InvalidInputError(
            f"times must increase strictly; times[{i}] = {float(times[i])!r} and times[{i + 1}] = "
            f"{float(times[i + 1])!r}")
    total = times[-1] - times[0]
    floor = max(MIN_SEGMENT_FRACTION * total, MIN_SEGMENT_DURATION)
    if h.min() < floor:
        i = int(np.argmin(h))
        raise InvalidInputError(
            f"segment {i} (times[{i}] = {float(times[i])!r} to times[{i + 1}] = {float(times[i + 1])!r}) lasts "
            f"{h[i]:.3g} s; every segment must last at least {MIN_SEGMENT_FRACTION:g} of the total "
            f"time ({total:.6g} s) and at least {MIN_SEGMENT_DURATION:g} s, or its derivatives "
            f"are not computable in floating point; merge the nearby waypoints or space the "
            f"times more evenly")


def _check_coordinates(name: str, values: np.ndarray) -> None:
    if not np.all(np.isfinite(values)):
        raise InvalidInputError(f"{name} must be finite; got NaN or Inf")
    big = np.abs(values).max(initial=0.0)
    if big > MAX_COORDINATE:
        raise InvalidInputError(
            f"{name}: |{big:.6g}| exceeds {MAX_COORDINATE:g} (m or rad), the largest coordinate a "
            f"waypoint may have; the polynomial's derivatives would overflow. Shift the path "
            f"to a local origin (positions are in m)")


def _check_coefficients(coeffs: np.ndarray, times: np.ndarray) -> None:
    """Refuse a spline whose coefficients are not finite or whose derivatives (any order up to
    the degree, on any segment) could exceed MAX_DERIVATIVE in SI units."""
    if not np.all(np.isfinite(coeffs)):
        raise InvalidInputError(
            "the waypoint spline's coefficients are not finite (overflow in the solve); space "
            "the times more evenly or bring the waypoints closer to the origin")
    nc = coeffs.shape[-1]
    perm = np.array([[math.perm(j, k) for j in range(nc)] for k in range(nc)], dtype=float)
    logh = np.log10(np.diff(times))[:, None] * np.arange(nc)
    worst = np.full(logh.shape, -np.inf)
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        for col in coeffs:                                    # (n, nc) each
            S = np.abs(col) @ perm.T                          # bound of |p^(k)| in tau
            worst = np.maximum(worst, np.where(np.isfinite(S), np.log10(S) - logh, np.inf))
    if worst.max() > math.log10(MAX_DERIVATIVE):
        i, k = np.unravel_index(int(np.argmax(worst)), worst.shape)
        raise InvalidInputError(
            f"segment {i} (t = {times[i]:.6g} to {times[i + 1]:.6g} s) asks for a derivative of "
            f"order {k} of about 1e{worst[i, k]:.0f}, beyond {MAX_DERIVATIVE:g} (SI units): the "
            f"segment is far too short for the distance it covers; lengthen the times")


def _eval_pieces(coeffs, times, t, order):
    """Derivatives 0..order of piecewise polynomials; held constant outside [t0, tn].

    ``coeffs`` (m, n, nc): m polynomials on the same knots; returns ``t.shape + (order + 1, m)``.
    Each derivative by Horner's rule on the coefficients j!/(j-k)! c_j, divided by h^k: the
    operations of the C form's evaluation (``hierlin/codegen/reference.c``) in the same order,
    so that both give the same numbers."""
    m, n, nc = coeffs.shape
    tc = np.clip(t, times[0], times[-1])
    i = np.clip(np.searchsorted(times, tc, side="right") - 1, 0, n - 1)
    h = (times[i + 1] - times[i])[..., None]
    tau = ((tc - times[i]) / h[..., 0])[..., None]
    c = np.moveaxis(coeffs[:, i, :], 0, -2)        # (..., m, nc)
    out = np.zeros(t.shape + (order + 1, m))
    hk = np.ones_like(h)
    for k in range(min(order, nc - 1) + 1):
        perm = float(math.perm(nc - 1, k))          # j! / (j - k)!, exact in double
        acc = np.zeros(t.shape + (m,))
        for j in range(nc - 1, k - 1, -1):
            acc = acc * tau + c[..., j] * perm
            if j > k:
                perm = perm * (j - k) / j
        out[..., k, :] = acc / hk
        hk = hk * h
    outside = (t < times[0]) | (t > times[-1])
    out[outside, 1:] = 0.0
    return out


# ---------------------------------------------------------------------------------------------
# Knot times by optimization, and how far the path strays from its waypoints
# ---------------------------------------------------------------------------------------------

#: The ways Waypoints may choose its knot times when none are given.
ALLOCATIONS = ("optimal", "distance")
#: Without ``allocation``, paths of at most this many segments get optimized knot times
#: (the optimization's time grows with the segments: docs/trajectories.md); longer ones get times
#: proportional to distance.
OPTIMAL_MAX_SEGMENTS = 20
#: Each optimized duration stays within exp(+-ALLOCATION_LOG_RANGE) of its distance share.
ALLOCATION_LOG_RANGE = 3.0
#: Samples per segment on which the excursion is measured.
EXCURSION_SAMPLES = 129


def spline_cost(coeffs: np.ndarray, times: np.ndarray, r: int, columns=slice(0, 3)) -> float:
    """The integral over the whole path of the squared r-th derivative, summed over the
    position columns (x, y, z): what the spline minimizes for given knot times.

    Parameters
    ----------
    coeffs : numpy.ndarray, (m, n, 2r)
        Per column and segment the coefficients in tau = (t - t_i) / h_i.
    times : numpy.ndarray, (n + 1,)
        Knot times in s.
    r : int
        The derivative.
    columns : slice
        The columns summed (default x, y, z; yaw is in rad and is left out).

    Returns
    -------
    float
        In m^2 / s^(2r - 1).
    """
    nc = coeffs.shape[-1]
    h = np.diff(np.asarray(times, dtype=float))
    perm = np.array([math.perm(j, r) for j in range(r, nc)], dtype=float)
    a = np.arange(nc - r)
    H = 1.0 / (a[:, None] + a[None, :] + 1)              # int_0^1 tau^(a + b) dtau
    D = coeffs[columns, :, r:] * perm                      # r-th derivative in tau
    per = np.einsum("cna,ab,cnb->n", D, H, D)
    return float(np.sum(per * h ** (1 - 2 * r)))


def excursion(coeffs: np.ndarray, times: np.ndarray, points: np.ndarray,
              samples: int = EXCURSION_SAMPLES) -> dict:
    """How far a piecewise-polynomial path strays from its waypoints, measured on ``samples``
    points per segment.

    Two measures, both in m on the positions (x, y, z): per segment the overshoot, the largest
    distance of the path from the axis-aligned box spanned by the segment's two waypoints
    (zero while it stays inside: x runs monotonically between two waypoints whose x differ,
    and so on); and the largest distance from the waypoint polyline (each sample against its
    own segment's edge and the two neighbouring edges).

    Parameters
    ----------
    coeffs : numpy.ndarray, (m >= 3, n, nc)
    times : numpy.ndarray, (n + 1,)
    points : numpy.ndarray, (n + 1, >= 3)
    samples : int

    Returns
    -------
    dict
        ``max_overshoot_m``, ``segment`` (where it is largest), ``overshoot_m`` (one per
        segment), ``max_polyline_distance_m`` and ``t_polyline`` (s, where it is largest).
    """
    P = np.asarray(points, dtype=float)[:, :3]
    times = np.asarray(times, dtype=float)
    n, nc = coeffs.shape[1], coeffs.shape[2]
    tau = np.linspace(0.0, 1.0, samples)
    V = tau[:, None] ** np.arange(nc)                      # (S, nc)
    over = np.zeros(n)
    best = (-1.0, 0.0)
    edges_a, edges_b = P[:-1], P[1:]
    for lo in range(0, n, 2048):                           # blocks: bounded memory for long paths
        hi = min(n, lo + 2048)
        pos = np.einsum("cnj,sj->nsc", coeffs[:3, lo:hi], V)          # (B, S, 3)
        a, b = np.minimum(P[lo:hi], P[lo + 1:hi + 1]), np.maximum(P[lo:hi], P[lo + 1:hi + 1])
        gap = np.maximum(a[:, None] - pos, 0) + np.maximum(pos - b[:, None], 0)
        over[lo:hi] = np.linalg.norm(gap, axis=-1).max(axis=1)
        dist = np.full(pos.shape[:2], np.inf)
        for shift in (-1, 0, 1):
            k = np.clip(np.arange(lo, hi) + shift, 0, n - 1)
            ea, eb = edges_a[k][:, None], edges_b[k][:, None]
            e = eb - ea
            ee = np.maximum(np.sum(e * e, axis=-1), 1e-300)
            s = np.clip(np.sum((pos - ea) * e, axis=-1) / ee, 0.0, 1.0)
            dist = np.minimum(dist, np.linalg.norm(pos - (ea + s[..., None] * e), axis=-1))
        i, j = np.unravel_index(int(np.argmax(dist)), dist.shape)
        if dist[i, j] > best[0]:
            best = (float(dist[i, j]), float(times[lo + i] + tau[j] * (times[lo + i + 1] - times[lo + i])))
    k = int(np.argmax(over))
    return {"max_overshoot_m": float(over[k]), "segment": k, "overshoot_m": tuple(over.tolist()),
            "max_polyline_distance_m": best[0], "t_polyline": best[1]}


def _distance_times(P: np.ndarray, T: float) -> np.ndarray:
    """Knot times proportional to the distance between waypoints (+ 1 mm), total T."""
    seg = np.linalg.norm(np.diff(P[:, :3], axis=0), axis=1) + 1e-3
    times = np.concatenate([[0.0], np.cumsum(seg)]) * (T / seg.sum())
    times[-1] = T
    return times


def _times_from_log(x: np.ndarray, T: float) -> np.ndarray:
    h = np.exp(x - x.max())
    times = np.concatenate([[0.0], np.cumsum(h)]) * (T / h.sum())
    times[-1] = T
    return times


def optimal_times(points, total_time: float, r: int = 7, *, max_excursion: float | None = None) -> np.ndarray:
    """Knot times that minimize the spline's own cost, the integral of the squared r-th
    derivative (:func:`spline_cost`), over the segment durations with the total time fixed:
    the time allocation of the minimum-snap literature (Mellinger and Kumar, ICRA 2011;
    Richter, Bry and Roy, ISRR 2013) for the minimum-r-th-derivative spline.

    The durations are optimized in log space (L-BFGS-B, ``scipy.optimize.minimize``), each
    within exp(+-3) of its share of the distance, from the distance-proportional times. With
    ``max_excursion``, when the optimum overshoots a segment's box by more (:func:`excursion`),
    the durations are re-allocated to minimize the cost plus a penalty on the overshoot beyond
    the bound (Powell's method); where that still leaves more, InvalidInputError.

    Parameters
    ----------
    points : array_like, (n + 1, 3) or (n + 1, 4)
        Waypoints (x, y, z in m[, psi in rad]).
    total_time : float
        Duration in s.
    r : int
        Minimized derivative (default 7, C^6).
    max_excursion : float, optional
        Largest overshoot in m allowed beyond the box of each segment's two waypoints.

    Returns
    -------
    numpy.ndarray, (n + 1,)
        Knot times, 0 to total_time.
    """
    import scipy.optimize

    P = _float_array("points", points)
    if P.shape[1] == 3:
        P = np.column_stack([P, np.zeros(len(P))])
    T = _positive("total_time", total_time)
    r = _validate_r(r)
    t0 = _distance_times(P, T)
    n = len(P) - 1
    if n == 1:
        return t0
    x0 = np.log(np.diff(t0))
    # the last duration is the gauge (only ratios matter at a fixed total time)
    bounds = [(v - ALLOCATION_LOG_RANGE, v + ALLOCATION_LOG_RANGE) for v in x0[:-1]]

    def solve(y):
        times = _times_from_log(np.append(y, x0[-1]), T)
        try:
            _check_knots(times)
            return times, _spline_columns(times, P, r)
        except InvalidInputError:
            return times, None

    def log_cost(y):
        times, c = solve(y)
        return 1e3 if c is None else math.log(max(spline_cost(c, times, r), 1e-300))

    res = scipy.optimize.minimize(log_cost, x0[:-1], method="L-BFGS-B", bounds=bounds,
                                  options={"maxiter": 200})
    y = res.x if log_cost(res.x) <= log_cost(x0[:-1]) else x0[:-1]
    if max_excursion is None:
        return solve(y)[0]
    bound = _positive("max_excursion", max_excursion)

    def overshoot(y):
        times, c = solve(y)
        return np.inf if c is None else excursion(c, times, P, samples=65)["max_overshoot_m"]

    if overshoot(y) > bound:
        def penalized(z):
            z = np.clip(z, [b[0] for b in bounds], [b[1] for b in bounds])
            o = overshoot(z)
            return 1e3 if not np.isfinite(o) else log_cost(z) + 1e4 * (max(o - 0.9 * bound, 0.0) / bound) ** 2

        res = scipy.optimize.minimize(penalized, y, method="Powell", bounds=bounds,
                                      options={"maxiter": 4000, "xtol": 1e-4, "ftol": 1e-9})
        if overshoot(res.x) < overshoot(y):
            y = res.x
    return solve(y)[0]


def _check_yaw_column(psi: np.ndarray) -> None:
    """The yaw column of waypoints (rad): the first within a turn, no step above half a turn."""
    if abs(psi[0]) > MAX_ABS_YAW:
        raise InvalidInputError(
            f"points[0][3] (yaw) = {float(psi[0])!r} is more than a full turn (|yaw| <= 2 pi = 6.2832 "
            f"rad); yaw is in rad, so this column looks like degrees: convert it with "
            f"numpy.radians")
    step = np.abs(np.diff(psi))
    if step.size and step.max() > np.pi:
        i = int(np.argmax(step))
        raise InvalidInputError(
            f"the yaw (rad) jumps from points[{i}][3] = {float(psi[i])!r} to points[{i + 1}][3] = "
            f"{float(psi[i + 1])!r}, by more than half a turn (pi); if the yaw column is in degrees, "
            f"convert it with numpy.radians; if the angles wrap around +-pi, unwrap them "
            f"(numpy.unwrap); to turn further than pi between two waypoints, add waypoints in "
            f"between")


#: The largest peak yaw rate of a waypoint path (rad/s) that passes without a
#: :class:`~hierlin.errors.PlausibilityWarning`: one turn per second. Faster usually means
#: yaw angles in degrees or knot times in the wrong unit.
MAX_PLAUSIBLE_YAW_RATE = 2 * np.pi


def _warn_yaw_rate(yaw_coeffs, times) -> None:
    """Warn (PlausibilityWarning) when the yaw of a waypoint path turns faster than
    :data:`MAX_PLAUSIBLE_YAW_RATE`; sampled at 16 points per segment."""
    n = len(times) - 1
    tau = (np.arange(16) + 0.5) / 16
    t = (times[:-1, None] + np.diff(times)[:, None] * tau).ravel()
    rate = np.abs(_eval_pieces(yaw_coeffs, times, t, 1)[:, 1, 0])
    k = int(np.argmax(rate))
    if rate[k] > MAX_PLAUSIBLE_YAW_RATE:
        i = min(k // 16, n - 1)
        warnings.warn(
            f"Waypoints: the yaw turns at up to {rate[k]:.4g} rad/s ({np.degrees(rate[k]):.4g} deg/s) at t = "
            f"{t[k]:.4g} s, between points[{i}] (t = {times[i]:.4g} s) and points[{i + 1}] (t = "
            f"{times[i + 1]:.4g} s); more than {MAX_PLAUSIBLE_YAW_RATE:.4g} rad/s (one turn per second) is "
            f"implausible: psi is in rad and times in s; if the yaw is in degrees, convert it with numpy.radians, "
            f"else give the segment more "
            f"time", PlausibilityWarning, stacklevel=4)


@dataclass(frozen=True)
class Waypoints(Reference):
    """A piecewise-polynomial reference through waypoints (rest to rest, held at the end).

    Parameters
    ----------
    points : array_like, (n + 1, 3) or (n + 1, 4)
        Load positions (x, y, z) in m, optionally with yaw psi in rad as a 4th column; every
        coordinate at most ``MAX_COORDINATE`` (1e6) in magnitude. Yaw: the first within a turn
        (|psi| <= 2 pi), consecutive values less than half a turn (pi) apart (larger values
        are refused as probably in degrees or wrapped).
    times : array_like, (n + 1,), optional
        Knot times in s, starting at 0, strictly increasing; every segment at least
        ``MIN_SEGMENT_FRACTION`` (1e-9) of the total and ``MIN_SEGMENT_DURATION`` (1e-6 s).
        Default: chosen by ``allocation`` for ``total_time``.
    total_time : float, optional
        Duration in s when ``times`` is not given (default: 2 s per metre of path, at least
        1 s); with ``times``, it must equal times[-1] or be None.
    r : int
        Minimized derivative, 1 <= r <= ``R_MAX`` (10); default 7: C^6, see the module
        docstring.
    allocation : {"optimal", "distance"}, optional
        How the knot times are chosen when ``times`` is not given: "optimal" minimizes the
        spline's cost over the segment durations at the fixed total time
        (:func:`optimal_times`); "distance" makes them proportional to the distance between
        waypoints (+ 1 mm). Default: "optimal" for at most ``OPTIMAL_MAX_SEGMENTS`` (20)
        segments, "distance" beyond. After construction it holds what was used ("given" when
        ``times`` were given).
    max_excursion : float, optional
        Largest overshoot in m allowed beyond the box spanned by each segment's two waypoints
        (:meth:`excursion`). With optimized times a path that overshoots more is re-allocated;
        one that still overshoots (or has given or distance times) is refused.

    Notes
    -----
    Solved as a banded system (:func:`min_derivative_spline`): 10^5 waypoints take about a
    second; a path whose solve would not fit in the available memory is refused before it
    starts, and so is one whose knot times are too uneven to solve accurately.

    Distance-proportional times let the degree-13 path loop far from its waypoints: through
    [[0, 0, 0], [2, 1, 1], [4, 0, 0.5], [5, -1, 0]] in 8 s it reached y = 3.32 m and
    z = 2.33 m and x ran backwards; with optimized times it overshoots by 0.025 m at most.
    """

    points: tuple
    times: tuple | None = None
    total_time: float | None = None
    r: int = 7
    allocation: str | None = None
    max_excursion: float | None = None
    _coeffs: tuple = field(default=(), repr=False, compare=False)
    _excursion: dict = field(default=None, repr=False, compare=False)
    _stack: np.ndarray = field(default=None, repr=False, compare=False)
    _knots: np.ndarray = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        P = _float_array("points", self.points)
        if P.ndim != 2 or P.shape[1] not in (3, 4) or P.shape[0] < 2:
            raise InvalidInputError(
                f"points must be an (n + 1, 3) or (n + 1, 4) array (x, y, z in m[, psi in rad]) "
                f"with at least 2 waypoints; got shape {P.shape}")
        _check_coordinates("points", P)
        if P.shape[1] == 3:
            P = np.column_stack([P, np.zeros(len(P))])
        else:
            _check_yaw_column(P[:, 3])
        r = _validate_r(self.r)
        bound = None if self.max_excursion is None else _positive("max_excursion", self.max_excursion)
        allocation = self.allocation
        if allocation is not None and allocation not in ALLOCATIONS:
            raise InvalidInputError(f"allocation must be one of {list(ALLOCATIONS)} (how the knot times are "
                                    f"chosen when times are not given); got allocation = {allocation!r}")
        if self.times is None:
            seg = np.linalg.norm(np.diff(P[:, :3], axis=0), axis=1) + 1e-3
            T = self.total_time if self.total_time is not None else max(1.0, 2.0 * float(seg.sum()))
            T = _positive("total_time", T)
            if allocation is None:
                allocation = "optimal" if len(P) - 1 <= OPTIMAL_MAX_SEGMENTS else "distance"
            if allocation == "optimal":
                _check_memory(P.shape[0], r, 4)
                times = optimal_times(P, T, r, max_excursion=bound)
            else:
                times = _distance_times(P, T)
        elif allocation is not None:
            raise InvalidInputError(f"allocation = {allocation!r} chooses the knot times, but times are given; "
                                    f"give one of them")
        else:
            allocation = "given"
            times = _float_array("times", self.times)
            if times.shape != (P.shape[0],):
                raise InvalidInputError(
                    f"times must give one time per waypoint ({P.shape[0]}); got shape {times.shape}")
            if times[0] != 0:
                raise InvalidInputError(f"times must start at 0; got times[0] = {times[0]!r}")
            if self.total_time is not None and _positive("total_time", self.total_time) != times[-1]:
                raise InvalidInputError(
                    f"total_time = {self.total_time!r} contradicts times[-1] = {float(times[-1])!r}; give "
                    f"one of them (Waypoints.with_total_time rescales given times)")
        _check_knots(times)
        _check_memory(P.shape[0], r, 4)
        coeffs = _spline_columns(times, P, r)
        _check_coefficients(coeffs, times)
        if np.ptp(P[:, 3]) > 0:
            _warn_yaw_rate(coeffs[3:4], times)
        exc = excursion(coeffs, times, P)
        if bound is not None and exc["max_overshoot_m"] > bound:
            k = exc["segment"]
            raise InvalidInputError(
                f"the path overshoots the box of waypoints {k} and {k + 1} by {exc['max_overshoot_m']:.4g} m, "
                f"beyond max_excursion = {bound:g} m (knot times: {allocation}); add a waypoint between them, "
                + ("let the times be optimized (leave out times; allocation=\"optimal\"), " if allocation != "optimal"
                   else "") + "or allow a larger max_excursion")
        coeffs.setflags(write=False)
        times.setflags(write=False)
        object.__setattr__(self, "points", tuple(map(tuple, P.tolist())))
        object.__setattr__(self, "times", tuple(times.tolist()))
        object.__setattr__(self, "total_time", float(times[-1]))
        object.__setattr__(self, "r", r)
        object.__setattr__(self, "allocation", allocation)
        object.__setattr__(self, "max_excursion", bound)
        object.__setattr__(self, "_excursion", exc)
        object.__setattr__(self, "_coeffs", tuple(coeffs))
        object.__setattr__(self, "_stack", coeffs)
        object.__setattr__(self, "_knots", times)

    @property
    def max_order(self) -> int | None:
        return None

    def smoothness(self) -> int:
        """Order up to which the reference is continuous everywhere (C^k): min(2r - 2, r - 1)."""
        return min(2 * self.r - 2, self.r - 1)

    @property
    def coefficients(self) -> tuple:
        """Each output column's polynomial coefficients, segment by segment (the pieces
        :meth:`derivatives` and :meth:`c_form` evaluate)."""
        return self._coeffs

    def c_form(self) -> tuple[int, np.ndarray]:
        """Piecewise polynomial (:func:`~hierlin.references.c_form.piecewise_polynomial_c_form`):
        the knot times and each column's coefficients, as :meth:`derivatives` evaluates them."""
        return piecewise_polynomial_c_form(self._knots, self._coeffs)

    def derivatives(self, t, order: int) -> np.ndarray:
        t, order = validate_time(t), validate_order(order)
        return _eval_pieces(self._stack, self._knots, t, order)

    def excursion(self) -> dict:
        """How far the path strays from its waypoints (:func:`excursion`, measured when it was
        built).

        Returns
        -------
        dict
            ``max_overshoot_m`` beyond the box of a segment's two waypoints, ``segment`` where,
            ``overshoot_m`` per segment, ``max_polyline_distance_m`` from the waypoint
            polyline and ``t_polyline`` where, and ``allocation`` (how the knot times were
            chosen).
        """
        return {**self._excursion, "allocation": self.allocation}

    def with_total_time(self, total_time: float) -> "Waypoints":
        """The same path with all knot times scaled to a new duration (the shape, and so the
        excursion, is unchanged: the cost's optimum scales with the time; its yaw rate is not
        checked again: the searches of :func:`~hierlin.studies.certify.certify` scale paths on
        purpose)."""
        s = _positive("total_time", total_time) / self.total_time
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PlausibilityWarning)
            return Waypoints(self.points, tuple(self._knots * s), None, self.r, max_excursion=self.max_excursion)


@dataclass(frozen=True)
class Step(Reference):
    """Hover at ``start``, then move to ``end`` over [t0, t0 + duration] along a C^6 blend
    (the single-segment :class:`Waypoints` polynomial, degree 13), then hover.

    Parameters
    ----------
    start, end : tuple of 3 floats
        Load positions in m.
    t0 : float
        Start of the move in s.
    duration : float
        Length of the move in s (at least ``MIN_SEGMENT_DURATION``, 1e-6 s).
    yaw : float
        psi_d in rad, |yaw| <= 2 pi (a larger value is refused as probably in degrees).
    """

    start: tuple = (0.0, 0.0, 0.0)
    end: tuple = (1.0, 0.0, 0.0)
    t0: float = 1.0
    duration: float = 3.0
    yaw: float = 0.0
    # the one-segment Waypoints over [0, duration] (built once, in __post_init__)
    _path: "Waypoints" = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        for name in ("start", "end"):
            v = _float_array(name, getattr(self, name))
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise InvalidInputError(f"{name} must be 3 finite numbers in m; got {getattr(self, name)!r}")
            _check_coordinates(name, v)
            object.__setattr__(self, name, tuple(v.tolist()))
        object.__setattr__(self, "duration", _positive("duration", self.duration))
        if self.duration < MIN_SEGMENT_DURATION:
            raise InvalidInputError(
                f"duration must be at least {MIN_SEGMENT_DURATION:g} s (the blend's derivatives "
                f"grow like duration^-k); got duration = {self.duration!r}")
        object.__setattr__(self, "t0", _finite("t0", self.t0))
        object.__setattr__(self, "yaw", validate_yaw(self.yaw))
        object.__setattr__(self, "_path", Waypoints((self.start + (self.yaw,), self.end + (self.yaw,)),
                                                    (0.0, self.duration)))

    def smoothness(self) -> int:
        """C^6: the degree-13 blend has continuous derivatives up to order 6 at both ends."""
        return self._path.smoothness()

    def c_form(self) -> tuple[int, np.ndarray]:
        """The one-segment :class:`Waypoints` polynomial shifted by t0
        (:func:`~hierlin.references.c_form.piecewise_polynomial_c_form`)."""
        return piecewise_polynomial_c_form(self._path.times, self._path.coefficients, shift=self.t0)

    def derivatives(self, t, order: int) -> np.ndarray:
        t = validate_time(t)
        return self._path.derivatives(t - self.t0, order)


#: The column names a waypoint CSV header may use, in the order of a Waypoints row.
CSV_COLUMNS = ("x", "y", "z", "psi", "t")
_CSV_UNITS = {"x": "m", "y": "m", "z": "m", "psi": "rad", "t": "s"}
#: The keys a TOML waypoint file may hold.
TOML_KEYS = ("points", "times", "total_time", "r", "allocation", "max_excursion")


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8-sig")
    except IsADirectoryError as exc:
        raise InvalidInputError(f"waypoint file {path} is a directory; pass a .csv or .toml file") from exc
    except UnicodeDecodeError as exc:
        raise InvalidInputError(
            f"waypoint file {path} is not UTF-8 text ({exc.reason} at byte {exc.start}); save "
            f"it as UTF-8 CSV or TOML") from exc
    except OSError as exc:
        raise InvalidInputError(f"waypoint file {path} cannot be read: {exc.strerror or exc}") from exc


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _read_csv(path: Path):
    """(points, times or None) from a waypoint CSV; see :func:`load_waypoints` for the rules."""
    lines = [(no, line) for no, line in enumerate(_read_text(path).splitlines(), start=1)
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise InvalidInputError(
            f"{path}: the file holds no waypoints; write one waypoint per line, 'x,y,z' in m "
            f"(or a header line naming the columns, then the rows)")
    rows = [(no, [c.strip() for c in row]) for (no, _), row in
            zip(lines, csv.reader([line for _, line in lines]))]
    no0, first = rows[0]
    numeric = [_is_number(c) for c in first]
    if all(numeric):
        header = None
        if len(first) != 3:
            raise InvalidInputError(
                f"{path}: a waypoint CSV without a header must have exactly 3 columns (x, y, z in "
                f"m); line {no0} has {len(first)}, and a 4th or 5th column is ambiguous (yaw psi "
                f"or time t?). Add a header line naming the columns, e.g. 'x,y,z,psi' (yaw in "
                f"rad), 'x,y,z,t' (time in s) or 'x,y,z,psi,t'")
        names = ["x", "y", "z"]
    elif any(numeric):
        raise InvalidInputError(
            f"{path}: line {no0} mixes numbers and names ({','.join(first)}); the first line is "
            f"either a header naming the columns ({', '.join(CSV_COLUMNS)}) or a waypoint x,y,z")
    else:
        header = [c.lower() for c in first]
        unknown = [c for c in header if c not in CSV_COLUMNS]
        if unknown:
            hint = " (yaw is called psi, in rad)" if "yaw" in unknown else ""
            raise InvalidInputError(
                f"{path}: unknown column name(s) {unknown} in the header; the columns are "
                f"{', '.join(CSV_COLUMNS)} (x, y, z in m, psi in rad, t in s){hint}")
        dup = sorted({c for c in header if header.count(c) > 1})
        if dup:
            raise InvalidInputError(f"{path}: column(s) {dup} named twice in the header")
        if not {"x", "y", "z"} <= set(header):
            raise InvalidInputError(
                f"{path}: the header must name x, y and z (and optionally psi, t); got {first}")
        names = header
        rows = rows[1:]
    data = []
    for no, row in rows:
        if len(row) != len(names):
            where = (f"column {len(row) + 1} ({names[len(row)]}) is missing" if len(row) < len(names)
                     else f"column {len(names) + 1} ({row[len(names)]!r}) is one too many")
            raise InvalidInputError(
                f"{path}: line {no} has {len(row)} values, but there are {len(names)} columns "
                f"({','.join(names)}): {where}; give every row the same {len(names)} values")
        values = []
        for j, cell in enumerate(row):
            if not _is_number(cell):
                raise InvalidInputError(
                    f"{path}: line {no}, column {j + 1} ({names[j]}): {cell!r} is not a number; every "
                    f"waypoint row holds numbers only")
            v = float(cell)
            if not math.isfinite(v):
                raise InvalidInputError(
                    f"{path}: line {no}, column {j + 1} ({names[j]}): {cell!r} is not finite; every "
                    f"waypoint value must be a finite number ({_CSV_UNITS[names[j]]}): fill in the "
                    f"value or remove the row")
            values.append(v)
        data.append(values)
    if len(data) < 2:
        raise InvalidInputError(f"{path}: at least 2 waypoints are needed; the file has {len(data)}")
    A = np.array(data)
    col = {c: i for i, c in enumerate(names)}
    if "psi" in col and np.any(np.abs(A[:, col["psi"]]) > MAX_ABS_YAW):
        k = int(np.argmax(np.abs(A[:, col["psi"]]) > MAX_ABS_YAW))
        raise InvalidInputError(
            f"{path}: line {rows[k][0]}, column {col['psi'] + 1} (psi): {A[k, col['psi']]:g} is more than a full "
            f"turn (|psi| <= 2 pi = 6.2832 rad); psi is in rad, so this column looks like degrees: convert it "
            f"({A[k, col['psi']]:g} deg = {np.radians(A[k, col['psi']]):.6g} rad)")
    pts = A[:, [col["x"], col["y"], col["z"]] + ([col["psi"]] if "psi" in col else [])]
    times = tuple(A[:, col["t"]].tolist()) if "t" in col else None
    return pts, times


def _read_toml(path: Path):
    """(points, times, total_time, r) from a waypoint TOML file."""
    import tomllib

    try:
        data = tomllib.loads(_read_text(path))
    except tomllib.TOMLDecodeError as exc:
        raise InvalidInputError(f"{path}: not valid TOML ({exc}); see docs/trajectories.md for the format") from exc
    except RecursionError as exc:
        raise InvalidInputError(f"{path}: not valid TOML (nested too deeply)") from exc
    unknown = sorted(set(data) - set(TOML_KEYS))
    if unknown:
        raise InvalidInputError(
            f"{path}: unknown key(s) {unknown}; a TOML waypoint file holds {', '.join(TOML_KEYS)}")
    if "points" not in data:
        raise InvalidInputError(f"{path}: a TOML waypoint file needs 'points = [[x, y, z], ...]'")
    points = data["points"]
    if not isinstance(points, list) or not all(
            isinstance(p, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)
            for p in points):
        raise InvalidInputError(
            f"{path}: points must be a list of waypoints, each a list of 3 or 4 numbers "
            f"[x, y, z] in m or [x, y, z, psi] with psi in rad; got {points!r:.200}")
    times = data.get("times")
    if times is not None and (not isinstance(times, list) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in times)):
        raise InvalidInputError(f"{path}: times must be a list of numbers in s; got {times!r:.200}")
    total_time = data.get("total_time")
    if total_time is not None and (isinstance(total_time, bool) or not isinstance(total_time, (int, float))):
        raise InvalidInputError(f"{path}: total_time must be a number in s; got {total_time!r}")
    r = data.get("r")
    if r is not None and (isinstance(r, bool) or not isinstance(r, int)):
        raise InvalidInputError(
            f"{path}: r must be a whole number between 1 and {R_MAX} (the derivative minimized; "
            f"7 gives C^6); got r = {r!r}")
    allocation = data.get("allocation")
    if allocation is not None and allocation not in ALLOCATIONS:
        raise InvalidInputError(f"{path}: allocation must be one of {list(ALLOCATIONS)}; got {allocation!r}")
    bound = data.get("max_excursion")
    if bound is not None and (isinstance(bound, bool) or not isinstance(bound, (int, float))):
        raise InvalidInputError(f"{path}: max_excursion must be a number in m; got {bound!r}")
    return points, times, total_time, r, allocation, bound


def load_waypoints(path, *, total_time: float | None = None, r: int | None = None) -> Waypoints:
    """Waypoints from a CSV or a TOML file.

    CSV: one waypoint per line; blank lines and lines starting with ``#`` are skipped. Without
    a header a file has exactly 3 columns, x, y, z in m. Yaw and times need a header line that
    names the columns, from ``x, y, z, psi, t`` (psi in rad, t in s), in any order: a
    headerless 4th or 5th column is refused as ambiguous.

    TOML: ``points = [[x, y, z], ...]`` (or ``[x, y, z, psi]``), optional ``times``,
    ``total_time``, ``r``, ``allocation`` and ``max_excursion`` (see :class:`Waypoints`); no
    other keys.

    Parameters
    ----------
    path : str or Path
        A ``.csv`` or ``.toml`` file (any other suffix is read as CSV).
    total_time : float, optional
        Duration in s when the file gives no times (overrides the TOML's ``total_time``).
    r : int, optional
        Minimized derivative (default: the TOML's ``r``, else 7, C^6); a value that
        contradicts the file's is refused.
    """
    path = Path(path)
    if not path.exists():
        raise InvalidInputError(f"waypoint file {path} does not exist")
    extra = {}
    if path.suffix.lower() == ".toml":
        points, times, file_total, file_r, allocation, bound = _read_toml(path)
        extra = {k: v for k, v in (("allocation", allocation), ("max_excursion", bound)) if v is not None}
        if r is not None and file_r is not None and _validate_r(r) != file_r:
            raise InvalidInputError(f"r = {r!r} contradicts the file's r = {file_r}; give one of them")
        r = r if r is not None else file_r
        total_time = total_time if total_time is not None else file_total
    else:
        points, times = _read_csv(path)
    try:
        return Waypoints(points, times, total_time, 7 if r is None else r, **extra)
    except InvalidInputError as exc:
        raise InvalidInputError(f"{path}: {exc}") from exc
