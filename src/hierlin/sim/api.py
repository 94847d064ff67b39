"""Closed-loop simulation with a status, never a silent NaN.

:func:`simulate` integrates ``xdot = f0(x) + g(x) k(t, x)`` with SciPy's DOP853 (default
rtol 1e-10, atol 1e-12), stepping the solver itself so that a run that cannot go on keeps what
it computed: the singularity monitors (beta1, det beta2, and the cable tension where the model
has one) are located by root finding on the solver's dense output between steps, like
``solve_ivp`` events, and the run ends there with a :class:`Status` that names the reason.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from hierlin.errors import InvalidInputError, SimulationError, SingularStateError

__all__ = ["Status", "SimulationResult", "simulate", "linear_response", "paper_outputs"]


class Status(enum.Enum):
    """How a run ended."""

    COMPLETED = "completed"
    SINGULAR_BETA1 = "singular beta1"
    SINGULAR_DECOUPLING = "singular decoupling matrix"
    SLACK_CABLE = "slack cable"
    NORM_DRIFT = "norm drift"
    SOLVER_FAILURE = "solver failure"
    NONFINITE_CONTROL = "non-finite control"


@dataclass(frozen=True)
class SimulationResult:
    """A closed-loop run and how it was made.

    Attributes
    ----------
    t : numpy.ndarray, shape (K,)
        Sample times in s (``t_eval`` clipped to where the run ended).
    x : numpy.ndarray, shape (K, n)
        States.
    u : numpy.ndarray, shape (K, m)
        Inputs k(t, x).
    h : numpy.ndarray, shape (K, n_outputs)
        Virtual outputs h_i.
    xi : tuple of numpy.ndarray
        Linearized states xi_i, each (K, r_i).
    linear : tuple of numpy.ndarray
        Linear responses exp((A_i + B_i F_i) t) xi_i(0), each (K, r_i).
    deviation : numpy.ndarray, shape (K, n_outputs)
        h_i(t) - L_i(t) (first entries of ``xi`` minus ``linear``).
    dets : numpy.ndarray, shape (K, n_layers)
        Determinant of each layer's decoupling matrix (beta1, det beta2).
    tension : numpy.ndarray or None
        Cable tension in N, where the model defines one.
    status : Status
    message : str
        A sentence saying how the run ended.
    t_final : float
        Time at which the integration stopped.
    x_final : numpy.ndarray
        State at ``t_final``.
    settings : dict
        Solver, tolerances, parameters, gains, reference and package version.
    n_steps, n_rhs : int
        Accepted steps and right-hand-side evaluations.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    h: np.ndarray
    xi: tuple
    linear: tuple
    deviation: np.ndarray
    dets: np.ndarray
    tension: object
    status: Status
    message: str
    t_final: float
    x_final: np.ndarray
    settings: dict = field(default_factory=dict)
    n_steps: int = 0
    n_rhs: int = 0

    @property
    def beta1(self) -> np.ndarray:
        """beta1 along the run."""
        return self.dets[:, 0]

    @property
    def det_beta2(self) -> np.ndarray:
        """det(beta2) along the run."""
        return self.dets[:, 1]

    @property
    def max_deviation(self):
        """max_t |h_i(t) - L_i(t)| for each output (None for a controller without linearized
        coordinates)."""
        return None if self.deviation is None else np.max(np.abs(self.deviation), axis=0)

    def tracking_error(self, t_from: float = 0.0) -> np.ndarray:
        """‖x_L - x_d‖ in m at the samples with t >= t_from."""
        sel = self.t >= t_from
        h = self.h[sel]
        return np.linalg.norm(h[:, 0:3], axis=1)

    @property
    def ok(self) -> bool:
        return self.status is Status.COMPLETED


def linear_response(closed_loop: np.ndarray, xi0: np.ndarray, t: np.ndarray) -> np.ndarray:
    """exp(M t) xi0 for each time in t; returns (len(t), r).

    By the eigendecomposition M = V diag(w) V^-1 when V is well conditioned (cond <= 1e3: the
    error is then below ~1e-13 |xi0|, checked against scipy.linalg.expm in the tests), else by
    scipy.linalg.expm at every time (repeated poles, e.g. Poles([-1, -1])).
    """
    t = np.asarray(t, dtype=float)
    M = np.asarray(closed_loop, dtype=float)
    xi0 = np.asarray(xi0, dtype=float)
    w, V = np.linalg.eig(M)
    if np.linalg.cond(V) <= 1e3:
        c = np.linalg.solve(V, xi0.astype(complex))
        return ((np.exp(np.outer(t, w)) * c) @ V.T).real
    E = scipy.linalg.expm(t[:, None, None] * M[None])
    return E @ xi0


def _version():
    from hierlin._version import __version__

    return __version__


def simulate(model, controller, x0, t_end: float, *, t_eval=None, dt: float = 0.01,
             method: str = "DOP853", rtol: float = 1e-10, atol: float = 1e-12,
             max_step: float = np.inf, norm_tol: float = 1e-6, singular_margin: float = 1e-6,
             integrator: str = "python", control_rate: float | None = None, delay: float = 0.0,
             limits=None, noise=None, disturbance=None, max_substep: float = 1e-3,
             plant: str = "ode", timestep: float = 1e-3,
             throw: bool = False, progress: bool = False) -> SimulationResult:
    """Simulate the closed loop of ``model`` with ``controller`` from ``x0`` on [0, t_end].

    Parameters
    ----------
    model : QuadLoad or another plant
        Needs ``dynamics_unchecked(x, u)`` and ``validate_state(x, name)``.
    controller : LinearizingController
    x0 : array_like, shape (n,)
        Initial state (validated).
    t_end : float
        Final time in s.
    t_eval : array_like, optional
        Sample times (default: 0, dt, 2 dt, ..., t_end).
    dt : float
        Sample spacing when t_eval is not given (default 0.01 s).
    method : str
        A SciPy ``OdeSolver``: "DOP853" (default), "RK45", "Radau", ...
    rtol, atol : float
        Solver tolerances (defaults 1e-10, 1e-12).
    max_step : float
        Largest solver step in s.
    norm_tol : float
        The run ends with ``Status.NORM_DRIFT`` when |‖q‖ - 1| or |‖p‖ - 1| exceeds this.
    singular_margin : float
        The run also ends, with the status of that monitor, when a singularity monitor (beta1,
        det beta2, R(3,3), N1, the tension) falls below ``singular_margin`` times its initial
        magnitude without changing sign: some conditions are approached asymptotically (at
        R(3,3) -> 0 the yaw output's derivatives blow up), and the solver would otherwise crawl
        there with ever smaller steps. 0 disables it.
    integrator : {"python", "compiled"}
        "python" (default): SciPy's solver stepped from Python, the controller compiled when
        its backend is, singularities located by root finding between steps. "compiled": the
        whole closed loop (model, controller, DOP853 with SciPy's coefficients and step-size
        control) runs in the compiled extension, about 50x faster; results are the solver's
        accepted steps (``t_eval`` and ``dt`` are ignored), and a singular monitor stops the run
        at the first step past it (the event is located to one step, not by root finding).
        Needs a controller with the compiled backend and the plant it was built for.
    control_rate : float, optional
        Sample-and-hold control at this rate in Hz (default: continuous control). With it, or
        with any of the next options, the run goes through
        :func:`hierlin.sim.conditions.simulate_sampled` (RK4 substeps of at most ``max_substep``
        between control instants; samples at the control instants).
    delay : float
        Measurement delay in s (rounded to whole control periods).
    limits : ActuatorLimits, optional
    noise : MeasurementNoise, optional
    disturbance : Disturbance, optional
        See :mod:`hierlin.sim.conditions`. Model mismatch: pass a ``model`` whose parameters differ
        from the controller's.
    max_substep : float
        Largest RK4 substep in s under sample-and-hold (default 1 ms).
    plant : {"ode", "mujoco"}
        "mujoco" flies the vehicle in MuJoCo (:mod:`hierlin.sim.mujoco`, optional extra) with
        sample-and-hold at ``control_rate``; MuJoCo's RK4 step is ``timestep``.
    timestep : float
        MuJoCo's step in s (default 1 ms; the control period must be a multiple).
    throw : bool
        Raise :class:`~hierlin.errors.SimulationError` (carrying the partial result) when the
        run does not complete, instead of returning it with its status.
    progress : bool
        Show a progress bar (tqdm, when installed and on a terminal).

    Returns
    -------
    SimulationResult
    """
    x0 = model.validate_state(x0, "x0")
    if x0.ndim != 1:
        raise InvalidInputError(f"x0 must be a single state of shape ({model.state_dim},); got {x0.shape}")
    x0 = np.array(x0, dtype=float)
    if not (isinstance(singular_margin, (int, float)) and 0 <= singular_margin < 1):
        raise InvalidInputError(f"singular_margin must be in [0, 1); got {singular_margin!r}")
    for name, val in (("t_end", t_end), ("dt", dt), ("rtol", rtol), ("atol", atol), ("norm_tol", norm_tol)):
        if isinstance(val, bool) or not isinstance(val, (int, float, np.floating, np.integer)) or not np.isfinite(val) or val <= 0:
            raise InvalidInputError(f"{name} must be a positive finite number; got {name} = {val!r}")
    import scipy.integrate  # here, not at import time: it is a third of `import hierlin`

    solvers = {"DOP853": scipy.integrate.DOP853, "RK45": scipy.integrate.RK45,
               "RK23": scipy.integrate.RK23, "Radau": scipy.integrate.Radau,
               "BDF": scipy.integrate.BDF, "LSODA": scipy.integrate.LSODA}
    if method not in solvers:
        raise InvalidInputError(f"method must be one of {sorted(solvers)}; got {method!r}")
    t_end = float(t_end)
    if t_eval is None:
        n = int(np.floor(t_end / dt + 1e-9)) + 1
        t_eval = np.linspace(0.0, (n - 1) * dt, n)
        if t_eval[-1] < t_end - 1e-12:
            t_eval = np.append(t_eval, t_end)
    else:
        t_eval = np.asarray(t_eval, dtype=float)
        if t_eval.ndim != 1 or t_eval.size == 0 or np.any(np.diff(t_eval) < 0) \
                or t_eval[0] < 0 or t_eval[-1] > t_end + 1e-12 or not np.all(np.isfinite(t_eval)):
            raise InvalidInputError("t_eval must be a nonempty increasing array of times in [0, t_end]")

    if plant not in ("ode", "mujoco"):
        raise InvalidInputError(f"plant must be 'ode' or 'mujoco'; got {plant!r}")
    if plant == "mujoco":
        from hierlin.sim.mujoco import simulate_mujoco

        x0 = model.validate_state(x0, "x0")
        base = {"method": "MuJoCo RK4", "rtol": None, "atol": None, "max_step": timestep, "dt": None,
                "norm_tol": norm_tol, "singular_margin": None, "t_end": float(t_end)}
        return simulate_mujoco(model, controller, np.array(x0, dtype=float), float(t_end),
                               control_rate=control_rate, timestep=float(timestep),
                               norm_tol=norm_tol, throw=throw, base_settings=base)
    if control_rate is not None or delay or limits is not None or noise is not None or disturbance is not None:
        from hierlin.sim.conditions import simulate_sampled

        base = {"method": "RK4", "rtol": None, "atol": None, "max_step": max_substep, "dt": None,
                "norm_tol": norm_tol, "singular_margin": None, "t_end": float(t_end)}
        return simulate_sampled(model, controller, x0, float(t_end), control_rate=control_rate,
                                delay=float(delay), limits=limits, noise=noise,
                                disturbance=disturbance, max_substep=float(max_substep),
                                norm_tol=norm_tol, throw=throw, base_settings=base)
    if integrator not in ("python", "compiled"):
        raise InvalidInputError(f"integrator must be 'python' or 'compiled'; got {integrator!r}")
    if integrator == "compiled":
        return _simulate_compiled(model, controller, x0, t_end, rtol=rtol, atol=atol,
                                  max_step=max_step, singular_margin=singular_margin, throw=throw,
                                  norm_tol=norm_tol)
    has_tension = hasattr(model, "tension")
    fast = getattr(controller, "_evaluate_fast", controller.evaluate_unchecked)
    n_rhs = [0]
    cache = {}

    def control(t, x):
        key = (t, x.tobytes())
        d = cache.get(key)
        if d is None:
            d = fast(t, x)
            cache.clear()
            cache[key] = d
        return d

    def rhs(t, x):
        n_rhs[0] += 1
        d = control(t, x)
        if not np.all(np.isfinite(d.u)):
            raise _Stop(Status.NONFINITE_CONTROL, t, x, "the control became non-finite")
        return model.dynamics_unchecked(x, d.u)

    monitor_names = list(controller.monitor_names())

    def monitors(t, x):
        d = control(t, x)
        vals = controller.monitors(t, x, d)
        if has_tension:
            vals.append(float(model.tension_unchecked(x, d.u)))
        return np.array(vals)

    from scipy.optimize import brentq

    solver = solvers[method](rhs, 0.0, x0, t_end, rtol=rtol, atol=atol, max_step=max_step)
    seg_t, seg_sol = [0.0], []
    status, message = Status.COMPLETED, f"completed the run to t = {t_end:g} s"
    t_stop, x_stop = t_end, None
    g_prev = monitors(0.0, x0)
    g_start = g_prev.copy()
    bar = _progress_bar(progress, t_end)
    n_steps = 0
    try:
        signs = list(controller.monitor_signs() or [0] * len(monitor_names)) + ([1] if has_tension else [])
        wrong = [k for k, gk in enumerate(g_prev)
                 if gk == 0 or not np.isfinite(gk) or (signs[k] != 0 and np.sign(gk) != signs[k])]
        if wrong:
            st, what = _event_status(wrong[0], monitor_names, has_tension)
            listed = ", ".join(f"{_event_status(k, monitor_names, has_tension)[1]} = {g_prev[k]:.3e}"
                               for k in wrong)
            raise _Stop(st, 0.0, x0, "the initial state is singular or on the singular side of "
                        f"a condition (regular states have the hover signs): {listed}")
        while solver.status == "running":
            t_old = solver.t
            try:
                step_message = solver.step()
            except SingularStateError as exc:
                raise _Stop(Status.SINGULAR_DECOUPLING if exc.which != "beta1" else Status.SINGULAR_BETA1,
                            solver.t, solver.y, str(exc)) from None
            if solver.status == "failed":
                raise _diagnose_failure(solver, step_message, monitors(solver.t, solver.y), g_start,
                                        monitor_names, has_tension)
            n_steps += 1
            sol = solver.dense_output()
            g_new = monitors(solver.t, solver.y)
            crossed = [k for k in range(len(g_new)) if np.sign(g_new[k]) != np.sign(g_prev[k]) or g_new[k] == 0]
            if crossed:
                roots = []
                for k in crossed:
                    fk = lambda s, k=k: monitors(s, sol(s))[k]
                    roots.append((brentq(fk, t_old, solver.t, xtol=1e-12, rtol=1e-15), k))
                root, k = min(roots)  # the earliest
                if has_tension:  # a slack cable ends the model's validity: it wins a tie
                    slack = [r for r in roots if r[1] == len(g_new) - 1 and r[0] - root <= 1e-9]
                    if slack:
                        root, k = slack[0]
                seg_t.append(root)
                seg_sol.append(sol)
                st, what = _event_status(k, monitor_names, has_tension)
                raise _Stop(st, root, sol(root), f"{what} crossed zero at t = {root:.6f} s")
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.abs(g_new) / np.abs(g_start)
            if np.any(ratio < singular_margin):
                k = int(np.argmin(ratio))
                seg_t.append(solver.t)
                seg_sol.append(sol)
                st, what = _event_status(k, monitor_names, has_tension)
                raise _Stop(st, solver.t, solver.y,
                            f"{what} fell to {g_new[k]:.3e} at t = {solver.t:.6f} s, below "
                            f"singular_margin = {singular_margin:.0e} times its initial value "
                            f"{g_start[k]:.3e}: the state is at the singular condition")
            y = solver.y
            drift = max(abs(np.linalg.norm(y[0:4]) - 1.0),
                        abs(np.linalg.norm(y[13:16]) - 1.0) if y.size >= 16 else 0.0)
            if drift > norm_tol:
                seg_t.append(solver.t)
                seg_sol.append(sol)
                raise _Stop(Status.NORM_DRIFT, solver.t, y,
                            f"the unit-norm constraints drifted by {drift:.2e} > norm_tol = {norm_tol:.1e}")
            seg_t.append(solver.t)
            seg_sol.append(sol)
            g_prev = g_new
            if bar is not None:
                bar.update(solver.t - t_old)
    except _Stop as stop:
        status, t_stop, x_stop = stop.status, stop.t, np.array(stop.x, dtype=float)
        message = f"{stop.status.value}: {stop.message}"
    finally:
        if bar is not None:
            bar.close()
    if x_stop is None:
        x_stop = np.array(solver.y, dtype=float)
        t_stop = float(solver.t)

    ts = t_eval[t_eval <= t_stop + 1e-12]
    X = _sample(ts, seg_t, seg_sol, x0)
    settings = {
        "method": method, "rtol": rtol, "atol": atol,
        "max_step": None if np.isinf(max_step) else float(max_step), "dt": dt,
        "norm_tol": norm_tol, "singular_margin": singular_margin, "t_end": t_end,
        "integrator": "python", "controller_backend": getattr(controller, "backend", "python"),
    }
    return _result(model, controller, ts, X, status, message, t_stop, x_stop, settings, n_steps,
                   n_rhs[0], throw)


def paper_outputs(t, x, reference) -> np.ndarray:
    """h = (x_Lz - z_d, x_Lx - x_d, x_Ly - y_d, psi - psi_d) (psi wrapped), shape (K, 4)."""
    from hierlin.quadload.state import yaw_of_quat

    r = reference.derivatives(np.asarray(t, dtype=float), 0)[:, 0, :]
    h = np.stack([x[:, 9] - r[:, 2], x[:, 7] - r[:, 0], x[:, 8] - r[:, 1],
                  yaw_of_quat(x[:, 0:4]) - r[:, 3]], axis=-1)
    h[:, 3] -= 2 * np.pi * np.floor(h[:, 3] / (2 * np.pi) + 0.5)
    return h


def _result(model, controller, ts, X, status, message, t_stop, x_stop, settings, n_steps, n_rhs,
            throw, u_applied=None):
    has_tension = hasattr(model, "tension")
    if hasattr(controller, "closed_loop") and hasattr(controller, "trajectory_values"):
        u_ctrl, xi, dets = controller.trajectory_values(ts, X)
        linear = tuple(linear_response(M, a[0], ts) for M, a in zip(controller.closed_loop, xi))
        h = np.stack([a[:, 0] for a in xi], axis=-1)
        Lh = np.stack([a[:, 0] for a in linear], axis=-1)
        dev = h - Lh
        for j, period in controller._periodic.items():
            dev[:, j] = dev[:, j] - period * np.floor(dev[:, j] / period + 0.5)
        u = u_ctrl if u_applied is None else u_applied
    else:  # a baseline: no linearized coordinates
        u = u_applied if u_applied is not None else np.array([controller(t, x) for t, x in zip(ts, X)])
        xi, linear, dev = (), (), None
        h = paper_outputs(ts, X, controller.reference)
        dets = np.zeros((len(ts), 0))
    tension = model.tension_unchecked(X, u) if has_tension else None
    settings = dict(settings)
    settings.update({
        "params": model.params.as_dict() if hasattr(model.params, "as_dict") else repr(model.params),
        "gains": [np.asarray(F).tolist() for F in getattr(controller, "gains", ())],
        "reference": repr(controller.reference),
        "controller": type(controller).__name__,
        "hierlin_version": _version(),
    })
    result = SimulationResult(
        t=ts, x=X, u=u, h=h, xi=xi, linear=linear, deviation=dev, dets=dets,
        tension=tension, status=status, message=message, t_final=float(t_stop), x_final=x_stop,
        settings=settings, n_steps=n_steps, n_rhs=n_rhs)
    if throw and status is not Status.COMPLETED:
        raise SimulationError(message, result=result)
    return result


_C_STATUS = {0: Status.COMPLETED, 90: Status.SOLVER_FAILURE, 91: Status.SOLVER_FAILURE}


def _simulate_compiled(model, controller, x0, t_end, *, rtol, atol, max_step, singular_margin,
                       throw, norm_tol):
    kernel = getattr(controller, "_kernel", None)
    if kernel is None:
        raise InvalidInputError("integrator='compiled' needs a controller with backend='compiled' "
                                "(a C compiler); use integrator='python'")
    plant = getattr(controller, "model", None)
    if plant is None or type(plant) is not type(model) or plant.params != model.params:
        raise InvalidInputError("integrator='compiled' simulates the controller's own model; the plant "
                                "differs (model mismatch): use integrator='python'")
    ctx = controller._ctx
    f0 = model.dynamics_unchecked(x0, controller.control_unchecked(0.0, x0))
    scale = atol + rtol * np.abs(x0)
    d0, d1 = np.sqrt(np.mean((x0 / scale) ** 2)), np.sqrt(np.mean((f0 / scale) ** 2))
    h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
    h0 = float(min(h0, max_step, t_end))
    x1 = x0 + h0 * f0
    f1 = model.dynamics_unchecked(x1, controller.control_unchecked(h0, x1))
    d2 = np.sqrt(np.mean(((f1 - f0) / scale) ** 2)) / h0
    h1 = max(1e-6, h0 * 1e-3) if max(d1, d2) <= 1e-15 else (0.01 / max(d1, d2)) ** (1 / 8)
    h = float(min(100 * h0, h1, max_step, t_end))
    cap = 200000
    T = np.empty(cap)
    X = np.empty((cap, x0.size))
    code, n_saved, n_steps, n_rhs, t_stop = kernel.simulate(
        x0, float(t_end), float(rtol), float(atol), float(min(max_step, 1e300)), h, ctx, T, X, cap,
        float(singular_margin))
    names = list(controller.monitor_names())
    if code in _C_STATUS:
        status = _C_STATUS[code]
        message = (f"completed the run to t = {t_end:g} s" if code == 0 else
                   f"the solver's step collapsed at t = {t_stop:.6f} s" if code == 90 else
                   "the output buffer of the compiled integrator is full")
    elif 1 <= code < 50 or 50 <= code < 90:
        layer = code - 1 if code < 50 else code - 50
        status = Status.SINGULAR_BETA1 if layer == 0 else Status.SINGULAR_DECOUPLING
        message = (f"{names[layer]} vanished, changed sign or fell below singular_margin at "
                   f"t = {t_stop:.6f} s (located to one solver step)")
    else:
        status = Status.NONFINITE_CONTROL
        message = f"the control became non-finite at t = {t_stop:.6f} s"
    message = f"{status.value}: {message}" if code else message
    ts, Xs = T[:n_saved].copy(), X[:n_saved].copy()
    if code == 90:  # name the condition the step collapsed at, as the Python path does
        mon = lambda t, x: np.array(controller.monitors(t, x, controller._evaluate_fast(t, x)))
        stop = _diagnose_failure(_SolverState(t_stop, Xs[-1]), "step size collapsed",
                                 mon(t_stop, Xs[-1]), mon(0.0, x0), names, False)
        status, message = stop.status, f"{stop.status.value}: {stop.message}"
    settings = {"method": "DOP853", "rtol": rtol, "atol": atol,
                "max_step": None if np.isinf(max_step) else float(max_step), "dt": None,
                "norm_tol": norm_tol, "singular_margin": singular_margin, "t_end": t_end,
                "integrator": "compiled", "controller_backend": "compiled"}
    return _result(model, controller, ts, Xs, status, message, t_stop, Xs[-1].copy(), settings,
                   n_steps, n_rhs, throw)


@dataclass(frozen=True)
class _SolverState:
    t: float
    y: np.ndarray


class _Stop(Exception):
    def __init__(self, status, t, x, message):
        super().__init__(message)
        self.status, self.t, self.x, self.message = status, float(t), x, message


def _diagnose_failure(solver, step_message, g_end, g_start, monitor_names, has_tension):
    """A solver whose step collapsed next to a singular condition names that condition: the
    monitor that shrank most, if it fell below 1e-6 of its initial magnitude (an asymptotic
    approach, such as R(3,3) -> 0 where the yaw output's derivatives blow up, shows no sign
    change for the event search to find)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.abs(g_end) / np.abs(g_start)
    k = int(np.nanargmin(ratio)) if np.any(np.isfinite(ratio)) else -1
    if k >= 0 and ratio[k] < 1e-6:
        st, what = _event_status(k, monitor_names, has_tension)
        return _Stop(st, solver.t, solver.y,
                     f"{what} approached zero ({g_end[k]:.3e}) at t = {solver.t:.6f} s, where the "
                     f"solver's step collapsed ({step_message})")
    return _Stop(Status.SOLVER_FAILURE, solver.t, solver.y,
                 f"the solver failed at t = {solver.t:.6f} s: {step_message}")


_MONITOR_TEXT = {
    "beta1": (Status.SINGULAR_BETA1, "beta1 (p3 = 0 or (p, R e3) = 0: the load level with the "
                                     "drone or in its rotor plane)"),
    "det_beta2": (Status.SINGULAR_DECOUPLING, "det beta2"),
    "R33": (Status.SINGULAR_DECOUPLING, "R(3,3) (the thrust lies in the horizontal plane)"),
    "N1": (Status.SINGULAR_DECOUPLING, "N1 = x_Lz'' + g (the load in free fall; the cable goes slack)"),
}


def _event_status(k, monitor_names, has_tension):
    if k < len(monitor_names):
        name = monitor_names[k]
        default = (Status.SINGULAR_BETA1 if k == 0 else Status.SINGULAR_DECOUPLING, name)
        return _MONITOR_TEXT.get(name, default)
    return Status.SLACK_CABLE, "the cable tension"


def _sample(ts, seg_t, seg_sol, x0):
    X = np.empty((len(ts), x0.size))
    if not seg_sol:
        X[:] = x0
        return X
    edges = np.asarray(seg_t)
    idx = np.clip(np.searchsorted(edges, ts, side="right") - 1, 0, len(seg_sol) - 1)
    for i in np.unique(idx):
        sel = idx == i
        X[sel] = np.asarray(seg_sol[i](ts[sel])).T
    X[ts == 0.0] = x0
    return X


def _progress_bar(enabled, total):
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return None
    import sys

    return tqdm(total=total, unit="s (sim)", disable=not sys.stderr.isatty(), leave=False)
