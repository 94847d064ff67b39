"""The robust hierarchical law: integral action and disturbance estimation on the four linear
chains, for a loop that holds its input at ``rate`` Hz (:func:`robust_controller`).

The paper's law makes the closed loop four Brunovsky chains, h_i^(r_i) = v_i (r = 2, 6, 6, 2
for h1 = z_L - z_d, h2 = x_L - x_d, h3 = y_L - y_d, h4 = psi - psi_d). On each chain this law
adds

* **integral action**: the chain is augmented with z_i, z_i' = h_i, and closed with a row K_i
  of r_i + 1 gains, v_i = K_i (z_i, xi_i) - d_i^ (:func:`integral_gains`: the poles of the base
  chain and one more);
* **a disturbance estimate** d_i^: the lumped mismatch entering at the chain's input (model
  error, external forces, parameter errors and the hold, all seen through the linearization),
  cancelled by the -d_i^ above.

How the law is realized (no new generated code): the compiled kernel of the paper's law takes
the reference jet as an argument, and a shift of a chain's top reference derivative,
y_d^(r) -> y_d^(r) + w, adds w to that chain's virtual input exactly (b of eq. 14 holds
-y_d^(r), and nothing else of the law reads it). Layer 2 reads z_d'' ... z_d^(6) only through
the thrust f = (v1 + z_d'' - L_f^2 z_L) / beta1 and its derivatives, so the jet of the new v1
(eq. 13 of the augmented chain, below) enters the same way: z_d^(2+k) -> z_d^(2+k) + delta_k,
delta_k = v1^(k) - F1 (A1 + B1 F1)^k xi1. ``tests/test_robust.py`` checks both facts against
the generated Python with the virtual inputs replaced.

Two realizations:

* :meth:`RobustController.continuous` — the continuous-time dynamic law: controller state
  s = (z, w^, d^) per chain, an extended-state observer on the chain's top entry w = h^(r-1)
  (w^' = v + d^ + l1 (w - w^), d^' = l2 (w - w^)). With no mismatch, w^ = w and d^ = 0 for all
  t, and the closed loop *is* the augmented linear system (tested to 1e-9).
* :meth:`RobustController.control_unchecked` — the sampled-data law a loop calls at its control
  instants, in increasing time (the stateful Controller contract: :meth:`reset` before a run).
  The integral by the trapezoid rule over each period; the estimate from the model's
  prediction: at each instant the law predicts the next measured state with the nominal model
  and the input it applies, held (RK4, the loop's own hold); at the next instant the
  difference of the top chain entries, measured minus predicted, over the period, is a
  measurement of d (exactly zero when plant and model agree), filtered by
  d^ <- d^ + alpha (m / T - d^), alpha = 1 - exp(-omega_o T). The held input is the Simpson
  average of the law along the predicted closed loop (as :class:`SampledDataController`) when
  ``average=True``.

State x in R^19 = [q (4, scalar first), Omega_B (3, body), x_L (3), v_L (3), p (3, unit),
omega (3, (p, omega) = 0)]; input u = [f, M1, M2, M3] (N, N m).
"""

from __future__ import annotations

import collections
import functools
import math
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from hierlin.codegen.build import KernelBuildError
from hierlin.codegen.flight_context import bind_hold
from hierlin.codegen.robust_kernel import build_robust_step
from hierlin.codegen.robust_state import SNAPSHOT_VECTORS, field as state_field, ring_lengths
from hierlin.control.hierarchical import HierarchicalController
from hierlin.control.kernel import FastDiagnostics
from hierlin.codegen.abi import FLIGHT_MONITORS_HIERARCHICAL
from hierlin.control.protocols import FlightKernel, Sampling
from hierlin.engine.gains import Poles, closed_loop_matrix
from hierlin.engine.hold import hold_interval, simpson_weights
from hierlin._util import positive_number
from hierlin.quadload.actuation import ActuatorLimits
from hierlin.errors import InvalidInputError, SingularStateError
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.state import CABLE, OMEGA, OMEGA_B, QUAT, V_L, X_L, validate_state, yaw_of_quat
from hierlin.references.base import reference_jet

__all__ = ["RobustDesign", "RobustPlan", "RobustController", "augmented_matrix", "integral_gains", "robust_controller"]

#: The chains' relative degrees: h1 (z), h2 (x), h3 (y), h4 (psi).
_DEGREE = (2, 6, 6, 2)
_OFFSET = (0, 2, 8, 14)  # where each chain starts in the kernel's xi (16,)
_XI1 = slice(_OFFSET[0], _OFFSET[0] + _DEGREE[0])  # layer 1's chain (z) in xi
#: The continuous law's controller state s = [z (4), w^ (4), d^ (4)], one entry a chain each.
_S_Z, _S_W_HAT, _S_DHAT = slice(0, 4), slice(4, 8), slice(8, 12)
_TWO_PI = 2.0 * math.pi
#: The longest estimate window (periods) whose predictions hold the estimates
#: (:meth:`RobustController._offset`); a longer one predicts with the plain held input, as the
#: law did before: held over 3 periods, the offsets made the estimate at 120 rad/s diverge near
#: the T = 7 saddle's half periods (window 3: fine at 90 rad/s, 4 of 4 noisy flights lost at 120;
#: window 4 at 120 too), while window 2 flies at 200 rad/s.
_OFFSET_WINDOW = 2

#: The default gains: the paper's chain poles (LQR, Q = I) times 1.5 for h1, h4 (vertical, yaw)
#: and 3 for h2, h3 (horizontal): the best candidate of ``hierlin tune saddle --x0 paper`` with
#: f <= 8 N, |M| <= (0.1, 0.1, 0.05) N m, tilt <= 45 deg (docs/robust.md).
DEFAULT_POLE_SCALE = (1.5, 3.0, 3.0, 1.5)

#: The default bandwidths (rad/s) of the filter on the corrections' rates and of the measurement
#: filter (:func:`robust_controller`'s ``correction_bandwidth`` and ``measurement_filter``).
DEFAULT_CORRECTION_BANDWIDTH = 20.0
DEFAULT_MEASUREMENT_FILTER = 5.0

#: The default integral pole: this many times the slowest pole's real part (a slow integrator
#: leaves a load-mass error in the loop for seconds: at 3 the T = 7 saddle tracks a 50 %
#: heavier load to 7.6 cm, at 1 to 13 cm; docs/robust.md).
INTEGRAL_POLE_FACTOR = 2.0


def integral_gains(F, pole: float | None = None) -> np.ndarray:
    """The gains [k_z, k_0, ..., k_{r-1}] of a chain augmented with the integral of its output,
    z' = h: the closed loop of (z, h, ..., h^(r-1)) has the poles of A + B F and one more.

    Parameters
    ----------
    F : array_like, shape (r,)
        A stabilizing gain row of the chain h^(r) = v (v = F xi).
    pole : float, optional
        The added pole (negative, 1/s); default: :data:`INTEGRAL_POLE_FACTOR` times the real
        part of the slowest pole of A + B F.

    Returns
    -------
    numpy.ndarray, shape (r + 1,)
        v = K (z, xi).

    Examples
    --------
    >>> integral_gains([-1.0, -2.0], pole=-1.0)  # (s + 1)^3
    array([-1., -3., -3.])
    """
    F = np.asarray(F, dtype=float)
    if F.ndim != 1 or F.size < 1 or not np.all(np.isfinite(F)):
        raise InvalidInputError(f"F must be a finite gain row; got {F!r}")
    poles = np.linalg.eigvals(closed_loop_matrix(F))
    if np.any(poles.real >= 0):
        raise InvalidInputError(f"F = {F.tolist()} does not stabilize the chain (poles {np.round(poles, 4).tolist()})")
    if pole is None:
        pole = INTEGRAL_POLE_FACTOR * float(np.max(poles.real))
    if not (isinstance(pole, (int, float)) and math.isfinite(pole) and pole < 0):
        raise InvalidInputError(f"pole must be a negative number (1/s); got {pole!r}")
    coeffs = np.real(np.poly(np.concatenate([poles, [pole]])))  # s^(r+1) + a_r s^r + ... + a_0
    return -coeffs[:0:-1]


def augmented_matrix(K) -> np.ndarray:
    """The closed-loop matrix of (z, xi) under v = K (z, xi): z' = xi_0, xi' = A xi + B v."""
    n = len(K)
    M = np.zeros((n, n))
    M[np.arange(n - 1), np.arange(1, n)] = 1.0
    M[-1] = K
    return M


@dataclass(frozen=True)
class RobustPlan:
    """Every constant the robust law's step reads beyond its design (:class:`RobustDesign`) and
    the base law's kernel, frozen and public: what the Python step and the C export
    (:mod:`hierlin.codegen.robust_c`) are built from. Arrays are read-only.

    Attributes
    ----------
    P1 : numpy.ndarray, (n_jet, 3)
        Eq. (13) of layer 1 for the kernel's chain: v1^(k) = P1[k] @ xi1.
    G1 : numpy.ndarray, (n_jet, 3)
        The same with the integral: v1^(k) = G1[k] @ (z1, xi1).
    kz : numpy.ndarray, (4,)
        The integral gain of each output.
    dK, Kc, Fc : numpy.ndarray, (4, 16)
        Per chain (at its offset in the 16 chain entries): K_xi - F, K_xi and F.
    window : numpy.ndarray, (4,)
        The integrals' windows, m (or rad).
    alpha : float
        1 - exp(-observer_bandwidth T) (0: no estimate).
    kappa : float
        1 - exp(-measurement_filter T) (0: no filter).
    max_substep : float
        The prediction's RK4 step, s.
    needs_xi : bool
        Layer 2's integrals shift the chain (K_xi differs from F there).
    use_offsets : bool
        The predictions hold the estimates (a short observer window).
    simpson : numpy.ndarray, (substeps + 1,)
        Simpson's weights of the period's average.
    """

    P1: np.ndarray
    G1: np.ndarray
    kz: np.ndarray
    dK: np.ndarray
    Kc: np.ndarray
    Fc: np.ndarray
    window: np.ndarray
    alpha: float
    kappa: float
    max_substep: float
    needs_xi: bool
    use_offsets: bool
    simpson: np.ndarray

    def __post_init__(self):
        for name in ("P1", "G1", "kz", "dK", "Kc", "Fc", "window", "simpson"):
            a = np.array(getattr(self, name), dtype=float)
            a.setflags(write=False)
            object.__setattr__(self, name, a)


@dataclass(frozen=True)
class RobustDesign:
    """The robust law's design, per chain (h1, h2, h3, h4).

    Attributes
    ----------
    base : tuple of numpy.ndarray
        The chains' own rows F_i, shape (r_i,): v_i = F_i xi_i away from the reference (and
        always without integral action).
    gains : tuple of numpy.ndarray
        The augmented rows K_i, shape (r_i + 1,): v_i = K_i (z_i, xi_i) while the chain
        integrates (:func:`integral_gains`).
    integral : bool
        Integral action on.
    integral_window : tuple of 4 floats
        A chain starts integrating (z_i = 0, the rows K_i) when |h_i| comes within this, and
        stops (z_i dropped, the rows F_i) when it leaves twice this (m, m, m, rad).
    observer_bandwidth : float or None
        omega_o in rad/s of the disturbance estimate (None: no estimate).
    correct : bool
        The estimate corrects every entry of the chains, not only the input (module docstring).
    measurement_filter : float or None
        rad/s of the law's filter on the measured x_L, q, p (:func:`robust_controller`); None:
        the raw measurement.
    delay_periods : int
        The loop's measurement delay in control periods: the law predicts the delayed
        measurement on to the instant it acts at, and the estimate compares measurements with
        predictions of their own instants.
    correction_bandwidth : float
        rad/s of the first-order filter on the rate of change c_j' of each correction that the
        level above it takes (c_{j+1} = delta_j + c_j'): a step in a defect (a gust) is not
        differentiated r times (docs/robust.md).
    rate : float
        The control rate in Hz the sampled-data law is built for.
    average : bool
        The held input is the Simpson average of the law over the predicted period.
    """

    base: tuple
    gains: tuple
    integral: bool
    integral_window: tuple
    observer_bandwidth: float | None
    correct: bool
    rate: float
    average: bool
    correction_bandwidth: float = DEFAULT_CORRECTION_BANDWIDTH
    measurement_filter: float | None = DEFAULT_MEASUREMENT_FILTER
    delay_periods: int = 0

    @property
    def poles(self) -> tuple:
        """The closed-loop poles of each chain while it integrates (1/s)."""
        return tuple(np.sort_complex(np.linalg.eigvals(augmented_matrix(K) if self.integral else closed_loop_matrix(F)))
                     for K, F in zip(self.gains, self.base))


class RobustController:
    """The hierarchical law with integral action and disturbance estimation (module docstring),
    a stateful sampled-data controller: a loop calls :meth:`reset` before a run and then
    :meth:`control_unchecked` (or the validated ``__call__``) once per control instant, in
    increasing time, at ``design.rate`` Hz. Build it with :func:`robust_controller`.

    Parameters
    ----------
    controller : HierarchicalController
        Whose compiled kernel evaluates the law; its gains must be ``design.base``.
    design : RobustDesign
        Gains, integral action, window, estimate, rate.
    limits : ActuatorLimits, optional
        The loop's limits: the prediction applies them to the input it holds.
    max_substep : float
        The RK4 step of the loop's hold in s (its ``max_substep``; default 1e-3): the prediction
        takes the same substeps, so without mismatch it is the loop's own hold.
    substeps : int
        Points of the Simpson average over a period (even, default 4).
    passes : int
        How often the average is predicted and averaged again (default 2).
    observer_window : int
        The estimate compares the state now with its prediction from the state measured this
        many periods ago (default 1; none is made before the window is full): a longer
        horizon divides the measurement noise by a higher power of it.
    backend : {"python", "auto", "compiled"}
        "python" (default): the step in Python; "auto": the law's exported C where it can be
        had (else Python, with a ``RuntimeWarning`` where the build fails); "compiled": the C
        or an error (:func:`robust_controller` passes its own, default "auto").

    Attributes
    ----------
    rate : float
        The control rate in Hz.
    state : dict
        The controller's state (integrals, modes, estimates).
    plan : RobustPlan
        Every constant the step reads (frozen, public; the C export's source).
    """

    def __init__(self, controller: HierarchicalController, design: RobustDesign, *, limits=None,
                 max_substep: float = 1e-3, substeps: int = 4, passes: int = 2, observer_window: int = 1,
                 backend: str = "python"):
        self.controller = controller
        self.model = controller.model
        self.reference = controller.reference
        self.design = design
        self.rate = float(design.rate)
        self.limits = limits
        self.period = 1.0 / self.rate
        self.substeps = int(substeps)
        self.passes = int(passes)
        self.observer_window = int(observer_window)
        self._use_offsets = self.observer_window <= _OFFSET_WINDOW   # the predictions hold the estimates
        handle = controller.kernel_handle()
        if handle is None:
            raise InvalidInputError("the robust law evaluates the compiled kernel; the controller has the Python "
                                    "backend (install a C compiler, or build it with backend='auto')")
        self._module, self._ctx = handle
        # the gain rows F are the ctx's last 16 entries (hierlin.codegen.abi.pack_ctx's layout)
        self._f_at, self._ctxs = self._ctx.size - 16, {}
        if not np.array_equal(self._ctx[self._f_at:], np.concatenate(controller.gains)):
            raise KernelBuildError("the kernel's ctx does not end with the law's gain rows (hierlin.codegen.abi "
                                   "changed its layout?)")
        self._ref_order = controller.reference_order
        F, K = design.base, design.gains
        for i, Fi in enumerate(controller.gains):
            if not np.array_equal(Fi, F[i]):
                raise InvalidInputError(f"design.base[{i}] must be the controller's gain row F{i + 1}")
        # eq. (13) of layer 1, integrating (G1: v1^(k) = G1[k] (z1, xi1)) and not (P1 xi1, the kernel's)
        P1 = controller.v_jet[0]
        n_jet = P1.shape[0]
        M1, rows, Pk = augmented_matrix(K[0]), [], np.eye(3)
        for _ in range(n_jet):
            rows.append(K[0] @ Pk)
            Pk = M1 @ Pk
        # layer 2: the shift of v_i over the kernel's F_i xi_i, integrating: k_z z + (K_xi - F) xi + K_xi c
        dK = np.zeros((4, 16))   # (K_xi - F) per chain
        Kc = np.zeros((4, 16))   # K_xi per chain (integrating)
        Fc = np.zeros((4, 16))   # F per chain (not integrating)
        for i, (o, r) in enumerate(zip(_OFFSET, _DEGREE)):
            dK[i, o:o + r] = K[i][1:] - F[i]
            Kc[i, o:o + r] = K[i][1:]
            Fc[i, o:o + r] = F[i]
        omega, wf = design.observer_bandwidth, design.measurement_filter
        self.plan = plan = RobustPlan(
            P1=P1, G1=np.array(rows), kz=np.array([k[0] for k in K]), dK=dK, Kc=Kc, Fc=Fc,
            window=design.integral_window, alpha=0.0 if omega is None else 1.0 - math.exp(-omega * self.period),
            kappa=0.0 if wf is None else 1.0 - math.exp(-wf * self.period), max_substep=float(max_substep),
            needs_xi=design.integral and bool(np.any(dK[1:])), use_offsets=self._use_offsets,
            simpson=simpson_weights(self.substeps))
        self._P1, self._G1, self._kz, self._dK, self._Kc, self._Fc = plan.P1, plan.G1, plan.kz, plan.dK, plan.Kc, plan.Fc
        self._needs_xi, self._window, self._w = plan.needs_xi, plan.window, plan.simpson
        self._alpha, self._kappa, self._max_substep = plan.alpha, plan.kappa, plan.max_substep
        self._zero4, self._zero16 = np.zeros(4), np.zeros(16)
        self._xi_top = np.cumsum(_DEGREE) - 1  # index of h_i^(r_i - 1) in the kernel's xi
        # the model's C hold (a QuadLoad's; a subclass or a user's model holds in Python)
        self._hold = bind_hold(self.model.params, None, math.inf) if type(self.model) is QuadLoad else None
        self._backend = None   # the compiled step (:meth:`_attach_step`), which then owns the state
        self.reset()
        if backend != "python":
            self._attach_step(backend)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the run: integrals, modes, estimates and the prediction (called by every loop
        before a run)."""
        self._z = np.zeros(4)
        self._on = np.zeros(4, dtype=bool)
        self._dhat = np.zeros(4)
        self._c = np.zeros(16)
        self._dc = np.zeros(16)
        self._n_updates = 0
        self._h_prev = None
        self._t_prev = None
        W, H = ring_lengths(self.observer_window, self.design.delay_periods)
        self._meas = collections.deque(maxlen=W)   # (tau, filtered y, c then)
        self._inputs = collections.deque(maxlen=H)
        self._t0, self._n = None, 0
        self._x_used = None
        self._gaps = 0
        if self._backend is not None:
            self._backend.reset()

    @property
    def state(self) -> dict:
        """The controller's state now: ``z`` (integrals, (4,)), ``integrating`` (4 bools),
        ``d_hat`` (input estimates, (4,)), ``c_hat`` (entry corrections, (16,), the kernel's xi
        layout), ``t`` (the last control instant, or None), ``x_filtered`` (the measurement the law
        used at t, through ``measurement_filter``: the state at t - delay for a law built for a
        delay, which it predicts on to t; (19,), or None)."""
        st = self._full_state()
        return {"z": st["z"], "integrating": st["on"], "d_hat": st["dhat"], "c_hat": st["c"], "t": st["t_prev"],
                "x_filtered": st["x_used"]}

    @property
    def sampling(self) -> Sampling:
        """Its sampling (:class:`~hierlin.control.protocols.Sampling`): the rate, the delay and
        the limits it is built for and predicts with; stateful."""
        return Sampling(rate=self.rate, delay_periods=self.design.delay_periods, limits=self.limits, stateful=True,
                        predicts=True, rebuild="robust_controller(model, reference, rate=")

    @property
    def nthreads(self):
        """The OpenMP threads of the paper law's kernel (the batched flights' default)."""
        return self.controller.nthreads

    def kernel_handle(self):
        """(the law's own extension, its ctx) for the compiled flight, which steps the law's C
        at each control instant (:meth:`CompiledRobustStep.flight_handle`), or None on the
        Python backend."""
        return None if self._backend is None else self._backend.flight_handle()

    def flight_kernel(self) -> FlightKernel | None:
        """Its :class:`~hierlin.control.protocols.FlightKernel`: the compiled flight steps this
        law's C (a single flight the law's own state, from a reset, as the Python loop does;
        each flight of a batch a state of its own) and computes the paper law's monitors from it
        (the law's :meth:`evaluate_fast`). None on the Python backend, or for a subclass that replaces
        :meth:`control_unchecked` (the C is then not what it computes)."""
        if self._backend is None or type(self).control_unchecked is not RobustController.control_unchecked:
            return None
        same = type(self).monitor_specs is RobustController.monitor_specs and \
            type(self.controller) is HierarchicalController
        return FlightKernel(self, 0, FLIGHT_MONITORS_HIERARCHICAL if same else None, model_params=self.model.params)

    @property
    def backend(self) -> str:
        """"compiled": the law's step is its exported C (:mod:`hierlin.codegen.robust_kernel`),
        or "python": :meth:`control_unchecked`'s Python (both evaluate the compiled kernel)."""
        return "python" if self._backend is None else self._backend.backend

    def _attach_step(self, backend: str) -> None:
        """Step with the law's exported C (``backend`` "auto": where it can be had, else in
        Python, with a ``RuntimeWarning`` where the build fails; "compiled": or raise)."""
        try:
            self._backend = build_robust_step(self)
        except InvalidInputError:  # no C form (the model is not a QuadLoad, the reference has none)
            if backend == "compiled":
                raise
        except KernelBuildError as exc:
            if backend == "compiled":
                raise
            warnings.warn(f"hierlin: the robust law's compiled step is unavailable ({exc}); it steps in Python",
                          RuntimeWarning, stacklevel=4)

    def snapshot(self) -> dict:
        """Everything the law remembers, as plain data (new arrays): :meth:`restore` puts it
        back. A loop that must leave the law's state as it found it (``simulate_batch``, whose
        flights that stop early are flown again by the Python loop with the law itself) takes one
        before and restores it after."""
        return self._full_state()

    def restore(self, snapshot: dict) -> None:
        """Put back a :meth:`snapshot` of this law (the same options: the same rings). A
        snapshot of another shape (a law with a longer window or delay, a field of the wrong
        size or type, a missing key, ``law.state`` instead of a snapshot) is refused with an
        :class:`~hierlin.errors.InvalidInputError` naming the field, and the law is left as it was."""
        snapshot = self._checked_snapshot(snapshot)
        if self._backend is None:
            self._set_full_state(snapshot)
        else:
            self._backend.write(snapshot)

    def _checked_snapshot(self, st) -> dict:
        """A :meth:`snapshot`'s data validated against this law's rings (new arrays)."""
        keys = ("z", "on", "dhat", "c", "dc", "n_updates", "h_prev", "t_prev", "t0", "n", "gaps", "x_used",
                "meas", "inputs")
        if not isinstance(st, dict) or set(st) != set(keys):
            got = sorted(st) if isinstance(st, dict) else type(st).__name__
            raise InvalidInputError(f"snapshot must be what law.snapshot() returned (a dict with the keys {list(keys)}); "
                                    f"got {got} (law.state is a summary, not a snapshot)")

        def vec(name, v, n, allow_none=False):
            if v is None and allow_none:
                return None
            a = np.array(v, dtype=float) if not isinstance(v, (str, bytes)) else None
            if a is None or a.shape != (n,) or not np.all(np.isfinite(a)):
                raise InvalidInputError(f"snapshot[{name!r}] must be {n} finite numbers; got {v!r}")
            return a

        def count(name, v):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise InvalidInputError(f"snapshot[{name!r}] must be a whole number >= 0; got {v!r}")
            return int(v)

        def instant(name, v, allow_none=False):
            if v is None and allow_none:
                return None
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise InvalidInputError(f"snapshot[{name!r}] must be a finite time in s; got {v!r}")
            return float(v)

        started = st["t_prev"] is not None
        W, H = ring_lengths(self.observer_window, self.design.delay_periods)
        # every size from the state's schema (hierlin.codegen.robust_state), its one owner
        size = lambda name: state_field(name).size(W, H)  # noqa: E731
        out = {key: vec(key, st[key], size(name), allow_none=key in ("h_prev", "x_used") and not started)
               for key, name in SNAPSHOT_VECTORS.items() if key != "on"}
        on = np.asarray(st["on"])
        if on.shape != (size("integrating"),) or not np.isin(on, (0, 1)).all():
            raise InvalidInputError(f"snapshot['on'] must be {size('integrating')} booleans; got {st['on']!r}")
        out.update(on=on.astype(bool), n_updates=count("n_updates", st["n_updates"]), n=count("n", st["n"]),
                   gaps=count("gaps", st["gaps"]), t_prev=instant("t_prev", st["t_prev"], allow_none=True),
                   t0=instant("t0", st["t0"], allow_none=not started))
        row = lambda name: state_field(name).dims(W, H)[-1]  # noqa: E731
        for name, room, sizes in (("meas", W, (row("meas_y"), row("meas_c"))),
                                  ("inputs", H, (row("input_u"), row("input_dhat")))):
            ring = st[name]
            if not isinstance(ring, (list, tuple)) or len(ring) > room:
                raise InvalidInputError(
                    f"snapshot[{name!r}] must be a list of at most {room} entries for this law (observer_window "
                    f"{W}, delay {self.design.delay_periods} periods); got "
                    f"{len(ring) if isinstance(ring, (list, tuple)) else type(ring).__name__}: a snapshot of a law "
                    "with other options")
            entries = []
            for j, e in enumerate(ring):
                if not isinstance(e, (list, tuple)) or len(e) != 3:
                    raise InvalidInputError(f"snapshot[{name!r}][{j}] must be (t, array, array); got {e!r}")
                entries.append((instant(f"{name}[{j}] t", e[0]), vec(f"{name}[{j}][1]", e[1], sizes[0]),
                                vec(f"{name}[{j}][2]", e[2], sizes[1])))
            out[name] = entries
        return out

    def _full_state(self) -> dict:
        """Everything the law remembers, as plain data (new arrays; the keys of
        :meth:`CompiledRobustStep.read <hierlin.codegen.robust_kernel.CompiledRobustStep.read>`),
        from the compiled step where it owns the state."""
        return self._python_state() if self._backend is None else self._backend.read()

    def _python_state(self) -> dict:
        """The Python step's state as :meth:`_full_state`'s data."""
        cp = lambda a: None if a is None else np.array(a, dtype=float)
        return {"z": self._z.copy(), "on": self._on.copy(), "dhat": self._dhat.copy(), "c": self._c.copy(),
                "dc": self._dc.copy(), "n_updates": self._n_updates, "h_prev": cp(self._h_prev),
                "t_prev": self._t_prev, "t0": self._t0, "n": self._n, "gaps": self._gaps, "x_used": cp(self._x_used),
                "meas": [(tau, y.copy(), c.copy()) for tau, y, c in self._meas],
                "inputs": [(ti, np.array(u, dtype=float), np.array(d, dtype=float)) for ti, u, d in self._inputs]}

    def _set_full_state(self, st: dict) -> None:
        """The Python step's state from :meth:`_full_state`'s data."""
        self._z, self._on, self._dhat = st["z"].copy(), st["on"].astype(bool), st["dhat"].copy()
        self._c, self._dc, self._n_updates = st["c"].copy(), st["dc"].copy(), st["n_updates"]
        self._h_prev, self._t_prev, self._t0 = st["h_prev"], st["t_prev"], st["t0"]
        self._n, self._gaps, self._x_used = st["n"], st["gaps"], st["x_used"]
        self._meas.clear()
        self._meas.extend(st["meas"])
        self._inputs.clear()
        self._inputs.extend(st["inputs"])

    # ------------------------------------------------------------------ the law
    def _outputs(self, R, x):
        """h (4,) from the state and the reference jet (yaw wrapped into (-pi, pi])."""
        e = yaw_of_quat(x[QUAT], atan2=math.atan2) - R[0, 3]
        e -= _TWO_PI * math.floor(e / _TWO_PI + 0.5)
        return np.array([x[9] - R[0, 2], x[7] - R[0, 0], x[8] - R[0, 1], e])

    def _layer1(self, R, X, z, on, c):
        """The jets R (N, K+1, 4) of states X (N, 19) with layer 1's shifts (a new array):
        z_d^(2+k) += v1^(k) - P1[k] xi1, v1^(k) the jet of the new v1 + d1^ (the z acceleration
        the chain is expected to have: layer 2 reads it; the thrust cancels d1^ after the
        kernel)."""
        Rs = np.array(R, dtype=float)
        xi1 = np.stack([X[:, 9] - R[:, 0, 2], X[:, 12] - R[:, 1, 2]], axis=1)
        xt = xi1 + c[_XI1]
        if on[0]:
            jet = z[0] * self._G1[:, 0] + xt @ self._G1[:, 1:].T
        else:
            jet = xt @ self._P1.T
        Rs[:, 2:2 + jet.shape[1], 2] += jet - xi1 @ self._P1.T
        return Rs

    def _layer2_shift(self, Rs, z, on, dhat, c):
        """Add layer 2's shifts to the jets Rs (N, K+1, 4), in place: v_i = [k_z z + K_xi
        (xi + c)] or F (xi + c), minus d_i^, over the kernel's own v_i, on the top reference
        derivative — the parts that do not depend on xi (K_xi xi of an integrating chain is the
        kernel's v_i with its gains, :meth:`_gains`)."""
        w = np.where(on, self._kz * z + self._Kc @ c, self._Fc @ c) - dhat
        Rs[:, 6, 0] += w[1]
        Rs[:, 6, 1] += w[2]
        Rs[:, 2, 3] += w[3]
        return Rs

    def _gains(self, on):
        """The kernel's ctx with layer 2's integrating chains' gain rows K_xi in place of F
        (F + (K_xi - F)), so that its v = F xi is the integral law's K_xi xi; the base ctx
        where no chain integrates or the gains agree (one ctx per set of integrating chains)."""
        if not (self._needs_xi and np.any(on[1:])):
            return self._ctx
        key = tuple(bool(b) for b in on[1:])
        ctx = self._ctxs.get(key)
        if ctx is None:
            ctx = self._ctx.copy()
            F = ctx[self._f_at:self._f_at + 16]
            for i in range(1, 4):
                if key[i - 1]:
                    F += self._dK[i]
            self._ctxs[key] = ctx
        return ctx

    def _evaluate(self, ts, X, R, z, on, dhat, c, want_xi=False, want_dets=False):
        """u (N, 4) [and xi] [and the determinants] of the law at states X (N, 19) with
        reference jets R (N, K+1, 4) (the returns of :meth:`_kernel`)."""
        refs = self._layer2_shift(self._layer1(R, X, z, on, c), z, on, dhat, c)
        return self._kernel(ts, X, refs, want_xi=want_xi, dhat1=dhat[0], want_dets=want_dets, ctx=self._gains(on))

    def _kernel(self, t, X, refs, want_xi=False, dhat1=0.0, want_dets=False, ctx=None):
        """u (N, 4) [and xi (N, 16)] [and the determinants (N, 2)] from the compiled kernel for
        states X with their jets; ``dhat1``: the layer-1 estimate, cancelled in the thrust after
        the kernel (f -= d1^ / beta1); ``ctx``: the kernel's ctx (default: the base law's)."""
        N = X.shape[0]
        U = np.empty((N, 4))
        D = np.empty((N, 2))
        XI = np.empty((N, 16)) if want_xi else None
        rc, row = self._module.control_batch(np.ascontiguousarray(np.broadcast_to(np.asarray(t, dtype=float), (N,))),
                                             np.ascontiguousarray(X), U, D, self._ctx if ctx is None else ctx, 0, 1,
                                             np.ascontiguousarray(refs), XI)
        if rc != 0:
            tt = float(np.ravel(t)[min(row, np.size(t) - 1)])
            # the paper's law explains the refusal (the condition met) at that state
            try:
                self.controller.diagnostics(tt, X[row])
            except SingularStateError:
                raise
            except Exception:  # noqa: BLE001 - the explanation must not mask the refusal
                pass
            raise SingularStateError(f"the robust law is singular at t = {tt:.6g} (kernel status {rc})",
                                     which="kernel", value=float(rc), t=tt, state=X[row].copy())
        if dhat1:
            U[:, 0] -= dhat1 / D[:, 0]
        if want_dets:
            return U, XI, D
        return (U, XI) if want_xi else U

    def _held(self, u):
        return self.limits.apply(u) if self.limits is not None else u

    def _average(self, t, x, R0):
        """(u, offset): the Simpson average of the law over the next period along the model's
        prediction with the input held (the controller's state held), and the offset of the
        input the prediction holds (:meth:`_offset`). The law at the start, the prediction with
        it held (RK4 substeps, in C where available), the law at the prediction's substep points
        past the start in one batched evaluation, their average with the law at the start; the
        average is predicted and averaged again (``passes`` times in all)."""
        st = (self._z, self._on, self._dhat, self._c)
        U, _, D = self._evaluate(t, x[None], R0[None], *st, want_dets=True)
        u = u0 = U[0]   # the law at the prediction's first point too
        off = self._offset(t, x, R0, u, D[0, 0]) if self._use_offsets else np.zeros(4)
        if not self.design.average:
            return u, off
        n, h = self.substeps, self.period / self.substeps
        ts = t + h * np.arange(n + 1)
        R = reference_jet(self.reference, ts, self._ref_order)
        X = np.empty((n + 1, x.size))
        for _ in range(self.passes):
            X[0] = x
            ua = self._held(u) + off
            for j in range(n):
                X[j + 1], ok = self._advance(X[j], ua, ts[j], h)
                if not ok:
                    return u, off
            u = self._w @ np.concatenate([u0[None], self._evaluate(ts[1:], X[1:], R[1:], *st)])
        return u, off

    def _offset(self, t, x, R0, u, beta1):
        """What the model's predictions add to the input the loop holds (4,): the part of u that
        cancels the estimates d^, taken out again (the thrust d1^ / beta1 of layer 1, the
        moments beta2^-1 d^ of layer 2: u at (t, x) with the layer-2 estimates zero, minus u),
        so that the model predicts what the law expects of the plant (its chains with the
        estimated inputs cancelled) and not the model short of the estimates. The estimate then
        measures what is left beyond the estimates the inputs held, and adds them back
        (:meth:`_estimate`). Predicted without the thrust, the model fell short of the z
        acceleration the law expects by d1^, and its x, y chain entries, which the kernel
        computes for the law's z acceleration ((z_L'' + g) p_x / p_z), differed from the
        measured ones by that shortfall: the estimate took it for corrections of those chains.
        Without the moments, the predictions drifted by the estimate over each period (both
        measured on the mismatched saddle: docs/robust.md)."""
        off = np.zeros(4)
        if self._dhat[0]:
            off[0] = self._dhat[0] / beta1
        if np.any(self._dhat[1:]):
            d0 = np.array([self._dhat[0], 0.0, 0.0, 0.0])
            off[1:] = self._evaluate(t, x[None], R0[None], self._z, self._on, d0, self._c)[0][1:] - u[1:]
        return off

    def _advance(self, x, u, t, span):
        """The model over ``span`` with u held, by the loop's RK4 substeps."""
        n_sub = max(1, math.ceil(span / self._max_substep - 1e-9))
        if self._hold is not None:
            return self._hold(x, u, t, span, n_sub)
        model = self.model
        return hold_interval(lambda _t, y, v: model.dynamics_unchecked(y, v), x, u, t, span / n_sub, n_sub)

    def _update_modes(self, h):
        """Start integrating within the window (z = 0), stop beyond twice it (z dropped)."""
        a = np.abs(h)
        start = ~self._on & (a <= self._window)
        stop = self._on & (a > 2.0 * self._window)
        self._z = np.where(start | stop, 0.0, self._z)
        self._on = (self._on | start) & ~stop
        return ~(start | stop)

    def _update_estimates(self, m, H, c_then):
        """Filter the defects m (16,) over the horizon H into the estimates. Without corrections
        the top defect of each chain is its estimate d^. With them (``design.correct``), the
        defect of entry j is m_j = c_{j+1} - c_j' (c_j: the model's error in entry j, c_0 = 0
        since the output is measured), so c_{j+1} = m_j + c_j' level by level, c_j' by the change
        of its estimate over the horizon (from ``c_then``, the estimate at its start; none at the
        first update: no history yet), and d^ is the level above the top."""
        a = self._alpha
        b = 1.0 - math.exp(-self.design.correction_bandwidth * H)
        old_c, new_c = self._c, self._c.copy()
        top = m[self._xi_top].copy()
        if self.design.correct:
            for i, (o, r) in enumerate(zip(_OFFSET, _DEGREE)):
                for j in range(1, r + 1):
                    if j == 1 or self._n_updates == 0:
                        deriv = 0.0
                    else:  # c_j' through a first-order filter: a step defect is not differentiated r times
                        raw = (new_c[o + j - 1] - c_then[o + j - 1]) / H
                        self._dc[o + j - 1] += b * (raw - self._dc[o + j - 1])
                        deriv = self._dc[o + j - 1]
                    target = m[o + j - 1] + deriv
                    if j < r:
                        new_c[o + j] = old_c[o + j] + a * (target - old_c[o + j])
                    else:
                        top[i] = target
            self._c = new_c
        self._dhat = self._dhat + a * (top - self._dhat)
        self._n_updates += 1

    def _propagate(self, x, ta, tb):
        """The model from the state x at the instant ta to the instant tb >= ta through the
        inputs the law held at the instants in between (the loop's RK4): (x, ok), ok False where
        an input of the span is not in the history (after a reset or a gap)."""
        eps = 1e-9 * max(1.0, abs(tb))
        if tb - ta <= eps:
            return x, True
        steps = self._held_between(ta, tb)
        if not steps or abs(steps[0][0] - ta) > eps or len(steps) != round((tb - ta) / self.period):
            return x, False
        for ti, ui, _ in steps:
            x, ok = self._advance(x, ui, ti, self.period)
            if not ok:
                return x, False
        return x, True

    def _held_between(self, ta, tb):
        """The input history's entries (t, u, d^) of the instants in [ta, tb), oldest first."""
        eps = 1e-9 * max(1.0, abs(tb))
        return [e for e in self._inputs if ta - eps <= e[0] < tb - eps]

    def control_unchecked(self, t, x):
        """u at the control instant t from the measured state x (no validation); see
        :meth:`_step_python` (the compiled step, :attr:`backend` "compiled", does the same in C;
        where it refuses, the Python step takes over from its state and raises as it does)."""
        if self._backend is None:
            return self._step_python(t, x)
        t = float(t)
        u = self._backend.step(t, np.ascontiguousarray(x, dtype=float))
        if u is not None:
            return u
        # the C refused (a singular state, an instant out of order, a non-finite value) and left
        # its state as it was: the Python step goes on from it and says why in its own words
        self._set_full_state(self._backend.read())
        try:
            return self._step_python(t, x)
        finally:
            self._backend.write(self._python_state())

    def _step_python(self, t, x):
        """u at the control instant t from the measured state x (no validation): filter the
        measurement, update the estimates from it, predict it on through the measurement delay to
        t, update the modes and the integrals, evaluate. Instants must increase (by the period
        the law is built for); the measurement at the k-th instant of a run is the state at the
        (k - m)-th (the first while k < m), m = ``design.delay_periods``, as the sample-and-hold
        loop delays it."""
        t = float(t)
        if self._t_prev is not None and not t - self._t_prev > 0:
            raise InvalidInputError(f"the robust law is called at increasing control instants; got t = {t!r} "
                                    f"after t = {self._t_prev!r} (call reset() before a new run)")
        saved = self._python_state()
        try:
            return self._step(t, np.array(x, dtype=float))   # a copy: the law keeps the measurement
        except BaseException:
            self._set_full_state(saved)  # a refused instant (a singular state, an interrupt) leaves the law as it was
            raise

    def _step(self, t, y):
        """:meth:`control_unchecked` past its check of the instant (y: the law's own copy)."""
        dt = None if self._t_prev is None else t - self._t_prev
        if dt is None or abs(dt - self.period) > 1e-9 * max(1.0, abs(t)):
            if dt is not None:
                # not one period after the last instant (a loop that skipped instants, or a
                # fallback that flew in between): the predictions do not reach this instant, so
                # the filter, the estimate's window and the delay's history start again here
                # (the integral takes the gap whole)
                self._gaps += 1
            self._inputs.clear()
            self._meas.clear()
            self._t0, self._n = t, 0
        m = self.design.delay_periods
        tau = t - m * self.period if self._n >= m else self._t0   # when the measurement was taken
        yf, prior = self._filtered(tau, y)
        R = reference_jet(self.reference, t, self._ref_order)
        if self._alpha > 0.0:
            self._estimate(tau, yf, prior, R if tau == t else reference_jet(self.reference, tau, self._ref_order))
        x, ok = self._propagate(yf, tau, t)
        if not ok:
            x = yf
        h = self._outputs(R, x)
        if dt is not None and self.design.integral:
            kept = self._update_modes(h)
            self._z = self._z + 0.5 * dt * (self._h_prev + h) * (self._on & kept)
        elif self.design.integral:
            self._update_modes(h)
        u, off = self._average(t, x, R)
        if self._meas and abs(self._meas[-1][0] - tau) <= 1e-9 * max(1.0, abs(t)):
            self._meas.pop()  # the same instant measured again (the delay's start): the latest counts
        self._meas.append((tau, yf, self._c.copy()))
        self._inputs.append((t, self._held(u) + off, self._dhat.copy() if self._use_offsets else np.zeros(4)))
        self._n += 1
        self._h_prev, self._t_prev, self._x_used = h, t, yf
        return u

    def _estimate(self, tau, yf, prior, R):
        """Update the estimates from the measurement yf (taken at tau) against its prediction
        from the one ``observer_window`` measurements back (``prior``: the prediction from the
        last one, reused when the window is 1; R: the reference jet at tau)."""
        if len(self._meas) < self.observer_window:  # a short horizon amplifies measurement noise: wait
            return
        ta, ya, c_then = self._meas[0]
        H = tau - ta
        if H <= 1e-9 * max(1.0, abs(tau)):
            return
        if self.observer_window == 1 and prior is not None:
            x_pred = prior
        else:
            x_pred, ok = self._propagate(ya, ta, tau)
            if not ok:
                return
        X = np.stack([yf, x_pred])
        refs = self._layer1(np.broadcast_to(R, (2,) + R.shape), X, self._z, self._on, self._c)
        _, XI = self._kernel(tau, X, refs, want_xi=True)   # layer 2's shifts and gains leave xi as it is
        m = _defects(XI[0] - XI[1], H)
        # the prediction held the estimates (:meth:`_offset`): the chains' top defects are what
        # is left beyond the estimates the inputs of the horizon held
        held = [d for _, _, d in self._held_between(ta, tau)]
        if held:
            m[self._xi_top] += np.mean(held, axis=0)
        self._update_estimates(m, H, c_then)

    def _filtered(self, tau, y):
        """(the filtered measurement, the prior): y (taken at tau) with its positions and
        orientations (x_L, q, p) filtered (``design.measurement_filter``). The prior is the
        model's prediction of tau from the last filtered measurement with the inputs held, its
        kinematic blocks moved on by the measured velocities' innovations (trapezoid: x_L by v_L,
        q by Omega_B, p by omega), and the filtered state is the prior moved kappa of the way to
        y (q and p normalized, omega made normal to p); the velocities are y's. Without mismatch
        and noise the prior is y and so is the result; the first measurement, or one after a
        gap, is y (prior None)."""
        if not self._meas:
            return y, None
        tp, yp, _ = self._meas[-1]
        xp, ok = self._propagate(yp, tp, tau)
        if not ok:
            return y, None
        if self._kappa == 0.0:
            return y, xp
        k, hT = self._kappa, 0.5 * (tau - tp)
        x = y.copy()
        pos = xp[X_L] + hT * (y[V_L] - xp[V_L])
        x[X_L] = pos + k * (y[X_L] - pos)
        a, b = xp[QUAT], 0.5 * hT * (y[OMEGA_B] - xp[OMEGA_B])  # q (x) [1, theta / 2], theta in the body frame
        v = a[1:]
        q = np.array([a[0] - v @ b, a[0] * b[0] + v[0] + v[1] * b[2] - v[2] * b[1],
                      a[0] * b[1] + v[1] + v[2] * b[0] - v[0] * b[2], a[0] * b[2] + v[2] + v[0] * b[1] - v[1] * b[0]])
        q = (1.0 - k) * q + k * math.copysign(1.0, q @ y[QUAT]) * y[QUAT]
        x[QUAT] = q / np.linalg.norm(q)
        w, pq = y[OMEGA] - xp[OMEGA], xp[CABLE]
        pp = pq + hT * np.array([w[1] * pq[2] - w[2] * pq[1], w[2] * pq[0] - w[0] * pq[2], w[0] * pq[1] - w[1] * pq[0]])
        pp = (1.0 - k) * pp + k * y[CABLE]
        pp /= np.linalg.norm(pp)
        x[CABLE] = pp
        x[OMEGA] = y[OMEGA] - (y[OMEGA] @ pp) * pp
        return x, xp

    # ------------------------------------------------------------------ monitors
    def monitor_specs(self) -> tuple:
        """The paper law's singularity monitors (:meth:`HierarchicalController.monitor_specs`):
        beta1, det beta2, R(3,3), N1, f / (m g), sqrt(R11^2 + R21^2); the loops watch them at
        every instant (start, sign changes, margins) as for the paper's law."""
        return self.controller.monitor_specs()

    def evaluate_fast(self, t, x) -> FastDiagnostics:
        """The law at (t, x) with the controller's present state, without advancing it: u, the
        determinants and v, each chain's input as the chain is expected to see it (v + d^; for
        layer 1 the expected z acceleration error, which N1 = v1 + g + z_d'' reads).

        Parameters
        ----------
        t : float
        x : numpy.ndarray, shape (19,)

        Returns
        -------
        FastDiagnostics
        """
        t = float(t)
        x = np.asarray(x, dtype=float)
        if self._backend is not None:
            out = self._backend.evaluate(t, np.ascontiguousarray(x))
            if out is not None:
                u, dets, v, zdd = out
                return FastDiagnostics(t=t, u=u, dets=(float(dets[0]), float(dets[1])), v=v, zdd=zdd)
            self._set_full_state(self._backend.read())   # the kernel refuses: the Python law says why
        R = reference_jet(self.reference, t, self._ref_order)
        z, on, c = self._z, self._on, self._c
        U, XI, D = self._evaluate(t, x[None], R[None], z, on, self._dhat, c, want_xi=True, want_dets=True)
        xi = XI[0] + c
        v = np.where(on, self._kz * z + self._Kc @ xi, self._Fc @ xi)
        return FastDiagnostics(t=t, u=U[0], dets=tuple(D[0].tolist()), v=v)

    def monitor_values(self, t, x, d) -> list:
        """The monitors of :meth:`monitor_specs` at (t, x) from :meth:`evaluate_fast`'s d."""
        return self.controller.monitor_values(t, x, d)

    def __call__(self, t, x):
        """u at the control instant t (validated state); see :meth:`control_unchecked`."""
        if np.ndim(x) != 1:
            raise InvalidInputError(f"the robust law is stateful: it takes one state (19,) per control instant, in "
                                    f"increasing time; got x of shape {np.shape(x)} (a batch of states has no "
                                    f"order; call it once per instant, or use the paper's law for batches)")
        return self.control_unchecked(float(t), validate_state(x))

    # ------------------------------------------------------------------ continuous time
    def observer_gains(self) -> tuple:
        """(l1, l2) of the continuous extended-state observer: s^2 + l1 s + l2 = (s + omega_o)^2."""
        w = self.design.observer_bandwidth or 0.0
        return 2.0 * w, w * w

    def continuous(self, t, x, s):
        """The continuous-time dynamic law: (u, s') at (t, x) with controller state
        s = [z (4), w^ (4), d^ (4)] (start: :meth:`initial_state`); a chain integrates while
        |h_i| is within the window (no hysteresis here), and the estimate is the extended-state
        observer of the top entry (no entry corrections)."""
        x = np.asarray(x, dtype=float)
        s = np.asarray(s, dtype=float)
        if s.shape != (12,) or not np.all(np.isfinite(s)):
            raise InvalidInputError(f"s must be 12 finite numbers [z (4), w^ (4), d^ (4)] (initial_state(t, x)); "
                                    f"got shape {s.shape}" + ("" if s.shape != (12,) else " with non-finite entries"))
        z, w_hat, dhat = s[_S_Z], s[_S_W_HAT], s[_S_DHAT]
        R = reference_jet(self.reference, float(t), self._ref_order)
        h = self._outputs(R, x)
        on = (np.abs(h) <= self._window) & self.design.integral
        U, XI = self._evaluate(float(t), x[None], R[None], z, on, dhat, self._zero16, want_xi=True)
        w = XI[0, self._xi_top]
        l1, l2 = self.observer_gains()
        e = w - w_hat
        # the chains' inputs without the cancellation (v + d^)
        v_plus = np.where(on, self._kz * z + self._Kc @ XI[0], self._Fc @ XI[0])
        zdot = np.where(on, h, 0.0)
        sdot = np.concatenate([zdot, v_plus + l1 * e, l2 * e])
        if self.design.observer_bandwidth is None:
            sdot[4:] = 0.0
        return U[0], sdot

    def initial_state(self, t, x) -> np.ndarray:
        """s(t) for a start at x: no integral, no estimate, w^ = w (12,)."""
        x = np.asarray(x, dtype=float)
        R = reference_jet(self.reference, float(t), self._ref_order)
        on = (np.abs(self._outputs(R, x)) <= self._window) & self.design.integral
        _, XI = self._evaluate(float(t), x[None], R[None], self._zero4, on, self._zero4, self._zero16, want_xi=True)
        return np.concatenate([self._zero4, XI[0, self._xi_top], self._zero4])

    def chain_state(self, t, x) -> tuple:
        """The chain states xi_i (shapes (2,), (6,), (6,), (2,)) at (t, x) as this law realizes
        them from a reset (z = 0, integrating where |h_i| is within the window, no estimate):
        layer 2's entries h^(4), h^(5) read the thrust's derivatives, so they depend on layer 1's
        law (the closed form from a handover, :mod:`hierlin.control.supervised`)."""
        x = np.asarray(x, dtype=float)
        R = reference_jet(self.reference, float(t), self._ref_order)
        on = (np.abs(self._outputs(R, x)) <= self._window) & self.design.integral
        _, XI = self._evaluate(float(t), x[None], R[None], self._zero4, on, self._zero4, self._zero16, want_xi=True)
        return tuple(XI[0, o:o + r].copy() for o, r in zip(_OFFSET, _DEGREE))

    def __repr__(self):
        d = self.design
        return (f"RobustController(rate={d.rate:g}, integral={d.integral}, observer_bandwidth={d.observer_bandwidth}, "
                f"correction_bandwidth={d.correction_bandwidth:g}, measurement_filter={d.measurement_filter}, "
                f"delay_periods={d.delay_periods}, average={d.average}, reference={self.reference!r})")


def _defects(e, T):
    """The constant defects delta (16,) of the chains, e_j' = e_{j+1} + delta_j, that make
    the difference e (16,) of measured and predicted chain entries over a period T from e(0) = 0:
    e(T) = Phi delta with Phi = int_0^T exp(A s) ds, upper triangular (Phi_{j, j+k} =
    T^(k+1) / (k+1)!). Dividing e by T instead leaves a bias of T/2 times the next level's
    defect, which for the 6th-order chains is larger than the defect itself.

    The first level's defect is zero by kinematics, whatever the vehicle: h' is v_L - v_d (z,
    x, y: the measured velocity is the position's derivative) or the yaw rate from q and
    Omega_B, so delta_0 = 0 and the rows 1..r-1 of e = Phi delta give the others (the block
    Phi[1:, 1:]). Solving row 0 as well made the position's measurement noise n a velocity
    correction of size n / T (0.28 m/s for 2 mm at 100 Hz) that the law multiplied by its
    largest gains."""
    out = np.zeros(16)
    for o, r in zip(_OFFSET, _DEGREE):
        out[o + 1:o + r] = _phi_inverse(r, T) @ e[o + 1:o + r]
    return out


@functools.lru_cache(maxsize=64)
def _phi_inverse(r, T):
    """The inverse of Phi[1:, 1:] (upper triangular, by back substitution; cached per (r, T))."""
    inv = scipy.linalg.solve_triangular(_phi(r, T)[1:, 1:], np.eye(r - 1))
    inv.flags.writeable = False
    return inv


@functools.lru_cache(maxsize=64)
def _phi(r, T):
    Phi = np.zeros((r, r))
    for k in range(r):
        Phi[np.arange(r - k), np.arange(k, r)] = T ** (k + 1) / math.factorial(k + 1)
    Phi.flags.writeable = False
    return Phi


def robust_controller(model, reference, rate: float, *, gains=None, integral: bool = True,
                      integral_poles=None, integral_window=(0.25, 0.25, 0.25, 0.25),
                      observer_bandwidth: float | None = None, observer_window: int = 1, correct: bool = True,
                      correction_bandwidth: float = DEFAULT_CORRECTION_BANDWIDTH,
                      measurement_filter: float | None = DEFAULT_MEASUREMENT_FILTER,
                      delay: float = 0.0, average: bool = True, limits=None, max_substep: float = 1e-3, substeps: int = 4,
                      backend: str = "auto") -> RobustController:
    """The flight-ready hierarchical law for a loop that holds its input at ``rate`` Hz.

    Parameters
    ----------
    model : QuadLoad
        The model the law linearizes and predicts with.
    reference : Reference
    rate : float
        Control rate in Hz; run it with ``fly(..., control_rate=rate)`` (``simulate(..., sampling=SampleAndHold(rate))``).
    gains : sequence of 4, "paper" or None
        Base chain gains as for :class:`HierarchicalController`; "paper": the paper's (LQR,
        Q = I); None (default): the paper's poles times :data:`DEFAULT_POLE_SCALE`. With
        integral action each chain gets one more pole (``integral_poles``).
    integral : bool
        Integral action on the chains (default True).
    integral_poles : sequence of 4 floats, optional
        The added pole of each chain (1/s); default: :data:`INTEGRAL_POLE_FACTOR` times the
        real part of each chain's slowest pole.
    integral_window : float or 4 floats
        A chain integrates only while |h_i| is within this (m for h1-h3, rad for h4; default
        0.25): the integrators are frozen over a large transient (conditional integration, no
        wind-up); ``math.inf``: always integrate (the closed loop is then the augmented linear
        system from any start).
    observer_bandwidth : float or None
        omega_o of the disturbance estimate in rad/s, e.g. 120; None (default): no estimate. The
        estimate tracks wind and a mismatched vehicle, but with its corrections at the default
        20 rad/s a force that steps drives it out of the regular set (docs/robust.md, "Targets"
        and "The corrections' rates are filtered", has the measured flights). Off unless asked
        for: in wind, turn it on.
    observer_window : int
        Periods of the prediction the estimate compares with (default 1, the best on clean
        measurements; a longer window divides the noise by a higher power of it, and lags).
        Beyond 2 the predictions hold the plain input, not the estimates (held over 3 periods
        they made the estimate at 120 rad/s diverge; docs/robust.md).
    correct : bool
        With the estimate: correct every entry of the chains from the prediction's defects
        (default True), not only the chains' inputs (a classical extended-state observer,
        which cannot cancel a mismatch that enters a 6th-order chain below its input).
    measurement_filter : float or None
        Bandwidth in rad/s of the law's filter on the measured positions and orientations
        (x_L, q, p; default 5, None: the raw measurement): each instant's prior is the model's
        prediction from the last filtered state with the input held, moved on by the measured
        velocities' innovations (x_L by v_L, q by Omega_B, p by omega: kinematics, whatever the
        vehicle), and the law uses the prior moved 1 - exp(-bandwidth / rate) of the way to the
        measurement. Without noise or mismatch the prior is the measurement (the law is
        unchanged); with the corrections' filter at its default it takes the estimate's input
        noise (std, m/s^6, x and y chains, the estimate at 20 rad/s) from 185 and 227 (raw) to
        0.452 and 1.47 under 2 mm of position noise, from 171 and 194 to 4.68 and 8.26 under 1e-3
        of quaternion noise (``benchmarks/robust_noise.py``).
    delay : float
        The loop's measurement delay in s (``fly(..., delay=)``; rounded to whole periods
        as the loop rounds it; default 0): the law predicts each measurement on to the instant it
        acts at with the inputs it held since (a Smith-predictor-like compensation with the
        model), and the estimate compares each measurement with the prediction of its own
        instant. Without it one period of delay threw the estimate off at once (docs/robust.md).
    correction_bandwidth : float
        With the corrections: the bandwidth in rad/s of the filter on each correction's rate of
        change, which the level above takes (default 20; ``math.inf``: the raw difference over
        the window). A step of the force on the load makes the raw differences impulses of
        order step / T^k at level k, and a fast filter passes them; a slow filter lags the
        mismatch that varies along the reference and turbulence (the trade-off, measured over
        Monte Carlo flights: docs/robust.md, "The corrections' rates are filtered").
    average : bool
        Simpson average of the law over the predicted period (default True).
    limits : ActuatorLimits, optional
        The loop's limits: the prediction applies them too.
    max_substep, substeps : float, int
        The RK4 step of the loop's hold (its ``max_substep``, default 1e-3 s) and the substeps
        of the averaging prediction.
    backend : {"auto", "compiled", "python"}
        Where the law's step runs (its kernel is compiled on every backend: the law evaluates
        it with its reference jet as an argument). "auto" (default): the law's exported C
        (:func:`~hierlin.codegen.robust_c.export_robust_c99`, built into a cached extension:
        :mod:`hierlin.codegen.robust_kernel`) where it can be had, the same u to rounding and
        tens of times faster per instant, else the Python step: silently where the law has no
        C form (a model other than a :class:`~hierlin.quadload.model.QuadLoad`, a reference
        without one), with a ``RuntimeWarning`` where the build fails. "compiled": the C step
        or an error saying why not. "python": the Python step (the reference the C is tested
        against). The law's :attr:`~RobustController.backend` says which flies.

    Returns
    -------
    RobustController
    """
    rate = positive_number("rate", rate)
    if observer_bandwidth is not None:
        observer_bandwidth = positive_number("observer_bandwidth", observer_bandwidth)
    correction_bandwidth = positive_number("correction_bandwidth", correction_bandwidth, allow_inf=True)
    if measurement_filter is not None:
        measurement_filter = positive_number("measurement_filter", measurement_filter)
    if isinstance(delay, bool) or not isinstance(delay, (int, float, np.integer, np.floating)) \
            or not (math.isfinite(delay) and 0 <= delay <= 10.0):
        raise InvalidInputError(f"delay must be the loop's measurement delay in s, in [0, 10] (fly(..., delay=)); "
                                f"got delay = {delay!r}")
    delay_periods = int(math.floor(float(delay) * rate + 0.5))
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 2 or substeps % 2:
        raise InvalidInputError(f"substeps must be an even integer >= 2; got {substeps!r}")
    if isinstance(observer_window, bool) or not isinstance(observer_window, int) or not 1 <= observer_window <= 10**4:
        raise InvalidInputError(f"observer_window must be a whole number of periods in [1, 10000]; got {observer_window!r}")
    for name, flag in (("integral", integral), ("correct", correct), ("average", average)):
        if not isinstance(flag, (bool, np.bool_)):
            raise InvalidInputError(f"{name} must be True or False; got {flag!r}")
    if isinstance(max_substep, bool) or not isinstance(max_substep, (int, float)) \
            or not (math.isfinite(max_substep) and 0 < max_substep <= 1.0 / rate):
        raise InvalidInputError(f"max_substep must be a positive number of s, at most the period 1 / rate = "
                                f"{1.0 / rate:g} s, and the loop's own (fly(..., max_substep=)); "
                                f"got {max_substep!r}")
    if isinstance(integral_window, bool):
        raise InvalidInputError(f"integral_window must be a positive number or 4 (m, m, m, rad); got {integral_window!r}")
    if backend not in ("auto", "compiled", "python"):
        raise InvalidInputError(f"backend must be 'auto', 'compiled' or 'python' (where the law's step runs; its "
                                f"kernel is compiled on all three); got {backend!r}")
    kernel_backend = "compiled" if backend == "compiled" else "auto"
    if limits is not None and not isinstance(limits, ActuatorLimits):
        raise InvalidInputError(f"limits must be an ActuatorLimits (the loop's); got {type(limits).__name__}")
    paper = gains is None or (isinstance(gains, str) and gains == "paper")
    if isinstance(gains, str) and gains != "paper":
        raise InvalidInputError(f"gains must be 'paper', None or 4 gain entries; got {gains!r}")
    base = HierarchicalController(model, reference, None if paper else gains, backend=kernel_backend)
    if gains is None:  # the paper's poles scaled per chain family (hl.tune's best on the saddle)
        scaled = [Poles(list(np.linalg.eigvals(closed_loop_matrix(F)) * k))
                  for F, k in zip(base.gains, DEFAULT_POLE_SCALE)]
        base = HierarchicalController(model, reference, scaled, backend=kernel_backend)
    if integral_poles is None:
        integral_poles = (None,) * 4
    try:
        integral_poles = tuple(integral_poles)
    except TypeError:
        raise InvalidInputError(f"integral_poles must be 4 negative numbers or None; got {integral_poles!r}") from None
    if len(integral_poles) != 4:
        raise InvalidInputError(f"integral_poles must be 4 negative numbers (h1, h2, h3, h4); got {integral_poles!r}")
    try:
        window = tuple(float(w) for w in np.broadcast_to(np.asarray(integral_window, dtype=float), (4,)))
    except (TypeError, ValueError):
        raise InvalidInputError(f"integral_window must be a positive number or 4 (m, m, m, rad); got {integral_window!r}") from None
    if not all(w > 0 for w in window):  # NaN fails too
        raise InvalidInputError(f"integral_window must be positive (inf: always integrate); got {integral_window!r}")
    F = base.gains
    if integral:
        K = tuple(integral_gains(Fi, p) for Fi, p in zip(F, integral_poles))
    else:
        K = tuple(np.concatenate([[0.0], Fi]) for Fi in F)
    design = RobustDesign(base=F, gains=K, integral=bool(integral), integral_window=window,
                          observer_bandwidth=observer_bandwidth, correct=bool(correct), rate=float(rate),
                          average=bool(average), correction_bandwidth=correction_bandwidth,
                          measurement_filter=measurement_filter, delay_periods=delay_periods)
    return RobustController(base, design, limits=limits, max_substep=max_substep, substeps=substeps,
                            observer_window=observer_window, backend=backend)
