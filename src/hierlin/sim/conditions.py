"""Realistic flight conditions for :func:`hierlin.sim.api`: sample-and-hold control at a rate,
measurement delay, actuator limits, seeded measurement noise, external forces on the load and
the drone (constant, gust, seeded random). Model mismatch needs no option: pass a plant whose
parameters differ from the controller's.

With any of these, the run is integrated interval by interval between control instants with
classical RK4 substeps (at most ``max_substep`` = 1 ms; the held input is constant on each
interval, so the integrator sees a smooth right-hand side), the controller is evaluated at the
control instants on the *measured* state, and the monitors are checked at every instant
(located to one control period).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hierlin.errors import InvalidInputError, SingularStateError

__all__ = ["ActuatorLimits", "MeasurementNoise", "Disturbance"]


@dataclass(frozen=True)
class ActuatorLimits:
    """Saturation of the input: f in [f_min, f_max] (N), |M_i| <= M_max[i] (N m)."""

    f_max: float = np.inf
    f_min: float = 0.0
    M_max: tuple = (np.inf, np.inf, np.inf)

    def __post_init__(self):
        M = np.broadcast_to(np.asarray(self.M_max, dtype=float), (3,))
        if not (self.f_max > self.f_min >= 0) or np.any(M <= 0):
            raise InvalidInputError(f"limits need f_max > f_min >= 0 and M_max > 0; got {self!r}")
        object.__setattr__(self, "M_max", tuple(M.tolist()))

    def apply(self, u: np.ndarray) -> np.ndarray:
        out = np.array(u, dtype=float)
        out[0] = min(max(out[0], self.f_min), self.f_max)
        out[1:4] = np.clip(out[1:4], -np.asarray(self.M_max), np.asarray(self.M_max))
        return out


@dataclass(frozen=True)
class MeasurementNoise:
    """Gaussian noise on the measured state (standard deviations per block), seeded; the noisy
    state is put back on the manifold (unit q and p, omega ⟂ p) before the controller sees it.

    Parameters
    ----------
    position : float
        On x_L, m.
    velocity : float
        On v_L, m/s.
    attitude : float
        On the quaternion components (before normalization).
    rate : float
        On Omega_B, rad/s.
    cable : float
        On p (before normalization).
    cable_rate : float
        On omega, rad/s.
    seed : int
    """

    position: float = 0.0
    velocity: float = 0.0
    attitude: float = 0.0
    rate: float = 0.0
    cable: float = 0.0
    cable_rate: float = 0.0
    seed: int = 0

    def std(self) -> np.ndarray:
        s = np.zeros(19)
        s[0:4], s[4:7], s[7:10], s[10:13] = self.attitude, self.rate, self.position, self.velocity
        s[13:16], s[16:19] = self.cable, self.cable_rate
        if np.any(s < 0) or not np.all(np.isfinite(s)):
            raise InvalidInputError(f"noise standard deviations must be finite and nonnegative; got {self!r}")
        return s


@dataclass(frozen=True)
class Disturbance:
    """External forces (N, world frame) on the load and on the drone.

    Parameters
    ----------
    load, drone : tuple of 3 floats
        Constant forces.
    gust_load, gust_drone : tuple of 3 floats
        Amplitude of a (1 - cos) gust on [gust_start, gust_start + gust_duration].
    gust_start, gust_duration : float
        In s.
    random_load, random_drone : float
        Standard deviation of a seeded random force, piecewise constant over ``random_hold`` s.
    random_hold : float
        In s.
    seed : int
    """

    load: tuple = (0.0, 0.0, 0.0)
    drone: tuple = (0.0, 0.0, 0.0)
    gust_load: tuple = (0.0, 0.0, 0.0)
    gust_drone: tuple = (0.0, 0.0, 0.0)
    gust_start: float = 0.0
    gust_duration: float = 1.0
    random_load: float = 0.0
    random_drone: float = 0.0
    random_hold: float = 0.1
    seed: int = 0
    _table: dict = field(default_factory=dict, repr=False, compare=False)

    def forces(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        F_L = np.array(self.load, dtype=float)
        F_B = np.array(self.drone, dtype=float)
        if self.gust_duration > 0 and self.gust_start <= t <= self.gust_start + self.gust_duration:
            s = 0.5 * (1 - np.cos(2 * np.pi * (t - self.gust_start) / self.gust_duration))
            F_L = F_L + s * np.asarray(self.gust_load)
            F_B = F_B + s * np.asarray(self.gust_drone)
        if self.random_load or self.random_drone:
            k = int(np.floor(t / self.random_hold))
            if k not in self._table:
                rng = np.random.default_rng(np.random.SeedSequence([self.seed, k]))
                self._table[k] = rng.normal(size=6)
            r = self._table[k]
            F_L = F_L + self.random_load * r[0:3]
            F_B = F_B + self.random_drone * r[3:6]
        return F_L, F_B


def held_control(fast, t, x):
    """(u, None) from the controller at a control instant, or (None, (status, message)) when it
    refuses (singular state) or returns a non-finite input — shared by the sampled plants."""
    from hierlin.sim.api import Status

    try:
        u = fast(t, x)
    except SingularStateError as exc:
        status = Status.SINGULAR_BETA1 if exc.which == "beta1" else Status.SINGULAR_DECOUPLING
        return None, (status, f"{status.value}: {exc}")
    if not np.all(np.isfinite(u)):
        return None, (Status.NONFINITE_CONTROL, f"the control became non-finite at t = {t:.4f} s")
    return u, None


def held_inputs(us, n_samples: int) -> np.ndarray:
    """The input applied at each sample of a sample-and-hold run (the last one repeated at the
    final sample; zeros when the run stopped before its first input)."""
    if not us:
        return np.zeros((n_samples, 4))
    return np.array(us + [us[-1]])[:n_samples]


def _hold_interval(rhs, x, u, t, h, n_sub):
    """RK4 over one control period with the input held; (x, finite?)."""
    for j in range(n_sub):
        tj = t + j * h
        k1 = rhs(tj, x, u)
        k2 = rhs(tj + h / 2, x + h / 2 * k1, u)
        k3 = rhs(tj + h / 2, x + h / 2 * k2, u)
        k4 = rhs(tj + h, x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if not np.all(np.isfinite(x)):
            return x, False
    return x, True


def simulate_sampled(model, controller, x0, t_end, *, control_rate, delay, limits, noise,
                     disturbance, max_substep, norm_tol, throw, base_settings):
    """The sample-and-hold loop (see the module docstring); called by :func:`hierlin.sim.api`."""
    from hierlin.sim.api import Status, _result
    from hierlin.quadload.state import normalize_state

    if control_rate is None or not (np.isfinite(control_rate) and control_rate > 0):
        raise InvalidInputError(f"control_rate must be a positive number of Hz with these conditions; "
                                f"got {control_rate!r}")
    if not (np.isfinite(delay) and delay >= 0):
        raise InvalidInputError(f"delay must be a nonnegative number of s; got {delay!r}")
    dt = 1.0 / float(control_rate)
    n_sub = max(1, int(np.ceil(dt / max_substep - 1e-9)))
    h = dt / n_sub
    n_int = int(np.ceil(t_end / dt - 1e-9))
    std = noise.std() if noise is not None else None
    rng = np.random.default_rng(noise.seed) if noise is not None else None
    dist = disturbance
    fast = getattr(controller, "control_unchecked", None) or (lambda t, x: controller(t, x))

    def rhs(t, x, u):
        xd = model.dynamics_unchecked(x, u)
        if dist is not None:
            F_L, F_B = dist.forces(t)
            xd = xd + model.force_terms(x, F_L, F_B)
        return xd

    ts, xs, us = [0.0], [x0.copy()], []
    x = x0.copy()
    status, message, t_stop = Status.COMPLETED, f"completed the run to t = {t_end:g} s", t_end
    d_start = None
    delay_steps = int(round(delay / dt))
    for k in range(n_int):
        t = k * dt
        xm = xs[max(0, k - delay_steps)] if delay_steps else x
        if std is not None:
            xm = normalize_state(xm + std * rng.normal(size=19))
        u, failure = held_control(fast, t, xm)
        if failure is not None:
            (status, message), t_stop = failure, t
            break
        if limits is not None:
            u = limits.apply(u)
        us.append(u)
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging run is stopped below
            x, ok = _hold_interval(rhs, x, u, t, h, n_sub)
        t_next = min((k + 1) * dt, t_end)
        if not ok:
            status, message, t_stop = Status.SOLVER_FAILURE, f"the state became non-finite near t = {t_next:.4f} s", t
            break
        ts.append((k + 1) * dt)
        xs.append(x.copy())
        tension = float(model.tension_unchecked(x, u))
        if dist is not None:
            F_L, F_B = dist.forces(t_next)
            p = x[13:16]
            P = model.params
            tension += (-P.m_L * (p @ F_B) + P.m_B * (p @ F_L)) / P.m_total
        drift = max(abs(np.linalg.norm(x[0:4]) - 1), abs(np.linalg.norm(x[13:16]) - 1))
        if tension <= 0:
            status, message, t_stop = Status.SLACK_CABLE, f"slack cable: the tension reached {tension:.3e} N at t = {t_next:.4f} s (located to one control period)", t_next
            break
        if drift > norm_tol:
            status, message, t_stop = Status.NORM_DRIFT, f"norm drift: the unit-norm constraints drifted by {drift:.2e}", t_next
            break
    T = np.array(ts)
    X = np.array(xs)
    settings = dict(base_settings)
    settings.update({"integrator": "sample-and-hold RK4", "control_rate_hz": float(control_rate),
                     "substep": h, "delay": delay,
                     "limits": None if limits is None else repr(limits),
                     "noise": None if noise is None else repr(noise),
                     "disturbance": None if disturbance is None else repr(disturbance)})
    U_applied = held_inputs(us, len(T))
    return _result(model, controller, T, X, status, message, t_stop, X[-1].copy(), settings,
                   len(T) - 1, 4 * n_sub * (len(T) - 1), throw, u_applied=U_applied)
