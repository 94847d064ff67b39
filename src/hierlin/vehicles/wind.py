"""Aerodynamics and wind: drag on the drone and on the load through their airspeeds, and a wind
field (constant, a (1 - cos) gust, Dryden turbulence), as forces the sample-and-hold loop adds
through the plant's ``force_terms`` (``fly(..., control_rate=..., aero=Aerodynamics(...))``).

Drag (world frame; v_rel = v - w the body's velocity relative to the air, w the wind)::

    load:   F_L = -1/2 rho (C_d A)_L |v_rel,L| v_rel,L
    drone:  F_B = -1/2 rho (C_d A)_B |v_rel,B| v_rel,B  -  k_r R diag(1, 1, 0) R^T v_rel,B

the second drone term the linear rotor drag (blade flapping and induced drag, in the rotor
plane; taken with a constant coefficient instead of one proportional to the rotor speeds). The
drone's velocity is v_B = v_L - l omega × p (from x_B = x_L - l p). Both bodies see the same
wind (the cable is short against the turbulence scales).

Dryden turbulence (MIL-F-8785C §3.7, atmospheric disturbances: the low-altitude model,
h < 1000 ft; also MIL-HDBK-1797 and the MATLAB Aerospace Blockset "Dryden Wind Turbulence
Model"), in feet and ft/s as the standard states them, converted to SI here::

    sigma_w = 0.1 W_20,   sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4
    L_w = h,              L_u = L_v = h / (0.177 + 0.000823 h)^1.2

W_20 the wind speed at 20 ft: 15 kt light, 30 kt moderate, 45 kt severe. With V the mean
airspeed (Taylor's frozen turbulence, temporal frequency omega = V Omega), the one-sided spectra
(integral over omega in [0, inf) = sigma^2) and the shaping filters driven by unit-intensity
white noise::

    Phi_u(omega) = sigma_u^2 (2 L_u / (pi V)) / (1 + (L_u omega / V)^2)
    Phi_v(omega) = sigma_v^2 (L_v / (pi V)) (1 + 3 (L_v omega / V)^2) / (1 + (L_v omega / V)^2)^2
    H_u(s) = sigma_u sqrt(2 L_u / V) / (1 + (L_u / V) s)
    H_v(s) = sigma_v sqrt(L_v / V) (1 + sqrt(3) (L_v / V) s) / (1 + (L_v / V) s)^2

(w as v with L_w, sigma_w), so that the autocorrelations are R_u(tau) = sigma_u^2
exp(-V tau / L_u), R_v(tau) = sigma_v^2 (1 - V tau / (2 L_v)) exp(-V tau / L_v). The filters
are sampled exactly (the discrete state-space of the continuous filter
with the noise's covariance over a sample, Van Loan's method), started at their stationary
distribution, on a grid of ``dt`` s over ``duration`` s, and interpolated linearly between grid
points. u is along the mean wind's horizontal direction (world x without one), v across it,
w vertical. Below 10 ft (where L_w = h vanishes) the model is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hierlin.errors import InvalidInputError

__all__ = ["Dryden", "Wind", "Aerodynamics", "dryden_parameters", "dryden_psd", "dryden_autocorrelation",
           "SEVERITY_W20"]

FT = 0.3048
KT = 0.514444
#: W_20 of MIL-F-8785C (wind speed at 20 ft) in m/s for each severity.
SEVERITY_W20 = {"light": 15 * KT, "moderate": 30 * KT, "severe": 45 * KT}


def _finite(name, v, *, positive=False, nonneg=False):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v) \
            or (positive and v <= 0) or (nonneg and v < 0):
        kind = "positive " if positive else "nonnegative " if nonneg else ""
        raise InvalidInputError(f"{name} must be a {kind}finite number; got {name} = {v!r}")
    return float(v)


def _vec3(name, v):
    a = np.asarray(v, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{name} must be 3 finite numbers (m/s, world frame); got {name} = {v!r}")
    return tuple(a.tolist())


def dryden_parameters(altitude: float, W20: float) -> dict:
    """sigma_u, sigma_v, sigma_w (m/s) and L_u, L_v, L_w (m) of the low-altitude model at an
    altitude (m, at least 10 ft) for a wind speed W20 (m/s) at 20 ft (module docstring)."""
    h = altitude / FT
    if not 10.0 <= h < 1000.0:
        raise InvalidInputError(f"altitude must be in [10 ft, 1000 ft) = [3.048, 304.8) m for the low-altitude "
                                f"Dryden model; got altitude = {altitude!r} m")
    c = 0.177 + 0.000823 * h
    s_w = 0.1 * W20
    s_u = s_w / c ** 0.4
    L_u = h / c ** 1.2 * FT
    return {"sigma_u": s_u, "sigma_v": s_u, "sigma_w": s_w, "L_u": L_u, "L_v": L_u, "L_w": h * FT}


def dryden_psd(omega, sigma: float, L: float, V: float, longitudinal: bool) -> np.ndarray:
    """The one-sided Dryden spectrum Phi(omega) in (m/s)^2 / (rad/s) (module docstring)."""
    x = L * np.asarray(omega, dtype=float) / V
    if longitudinal:
        return sigma ** 2 * 2 * L / (math.pi * V) / (1 + x ** 2)
    return sigma ** 2 * L / (math.pi * V) * (1 + 3 * x ** 2) / (1 + x ** 2) ** 2


def dryden_autocorrelation(tau, sigma: float, L: float, V: float, longitudinal: bool) -> np.ndarray:
    """R(tau) in (m/s)^2 of the Dryden spectrum (module docstring)."""
    a = V * np.abs(np.asarray(tau, dtype=float)) / L
    return sigma ** 2 * np.exp(-a) * (1.0 if longitudinal else (1 - a / 2))


def _filter(sigma, L, V, longitudinal):
    """(A, B, C) of the shaping filter driven by unit-intensity white noise."""
    T = L / V
    if longitudinal:
        return np.array([[-1 / T]]), np.array([[1.0]]), np.array([[sigma * math.sqrt(2 * L / V) / T]])
    K = sigma * math.sqrt(L / V)
    return (np.array([[0.0, 1.0], [-1 / T ** 2, -2 / T]]), np.array([[0.0], [1.0]]),
            np.array([[K / T ** 2, K * math.sqrt(3) / T]]))


def _sampled(A, B, dt):
    """(Ad, Qd): x_{k+1} = Ad x_k + e_k, e_k ~ N(0, Qd), the exact sampling of x' = A x + B w."""
    from scipy.linalg import expm
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n], M[:n, n:], M[n:, n:] = -A, B @ B.T, A.T
    F = expm(M * dt)
    Ad = F[n:, n:].T
    Qd = Ad @ F[:n, n:]
    return Ad, 0.5 * (Qd + Qd.T)


@dataclass(frozen=True)
class Dryden:
    """Dryden turbulence (MIL-F-8785C, low altitude), seeded (module docstring).

    Parameters
    ----------
    severity : {"light", "moderate", "severe"}
        W_20 = 15, 30 or 45 kt (ignored when ``W20`` is given).
    altitude : float
        m, in [3.048, 304.8) (10 to 1000 ft); default 3.048.
    airspeed : float
        Mean airspeed V in m/s that turns the spatial spectra into temporal ones (default 3:
        about the T = 7 saddle's speed).
    W20 : float, optional
        Wind speed at 20 ft in m/s, in place of ``severity``.
    duration : float
        s of turbulence generated (default 60); a query past it is refused.
    dt : float
        Grid spacing in s (default 0.005).
    seed : int
    """

    severity: str = "light"
    altitude: float = 10 * FT
    airspeed: float = 3.0
    W20: float | None = None
    duration: float = 60.0
    dt: float = 0.005
    seed: int = 0
    _table: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.W20 is None and self.severity not in SEVERITY_W20:
            raise InvalidInputError(f"severity must be one of {sorted(SEVERITY_W20)} (or pass W20 in m/s); "
                                    f"got severity = {self.severity!r}")
        if self.W20 is not None:
            _finite("W20", self.W20, nonneg=True)
        _finite("airspeed", self.airspeed, positive=True)
        _finite("duration", self.duration, positive=True)
        _finite("dt", self.dt, positive=True)
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise InvalidInputError(f"seed must be a nonnegative integer; got seed = {self.seed!r}")
        if self.duration / self.dt > 5e7:
            raise InvalidInputError(f"duration / dt = {self.duration / self.dt:.3g} grid points is more than 5e7: "
                                    "raise dt or shorten duration")
        self.parameters()

    def parameters(self) -> dict:
        """sigma_u, sigma_v, sigma_w (m/s), L_u, L_v, L_w (m) and V (m/s)."""
        W20 = SEVERITY_W20[self.severity] if self.W20 is None else float(self.W20)
        return dryden_parameters(float(self.altitude), W20) | {"V": float(self.airspeed)}

    def series(self) -> tuple[np.ndarray, np.ndarray]:
        """(t, (u, v, w)): the grid (K,) and the turbulence (K, 3) in m/s, along the (u, v, w)
        axes (the wind frame); generated once, by filtering seeded white noise."""
        if "series" not in self._table:
            from scipy.linalg import solve_continuous_lyapunov
            from scipy.signal import lfilter, ss2tf
            P = self.parameters()
            n = int(math.ceil(self.duration / self.dt)) + 2
            out = np.zeros((n, 3))
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, 8785]))
            for j, (s, L) in enumerate(((P["sigma_u"], P["L_u"]), (P["sigma_v"], P["L_v"]),
                                        (P["sigma_w"], P["L_w"]))):
                A, B, C = _filter(s, L, P["V"], j == 0)
                Ad, Qd = _sampled(A, B, self.dt)
                G = np.linalg.cholesky(Qd)
                x0 = np.linalg.cholesky(solve_continuous_lyapunov(A, -B @ B.T)) @ rng.standard_normal(len(A))
                noise = rng.standard_normal((n, len(A)))
                # y_k = C Ad^k x0 + sum_{i<k} C Ad^(k-1-i) G n_i: the forced part by lfilter on
                # each noise channel (H(z) = C (zI - Ad)^-1 G_c), the free part by the recursion
                # until it has decayed below 1e-17 of its start (exp(-40))
                y = np.zeros(n)
                for c in range(len(A)):
                    b, a = ss2tf(Ad, G[:, c:c + 1], C, np.zeros((1, 1)))
                    y += lfilter(b[0], a, noise[:, c])
                z = x0.copy()
                for k in range(min(n, int(math.ceil(40 * L / P["V"] / self.dt)) + 1)):
                    y[k] += (C @ z)[0]
                    z = Ad @ z
                out[:, j] = y
            self._table["series"] = (np.arange(n) * self.dt, out)
        return self._table["series"]

    def velocity(self, t) -> np.ndarray:
        """The turbulence (u, v, w) in m/s at t (float (3,), or (K,) -> (K, 3)), linear between
        grid points."""
        ts, U = self.series()
        if isinstance(t, (float, int)) and 0 <= t <= self.duration:  # one time: the loops' hot path
            k = min(int(t / self.dt), len(ts) - 2)
            a = (t - k * self.dt) / self.dt
            return U[k] * (1 - a) + U[k + 1] * a
        t = np.asarray(t, dtype=float)
        if np.any(t < 0) or np.any(t > self.duration):
            raise InvalidInputError(f"the turbulence is generated on [0, duration = {self.duration:g}] s; asked at "
                                    f"t = {float(np.max(t)):g} s: raise Dryden(duration=...)")
        k = np.minimum((t / self.dt).astype(int), len(ts) - 2)
        a = (t - ts[k]) / self.dt
        return U[k] * (1 - a)[..., None] + U[k + 1] * a[..., None]


@dataclass(frozen=True)
class Wind:
    """A wind field (world frame, m/s): constant + a (1 - cos) gust + Dryden turbulence.

    Parameters
    ----------
    mean : tuple of 3 floats
        Constant wind, m/s.
    gust : tuple of 3 floats
        Peak of a (1 - cos) gust on [gust_start, gust_start + gust_duration], m/s.
    gust_start, gust_duration : float
        s.
    turbulence : Dryden, optional
    """

    mean: tuple = (0.0, 0.0, 0.0)
    gust: tuple = (0.0, 0.0, 0.0)
    gust_start: float = 0.0
    gust_duration: float = 1.0
    turbulence: Dryden | None = None

    def __post_init__(self):
        object.__setattr__(self, "mean", _vec3("mean", self.mean))
        object.__setattr__(self, "gust", _vec3("gust", self.gust))
        _finite("gust_start", self.gust_start)
        _finite("gust_duration", self.gust_duration, positive=True)
        if self.turbulence is not None and not isinstance(self.turbulence, Dryden):
            raise InvalidInputError(f"turbulence must be a Dryden or None; got {self.turbulence!r}")
        mh = math.hypot(self.mean[0], self.mean[1])
        c, s = (self.mean[0] / mh, self.mean[1] / mh) if mh > 0 else (1.0, 0.0)
        object.__setattr__(self, "_axes", np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))

    @property
    def axes(self) -> np.ndarray:
        """The turbulence's (u, v, w) axes in the world frame, as the columns of a (3, 3)
        rotation (u along the mean wind's horizontal direction, world x without one); a new
        array."""
        return self._axes.copy()

    def velocity(self, t: float) -> np.ndarray:
        """The wind at t, (3,) m/s, world frame."""
        w = np.array(self.mean)
        if self.gust_start <= t <= self.gust_start + self.gust_duration:
            s = 0.5 * (1 - math.cos(2 * math.pi * (t - self.gust_start) / self.gust_duration))
            w = w + s * np.asarray(self.gust)
        if self.turbulence is not None:
            w = w + self._axes @ self.turbulence.velocity(t)
        return w


@dataclass(frozen=True)
class Aerodynamics:
    """Drag on both bodies through their airspeeds, in a wind (module docstring).

    Parameters
    ----------
    wind : Wind, optional
        Default: still air.
    rho : float
        Air density, kg/m^3 (default 1.225, sea level ISA).
    load_cda : float
        (C_d A) of the load, m^2 (default 0.47 * pi 0.03^2 = 1.33e-3: a 6 cm sphere).
    drone_cda : float
        (C_d A) of the drone's body, m^2 (default 1.0 * 0.01: a 10 cm x 10 cm flat-ish frame).
    rotor_drag : float
        k_r, linear rotor drag in the rotor plane, N s/m (default 0.03: an order of magnitude for
        a 0.3 kg vehicle, about 1 % of the thrust per m/s; set it to your vehicle's).
    """

    wind: Wind | None = None
    rho: float = 1.225
    load_cda: float = 0.47 * math.pi * 0.03 ** 2
    drone_cda: float = 0.01
    rotor_drag: float = 0.03

    def __post_init__(self):
        if self.wind is not None and not isinstance(self.wind, Wind):
            raise InvalidInputError(f"wind must be a Wind or None; got {self.wind!r}")
        _finite("rho", self.rho, positive=True)
        for name in ("load_cda", "drone_cda", "rotor_drag"):
            _finite(name, getattr(self, name), nonneg=True)

    def forces(self, t: float, x: np.ndarray, l: float) -> tuple[np.ndarray, np.ndarray]:
        """(F_L, F_B) in N, world frame, at a state whose first 19 entries are the quad-load's,
        cable length ``l`` in m."""
        vx, vy, vz, p1, p2, p3, w1, w2, w3 = (float(v) for v in x[10:19])
        # v_B = v_L - l omega x p
        v_B = (vx - l * (w2 * p3 - w3 * p2), vy - l * (w3 * p1 - w1 * p3), vz - l * (w1 * p2 - w2 * p1))
        return self.forces_at_velocities(t, x[0:4], (vx, vy, vz), v_B)

    def forces_at_velocities(self, t: float, q, v_L, v_B) -> tuple[np.ndarray, np.ndarray]:
        """(F_L, F_B) in N, world frame, from the attitude and the two bodies' velocities (what
        :meth:`forces` reads from a taut state; a slack cable's free state gives them directly).

        Parameters
        ----------
        t : float
            Time in s (the wind's).
        q : array_like, shape (4,)
            The drone's unit quaternion, scalar first (for the rotor drag's rotor plane).
        v_L, v_B : array_like, shape (3,)
            The load's and the drone's velocities in m/s, world frame.

        Returns
        -------
        tuple of numpy.ndarray
        """
        q0, q1, q2, q3 = (float(v) for v in q)
        vx, vy, vz = (float(v) for v in v_L)
        wx, wy, wz = self.wind.velocity(t).tolist() if self.wind is not None else (0.0, 0.0, 0.0)
        bx, by, bz = (float(v_B[0]) - wx, float(v_B[1]) - wy, float(v_B[2]) - wz)
        lx, ly, lz = vx - wx, vy - wy, vz - wz
        cL = -0.5 * self.rho * self.load_cda * math.sqrt(lx * lx + ly * ly + lz * lz)
        cB = -0.5 * self.rho * self.drone_cda * math.sqrt(bx * bx + by * by + bz * bz)
        F_B = [cB * bx, cB * by, cB * bz]
        if self.rotor_drag:
            e1, e2, e3 = 2 * (q1 * q3 + q0 * q2), 2 * (q2 * q3 - q0 * q1), 1 - 2 * (q1 * q1 + q2 * q2)
            along = e1 * bx + e2 * by + e3 * bz
            k = self.rotor_drag
            F_B = [F_B[0] - k * (bx - along * e1), F_B[1] - k * (by - along * e2), F_B[2] - k * (bz - along * e3)]
        return np.array([cL * lx, cL * ly, cL * lz]), np.array(F_B)
