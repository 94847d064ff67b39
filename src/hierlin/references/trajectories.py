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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hierlin.errors import InvalidInputError
from hierlin.references.base import Reference, cos_derivatives, validate_order, validate_time
from hierlin.references.c_form import piecewise_polynomial_c_form, sinusoids_c_form

__all__ = ["Circle", "FigureEight", "Step", "Waypoints", "min_derivative_spline", "load_waypoints"]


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
        psi_d in rad.
    """

    period: float = 8.0
    radius: float = 2.0
    center: tuple = (0.0, 0.0)
    height: float = 0.0
    yaw: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "period", _positive("period", self.period))
        object.__setattr__(self, "radius", _positive("radius", self.radius))
        c = np.asarray(self.center, dtype=float)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise InvalidInputError(f"center must be 2 finite numbers in m; got {self.center!r}")
        object.__setattr__(self, "center", tuple(float(v) for v in c))
        object.__setattr__(self, "height", _finite("height", self.height))
        object.__setattr__(self, "yaw", _finite("yaw", self.yaw))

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
        psi_d in rad.
    """

    period: float = 10.0
    size: float = 2.0
    height: float = 0.0
    climb: float = 0.0
    yaw: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "period", _positive("period", self.period))
        object.__setattr__(self, "size", _positive("size", self.size))
        for name in ("height", "climb", "yaw"):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))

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


def _poly_derivative_matrix(degree: int, order: int) -> np.ndarray:
    """D[k, j] = coefficient of tau^(j-k) in d^k/dtau^k tau^j (falling factorial)."""
    D = np.zeros((order + 1, degree + 1))
    for k in range(order + 1):
        for j in range(k, degree + 1):
            D[k, j] = math.perm(j, k)
    return D


def min_derivative_spline(times, values, r: int = 7) -> np.ndarray:
    """Coefficients of the piecewise polynomial through (times[i], values[i]) minimizing the
    integral of the squared r-th derivative, rest to rest.

    Parameters
    ----------
    times : array_like, (n + 1,)
        Strictly increasing knot times in s.
    values : array_like, (n + 1,)
    r : int
        Derivative minimized (2r - 1 = polynomial degree); r >= 1.

    Returns
    -------
    numpy.ndarray, (n, 2r)
        Segment i is sum_j c[i, j] tau^j with tau = (t - times[i]) / (times[i+1] - times[i]).
    """
    times = np.asarray(times, dtype=float)
    values = np.asarray(values, dtype=float)
    n = times.size - 1
    if n < 1 or values.shape != times.shape or np.any(np.diff(times) <= 0):
        raise InvalidInputError("times must increase strictly and match values (at least 2 points)")
    deg = 2 * r - 1
    nc = deg + 1
    D = _poly_derivative_matrix(deg, deg)
    h = np.diff(times)
    A = np.zeros((n * nc, n * nc))
    b = np.zeros(n * nc)
    row = 0
    for i in range(n):
        A[row, i * nc] = 1.0                      # p_i(0) = v_i
        b[row] = values[i]
        row += 1
        A[row, i * nc:(i + 1) * nc] = 1.0         # p_i(1) = v_{i+1}
        b[row] = values[i + 1]
        row += 1
    for i in range(n - 1):                        # C^(2r-2) at interior knots (in t, not tau)
        for k in range(1, deg):
            A[row, i * nc:(i + 1) * nc] = D[k] / h[i] ** k
            A[row, (i + 1) * nc + k] = -math.factorial(k) / h[i + 1] ** k
            row += 1
    for k in range(1, r):                         # rest to rest
        A[row, k] = 1.0
        row += 1
        A[row, (n - 1) * nc:n * nc] = D[k]
        row += 1
    assert row == n * nc
    return np.linalg.solve(A, b).reshape(n, nc)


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


@dataclass(frozen=True)
class Waypoints(Reference):
    """A piecewise-polynomial reference through waypoints (rest to rest, held at the end).

    Parameters
    ----------
    points : array_like, (n + 1, 3) or (n + 1, 4)
        Load positions (x, y, z) in m, optionally with yaw psi in rad as a 4th column.
    times : array_like, (n + 1,), optional
        Knot times in s, starting at 0. Default: proportional to the distance between
        waypoints, scaled to ``total_time``.
    total_time : float, optional
        Duration in s when ``times`` is not given (default: 2 s per metre of path, at least 1 s).
    r : int
        Minimized derivative (default 7: C^6, see the module docstring).
    """

    points: tuple
    times: tuple | None = None
    total_time: float | None = None
    r: int = 7
    _coeffs: tuple = field(default=(), repr=False, compare=False)

    def __post_init__(self):
        P = np.asarray(self.points, dtype=float)
        if P.ndim != 2 or P.shape[1] not in (3, 4) or P.shape[0] < 2 or not np.all(np.isfinite(P)):
            raise InvalidInputError(
                f"points must be a finite (n + 1, 3) or (n + 1, 4) array with at least 2 waypoints; "
                f"got shape {P.shape}")
        if P.shape[1] == 3:
            P = np.column_stack([P, np.zeros(len(P))])
        if not isinstance(self.r, (int, np.integer)) or self.r < 1:
            raise InvalidInputError(f"r must be a positive integer; got {self.r!r}")
        if self.times is None:
            seg = np.linalg.norm(np.diff(P[:, :3], axis=0), axis=1) + 1e-3
            T = self.total_time if self.total_time is not None else max(1.0, 2.0 * float(seg.sum()))
            T = _positive("total_time", T)
            times = np.concatenate([[0.0], np.cumsum(seg)]) * (T / seg.sum())
        else:
            times = np.asarray(self.times, dtype=float)
            if times.shape != (P.shape[0],) or times[0] != 0 or np.any(np.diff(times) <= 0) or not np.all(np.isfinite(times)):
                raise InvalidInputError("times must start at 0, increase strictly and give one time per waypoint")
        object.__setattr__(self, "points", tuple(map(tuple, P.tolist())))
        object.__setattr__(self, "times", tuple(times.tolist()))
        object.__setattr__(self, "total_time", float(times[-1]))
        coeffs = tuple(min_derivative_spline(times, P[:, k], self.r) for k in range(4))
        object.__setattr__(self, "_coeffs", coeffs)

    @property
    def max_order(self) -> int | None:
        return None

    def smoothness(self) -> int:
        """Order up to which the reference is continuous everywhere (C^k): min(2r - 2, r - 1)."""
        return min(2 * self.r - 2, self.r - 1)

    def c_form(self) -> tuple[int, np.ndarray]:
        """Piecewise polynomial (:func:`~hierlin.references.c_form.piecewise_polynomial_c_form`):
        the knot times and each column's coefficients, as :meth:`derivatives` evaluates them."""
        return piecewise_polynomial_c_form(self.times, self._coeffs)

    def derivatives(self, t, order: int) -> np.ndarray:
        t, order = validate_time(t), validate_order(order)
        times = np.asarray(self.times)
        return _eval_pieces(np.stack(self._coeffs), times, t, order)

    def with_total_time(self, total_time: float) -> "Waypoints":
        """The same path with all knot times scaled to a new duration."""
        s = _positive("total_time", total_time) / self.total_time
        return Waypoints(self.points, tuple(np.asarray(self.times) * s), None, self.r)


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
        Length of the move in s.
    yaw : float
        psi_d in rad.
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
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise InvalidInputError(f"{name} must be 3 finite numbers in m; got {getattr(self, name)!r}")
            object.__setattr__(self, name, tuple(v.tolist()))
        object.__setattr__(self, "duration", _positive("duration", self.duration))
        object.__setattr__(self, "t0", _finite("t0", self.t0))
        object.__setattr__(self, "yaw", _finite("yaw", self.yaw))
        object.__setattr__(self, "_path", Waypoints((self.start + (self.yaw,), self.end + (self.yaw,)),
                                                    (0.0, self.duration)))

    def smoothness(self) -> int:
        """C^6: the degree-13 blend has continuous derivatives up to order 6 at both ends."""
        return self._path.smoothness()

    def c_form(self) -> tuple[int, np.ndarray]:
        """The one-segment :class:`Waypoints` polynomial shifted by t0
        (:func:`~hierlin.references.c_form.piecewise_polynomial_c_form`)."""
        return piecewise_polynomial_c_form(self._path.times, self._path._coeffs, shift=self.t0)

    def derivatives(self, t, order: int) -> np.ndarray:
        t = validate_time(t)
        return self._path.derivatives(t - self.t0, order)


def load_waypoints(path, *, total_time: float | None = None, r: int = 7) -> Waypoints:
    """Waypoints from a CSV (columns x, y, z[, psi][, t], header optional) or a TOML file
    (``points = [[x, y, z], ...]``, optional ``times``, ``total_time``, ``r``).

    Parameters
    ----------
    path : str or Path
        A ``.csv`` or ``.toml`` file.
    total_time : float, optional
        Duration when the file gives no times.
    r : int
        Minimized derivative (default 7, C^6).
    """
    path = Path(path)
    if not path.exists():
        raise InvalidInputError(f"waypoint file {path} does not exist")
    if path.suffix.lower() == ".toml":
        import tomllib

        data = tomllib.loads(path.read_text())
        if "points" not in data:
            raise InvalidInputError(f"{path}: a TOML waypoint file needs 'points = [[x, y, z], ...]'")
        return Waypoints(data["points"], data.get("times"), total_time or data.get("total_time"),
                         int(data.get("r", r)))
    rows = list(csv.reader(path.read_text().splitlines()))
    rows = [r_ for r_ in rows if r_ and not r_[0].lstrip().startswith("#")]
    header = None
    try:
        [float(v) for v in rows[0]]
    except ValueError:
        header = [h.strip().lower() for h in rows[0]]
        rows = rows[1:]
    try:
        A = np.array([[float(v) for v in r_] for r_ in rows])
    except ValueError as exc:
        raise InvalidInputError(f"{path}: every row must hold numbers ({exc})") from exc
    if A.ndim != 2 or A.shape[0] < 2:
        raise InvalidInputError(f"{path}: at least 2 waypoints are needed")
    times = None
    if header is not None:
        col = {h: i for i, h in enumerate(header)}
        if not {"x", "y", "z"} <= set(col):
            raise InvalidInputError(f"{path}: the header must name x, y, z (and optionally psi, t); got {header}")
        pts = A[:, [col["x"], col["y"], col["z"]] + ([col["psi"]] if "psi" in col else [])]
        if "t" in col:
            times = A[:, col["t"]]
    else:
        pts = A[:, :4] if A.shape[1] >= 4 else A[:, :3]
    return Waypoints(pts, None if times is None else tuple(times), total_time, r)
