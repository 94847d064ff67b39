"""Controllers built by the engine: the general :class:`LinearizingController` and the paper's
:class:`HierarchicalController` for the quadrotor with a suspended load.

Evaluation of u = k(t, x), layer by layer (a static state feedback, no derivative of an input
and no numerical differentiation anywhere):

1. the reference jet (x_d, y_d, z_d, psi_d and derivatives) at t, analytically;
2. layer 1: xi1 = (h1, h1'), beta1, b1 from generated code; v1 = F1 xi1; the jet of v1 from
   eq. (13), v1^(i) = F1 (A1 + B1 F1)^i xi1; u1 = (v1 - b1) / beta1 (eq. 9);
3. layer 2: xi2, xi3, xi4, beta2 (3x3) and b2 from generated code with the jets of the
   reference and of v1 as arguments; v = F xi; [M1, M2, M3] solves beta2 M = v - b2 (eq. 14)
   numerically.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from dataclasses import dataclass

import numpy as np
import symengine as se

from hierlin._util import ObjectMemo
from hierlin._version import __version__
from hierlin.codegen.abi import FLIGHT_MONITORS_LINEARIZING
from hierlin.codegen.build import build_extension, cache_key, extension_source
from hierlin.codegen.c_kernel import kernel_spec, taylor_enabled
from hierlin.codegen.python import GeneratedFunction, compile_python, generate_python
from hierlin.control.kernel import KernelEvaluator, PythonEvaluator
from hierlin.control.protocols import FlightKernel
from hierlin.constraints import MonitorSpec, Orthogonal, UnitNorm, check_constraints, check_times
from hierlin.engine.gains import closed_loop_matrix, resolve_gains
from hierlin.engine.linearization import Linearization
from hierlin.engine.symbolic import parse_signal
from hierlin.errors import HierlinError, InvalidInputError, SingularStateError
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.state import MANIFOLD_TOL, validate_state
from hierlin.references.base import FLAT_OUTPUT_NAMES, Reference, reference_jet
from hierlin.status import Status

__all__ = ["Diagnostics", "LinearizingController"]

#: LinearizingController.kernel_spec's results, per linearization and law
_SPECS = ObjectMemo()


@dataclass(frozen=True)
class Diagnostics:
    """Everything the controller computed at (t, x).

    For a batch of N states every array gains a leading axis N.

    Attributes
    ----------
    t : float or numpy.ndarray
    u : numpy.ndarray, shape (m,)
        The input (for the quad-load: [f, M1, M2, M3] in N, N m).
    xi : tuple of numpy.ndarray
        Brunovsky state of each output, (h, h', ..., h^(r-1)); for the quad-load shapes
        (2,), (6,), (6,), (2,).
    v : numpy.ndarray
        Virtual inputs v_i = F_i xi_i.
    betas : tuple of numpy.ndarray
        Decoupling matrix of each layer.
    dets : tuple of float or numpy.ndarray
        Their determinants.
    """

    t: object
    u: np.ndarray
    xi: tuple
    v: np.ndarray
    betas: tuple
    dets: tuple

    @property
    def beta1(self):
        """beta1 = L_g01 h1' (eq. 9), the layer-1 decoupling scalar, 1/kg."""
        return self.betas[0][..., 0, 0]

    @property
    def beta2(self):
        """The layer-2 decoupling matrix (eq. 12), shape (3, 3)."""
        return self.betas[1]

    @property
    def det_beta2(self):
        """det(beta2)."""
        return self.dets[1]

    @property
    def h(self) -> np.ndarray:
        """The virtual outputs h_i (first entries of xi_i)."""
        return np.stack([x[..., 0] for x in self.xi], axis=-1)


@dataclass(frozen=True)
class _LayerPlan:
    fn: GeneratedFunction
    sources: tuple          # per signal argument: ("ref", column, k) or ("v", j, k)
    degrees: tuple
    m: int
    input_indices: tuple
    first_output: int       # global index of the layer's first output
    monitor: str            # "beta1" or "det_beta2" ...


def _layer_monitor_name(index: int, m: int) -> str:
    return f"beta{index + 1}" if m == 1 else f"det_beta{index + 1}"



def _check_out(out, m: int) -> None:
    """Raise InvalidInputError unless ``out`` can receive an input vector u of m entries."""
    if (type(out) is np.ndarray and out.dtype == np.float64 and out.shape == (m,)
            and out.flags.c_contiguous and out.flags.writeable):
        return
    if type(out) is not np.ndarray:
        got = type(out).__name__
    else:
        got = (f"dtype {out.dtype}, shape {out.shape}"
               + ("" if out.flags.c_contiguous else ", not C-contiguous")
               + ("" if out.flags.writeable else ", read-only"))
    raise InvalidInputError(f"out must be a writable, C-contiguous float64 numpy array of shape ({m},); "
                            f"got {got}; pass numpy.empty({m}) (or omit out for a new array)")

def _readonly(a) -> np.ndarray:
    """A read-only copy of an array (a public view of a law's constant)."""
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


class LinearizingController:
    """The static state feedback realized by a :class:`~hierlin.engine.linearization.Linearization`.

    Parameters
    ----------
    linearization : Linearization
        The engine's output.
    reference : Reference
        Supplies the signals ``x_d, y_d, z_d, psi_d`` (columns of ``reference.derivatives``).
    gains : sequence, optional
        One entry per output, in order: None (LQR, Q = I, R = 1), :class:`~hierlin.engine.gains.LQR`,
        :class:`~hierlin.engine.gains.Poles` or an explicit row of length r_i.
    state_validator : callable, optional
        ``(x, name) -> array`` that checks a state; default: a shape/finite check only.
    periodic_outputs : dict, optional
        ``{output index: period}``; h is wrapped into (-period/2, period/2] (yaw: 2 pi).
    singular_tol : float
        The state is declared singular when ``|det beta| / prod_i ‖beta_i‖`` (a scale-free
        measure in [0, 1]; for a scalar, beta = 0 exactly) falls below this (default 1e-12).
    backend : {"auto", "compiled", "python"}
        Compiled C kernel (cached on disk) or generated Python; "auto" compiles when a C
        compiler is available.
    state_checks : dict, optional
        What the compiled kernel checks itself: ``{"unit": [(start, length), ...],
        "ortho": [(a, b), ...], "tol": float}`` (unit-norm blocks and orthogonal 3-vectors);
        default: the system's declared constraints.
    input_bound : sequence of float, optional
        |u_i| above ``input_bound[i]`` is refused as a singular state (SingularStateError with
        ``which="input_bound"``; kernel status INPUT_BOUND) on every backend and in the C99
        export: an input no vehicle can apply is the sign of a state at a singular condition
        (the decoupling matrix ill-conditioned beyond what its determinant shows). Default: no
        bound; the paper's controller bounds f by 1e4 m g and |M_i| by 1e4 m g l.
    """

    #: A static state feedback: it keeps no state between calls (docs/contracts.md).
    stateful = False

    def __init__(self, linearization: Linearization | None, reference: Reference, gains=None, *,
                 state_validator=None, periodic_outputs=None, singular_tol: float = 1e-12,
                 backend: str = "auto", state_checks: dict | None = None, input_bound=None,
                 _law: dict | None = None, _module=None, _cache_key: str | None = None,
                 _lin_factory=None):
        if linearization is not None and not isinstance(linearization, Linearization):
            raise InvalidInputError(f"linearization must be a Linearization; got {type(linearization).__name__}")
        if linearization is None and _law is None:
            raise InvalidInputError("linearization is required")
        if not isinstance(reference, Reference):
            raise InvalidInputError(
                f"reference must be a hierlin Reference (implement derivatives(t, order)); got "
                f"{type(reference).__name__}"
            )
        if not (isinstance(singular_tol, (int, float)) and 0 <= singular_tol < 1):
            raise InvalidInputError(f"singular_tol must be in [0, 1); got {singular_tol!r}")
        if backend not in ("auto", "compiled", "python"):
            raise InvalidInputError(f"backend must be 'auto', 'compiled' or 'python'; got {backend!r}")
        self._lin = linearization
        self._lin_factory = _lin_factory
        self.reference = reference
        self.singular_tol = float(singular_tol)
        self._validator = state_validator
        law = _law if _law is not None else _law_data(linearization)
        self._law = law
        self._n_states = law["n_states"]
        self._n_inputs = law["n_inputs"]
        degrees = [r for layer in law["layers"] for r in layer["degrees"]]
        n_out = len(degrees)
        names = [n for layer in law["layers"] for n in layer["output_names"]]
        self._F = tuple(resolve_gains(gains, degrees, names))
        self._periodic = dict(periodic_outputs or {})
        self.output_names = tuple(names)
        self.relative_degrees = tuple(tuple(layer["degrees"]) for layer in law["layers"])
        # Reference orders asked for by the expressions, and eq. (13) matrices for the v jets.
        orders = law["signal_orders"]
        vnames = [v for layer in law["layers"] for v in layer["virtual_inputs"]]
        self._ref_order = max([orders.get(n, -1) for n in FLAT_OUTPUT_NAMES] + [0])
        reference.check_order(self._ref_order)
        self._vjet = []
        for F, vname in zip(self._F, vnames):
            K = orders.get(vname, -1)
            M = closed_loop_matrix(F)
            rows, P = [], np.eye(F.size)
            for _ in range(K + 1):
                rows.append(F @ P)
                P = M @ P
            self._vjet.append(np.array(rows).reshape(K + 1, F.size))
        self._plans = _plans_from_law(law)
        self._layer_names = tuple(layer.get("name", f"layer {i + 1}") for i, layer in enumerate(law["layers"]))
        # the constraints the system declares (the quad-load passes its own checks and validator)
        system = getattr(linearization, "system", None)
        self._constraints = tuple(getattr(system, "constraints", ()))
        if state_checks is None and self._constraints:
            state_checks = {"unit": [(c.start, c.length) for c in self._constraints if isinstance(c, UnitNorm)],
                            "ortho": [(c.a, c.b) for c in self._constraints if isinstance(c, Orthogonal)],
                            "tol": MANIFOLD_TOL}
        self._state_checks = state_checks or {"unit": [], "ortho": [], "tol": 0.0}
        if input_bound is None:
            self._input_bound = None
        else:
            try:
                bound = np.asarray(input_bound, dtype=float)
            except (TypeError, ValueError) as exc:
                raise InvalidInputError(f"input_bound must be {self._n_inputs} positive numbers; got "
                                        f"{input_bound!r}") from exc
            if bound.shape != (self._n_inputs,) or np.any(np.isnan(bound)) or np.any(bound <= 0):
                raise InvalidInputError(f"input_bound must be {self._n_inputs} positive numbers (inf: no bound); "
                                        f"got {input_bound!r}")
            self._input_bound = bound
        self._set_evaluator(PythonEvaluator())
        if backend != "python":
            try:
                module = _module if _module is not None else self._build_kernel(_cache_key)
                self._attach_kernel(module)
            except HierlinError as exc:
                if backend == "compiled":
                    raise
                _warn_once(f"hierlin: using the Python backend ({exc})")

    # ------------------------------------------------------------------ construction
    @property
    def linearization(self) -> Linearization:
        """The engine's output (derived on first access when the controller came from the
        on-disk cache)."""
        if self._lin is None:
            self._lin = self._lin_factory()
        return self._lin

    def _kernel_cache_key(self, given):
        if given is not None:
            return given
        blob = json.dumps(self._law, sort_keys=True)
        # the kernel also holds the system's dynamics (the compiled loop integrates them): two
        # systems with the same law but other unobserved dynamics need two kernels
        system = self.linearization.system
        dyn = repr((tuple(map(str, system.states)), tuple(map(str, system.drift)),
                    tuple(tuple(map(str, g)) for g in system.fields)))
        return cache_key({"law": hashlib.sha256(blob.encode()).hexdigest(), "periodic": self._periodic,
                          "dynamics": hashlib.sha256(dyn.encode()).hexdigest(), "version": _version()})

    def _build_kernel(self, key):
        key = self._kernel_cache_key(key)

        def make_source(modname):
            return extension_source(self.kernel_spec(), self.linearization.system, modname)

        module, _ = build_extension(key, make_source, extra_meta={"law": self._law})
        return module

    def kernel_spec(self):
        """The compiled law's description (:func:`hierlin.codegen.c_kernel.kernel_spec`): the
        law's expressions, its periodic outputs, the orders of the v jets and of the reference;
        what the kernel and the C99 exports are generated from. Remembered per process for the
        same linearization and law (every robust law and export of one vehicle asks for it; its
        Taylor programs take a tenth of a second to derive); treat it as read-only."""
        lin = self.linearization
        vjet = tuple(int(v.shape[0]) - 1 for v in self._vjet)
        key = (hashlib.sha256(json.dumps(self._law, sort_keys=True).encode()).hexdigest(),
               repr(sorted(self._periodic.items())), vjet, self._ref_order, taylor_enabled())
        return _SPECS.get(lin, key, lambda: kernel_spec(lin, self._law, self._periodic, vjet, self._ref_order))

    @property
    def v_jet(self) -> tuple:
        """Eq. (13) per output: ``v_jet[i][k]`` is the row with v_i^(k) = v_jet[i][k] @ xi_i of the
        closed chain (k = 0 the gain row F_i); read-only arrays."""
        return tuple(_readonly(v) for v in self._vjet)

    @property
    def state_checks(self) -> dict:
        """The manifold checks the compiled law performs on a state (unit-norm blocks
        ``"unit"``: (start, length), orthogonal pairs ``"ortho"``: (a, b), the tolerance
        ``"tol"``), from the constraints the system declares; a new dict."""
        c = self._state_checks
        return {"unit": list(c["unit"]), "ortho": list(c["ortho"]), "tol": c["tol"]}

    def packed_gains(self):
        """(P, F) flattened, as the compiled law's context holds them: eq. (13) matrices of every
        output (:attr:`v_jet`) and the gain rows (new arrays)."""
        P = np.concatenate([v.ravel() for v in self._vjet]) if self._vjet else np.zeros(0)
        F = np.concatenate(self._F)
        return P, F

    def _attach_kernel(self, module):
        self._set_evaluator(KernelEvaluator(module, self.reference, self._state_checks, *self.packed_gains(),
                                            n_inputs=self._n_inputs, n_layers=len(self._plans),
                                            n_outputs=len(self._F), dimension=self.dimension,
                                            ref_order=self._ref_order, u_max=self._input_bound))

    def _set_evaluator(self, ev):
        self._ev = ev
        self._call, self._unchecked = ev.call, ev.unchecked  # bound once: the hot paths

    @property
    def backend(self) -> str:
        """"compiled" (the C kernel answers the fast paths) or "python"."""
        return self._ev.backend

    @property
    def nthreads(self) -> int | None:
        """Threads of a compiled batch (None on the Python backend); may be set."""
        return getattr(self._ev, "nthreads", None)

    @nthreads.setter
    def nthreads(self, n: int) -> None:
        if self._ev.backend != "compiled":
            raise InvalidInputError("nthreads applies to the compiled backend only")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise InvalidInputError(f"nthreads must be a positive integer; got {n!r}")
        self._ev.nthreads = int(n)

    # ------------------------------------------------------------------ properties
    @property
    def gains(self) -> tuple:
        """The gain rows F_i (copies), one per output."""
        return tuple(F.copy() for F in self._F)

    @property
    def dimension(self) -> int:
        """Linearized dimension (sum of relative degrees)."""
        return int(self._law["dimension"])

    @property
    def closed_loop(self) -> tuple:
        """A_i + B_i F_i for each chain."""
        return tuple(closed_loop_matrix(F) for F in self._F)

    @property
    def n_operations(self) -> int:
        """Arithmetic operations of one evaluation of the generated Python (the engine's
        expressions after CSE)."""
        return sum(p.fn.n_operations for p in self._plans)

    @property
    def kernel_operations(self) -> int | None:
        """Arithmetic operations of one evaluation of the compiled kernel (Taylor-mode chains,
        see :mod:`hierlin.codegen.taylor`, plus the rest after CSE); None on the Python backend."""
        return self._ev.operations

    @property
    def reference_order(self) -> int:
        """Highest reference derivative the law uses."""
        return self._ref_order

    # ------------------------------------------------------------------ evaluation
    def _check(self, t, x, normalize: bool = False):
        if normalize and self._validator is not validate_state:
            raise InvalidInputError("normalize=True is supported for the quad-load state layout only")
        if self._validator is not None:
            x = self._validator(x, "x", normalize=True) if normalize else self._validator(x, "x")
        else:
            x = np.asarray(x, dtype=float)
            if x.ndim not in (1, 2) or x.shape[-1] != self._n_states or not np.all(np.isfinite(x)):
                raise InvalidInputError(
                    f"x must be a finite array of shape ({self._n_states},) or (N, {self._n_states}); "
                    f"got shape {x.shape}"
                )
            check_constraints(self._constraints, x, "x", MANIFOLD_TOL)
        return check_times(t, x), x

    def __call__(self, t, x, *, normalize: bool = False) -> np.ndarray:
        """u = k(t, x).

        Parameters
        ----------
        t : float or array_like, shape (N,)
            Time in s (a scalar for a batch means one time for all states).
        x : array_like, shape (n,) or (N, n)
            State(s); for the quad-load [q, Omega_B, x_L, v_L, p, omega], n = 19.

        normalize : bool
            Project a state that is near the manifold (‖q‖, ‖p‖ within 0.1 of 1, (p, omega)
            small) onto it instead of refusing it (default False: refuse beyond 1e-9).

        Returns
        -------
        numpy.ndarray, shape (m,) or (N, m)

        Raises
        ------
        InvalidInputError
            Bad shape, NaN/Inf, off-manifold state.
        SingularStateError
            The input transformation is singular at x.
        """
        if normalize:
            return self.diagnostics(t, x, normalize=True).u
        u = self._call(t, x) if type(x) is np.ndarray and x.shape[-1:] == (self._n_states,) else None
        if u is not None:
            return u
        # the general path (and the one that explains a refusal of the compiled path)
        return self.diagnostics(t, x).u

    def control_unchecked(self, t: float, x: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
        """u = k(t, x) without validating x: the fast path for a loop that validated its state
        already.

        Parameters
        ----------
        t : float
            Time in s.
        x : numpy.ndarray, shape (n,)
            The state, a C-contiguous float64 array (not checked: NaN, a state off the manifold
            or another dtype give meaningless numbers or a TypeError).
        out : numpy.ndarray, shape (m,), optional
            Where u is written (and returned): a writable, C-contiguous float64 array. It saves
            the allocation of the result (its share of a call: benchmarks/run.py). It may share
            memory with x: u is computed before it is written. A refusal
            leaves it untouched.

        Returns
        -------
        numpy.ndarray, shape (m,)
            u, a new array or ``out``.

        Raises
        ------
        InvalidInputError
            ``out`` of another type, dtype, shape or layout, or read-only.
        SingularStateError
            The input transformation is singular at x (as in :meth:`__call__`).
        """
        if out is not None and type(out) is not np.ndarray:
            _check_out(out, self._n_inputs)
        try:
            u = self._unchecked(t, x, out)
        except (TypeError, ValueError, BufferError):
            if out is not None:
                _check_out(out, self._n_inputs)  # the extension refused out: say why in our words
            raise
        if u is not None:
            return u
        d = self._evaluate(np.asarray(t, dtype=float), np.asarray(x, dtype=float))
        self._raise_if_singular(d, x)
        if out is None:
            return d.u
        _check_out(out, self._n_inputs)
        out[...] = d.u
        return out

    def trajectory_values(self, t: np.ndarray, x: np.ndarray) -> tuple:
        """(u, xi, dets) along a computed trajectory (no validation): u (N, m), xi a tuple of
        (N, r_i) arrays, dets (N, number of layers) — from the compiled batch kernel where it
        accepts every state, else from the generated code."""
        x = np.ascontiguousarray(x, dtype=float)
        got = self._ev.batch(t, x, check=False, full=True) if x.ndim == 2 else None
        if got is not None:
            U, D, XI = got
            cuts = np.cumsum([r for degs in self.relative_degrees for r in degs])[:-1]
            return U, tuple(np.split(XI, cuts, axis=1)), D
        d = self._evaluate(np.asarray(t, dtype=float), x)
        return d.u, tuple(np.asarray(a) for a in d.xi), np.stack([np.asarray(v, dtype=float) for v in d.dets], axis=-1)

    def _evaluate_fast(self, t: float, x: np.ndarray):
        """u, dets and v at (t, x) from the compiled kernel (no validation), for the simulator;
        falls back to the generated Python where the kernel refuses."""
        d = self._ev.fast(t, x)
        if d is not None:
            return d
        d = self._evaluate(np.asarray(t, dtype=float), x)
        self._raise_if_singular(d, x)  # where the kernel refused: the named refusal
        return d

    def diagnostics(self, t, x, *, normalize: bool = False) -> Diagnostics:
        """The input together with xi, v, the decoupling matrices and their determinants.

        Parameters are those of :meth:`__call__`."""
        t_arr, x = self._check(t, x, normalize=normalize)
        d = self._evaluate(t_arr, x)
        self._raise_if_singular(d, x)
        return d

    def evaluate_unchecked(self, t: float, x: np.ndarray) -> Diagnostics:
        """The fast path: no validation and no singularity check (for a loop that validated
        its state already, such as the simulator, which watches the determinants itself)."""
        return self._evaluate(np.asarray(t, dtype=float), x)

    def monitor_specs(self) -> tuple:
        """The singularity monitors (:class:`~hierlin.constraints.MonitorSpec`): the decoupling
        determinant of each layer ("beta1", "det_beta2", ...), whose zero ends a run; the sign
        at regular states is not known for a general system (0: only a zero crossing is
        singular)."""
        return tuple(MonitorSpec(p.monitor, Status.SINGULAR_BETA1 if p.monitor == "beta1" else Status.SINGULAR_DECOUPLING,
                                 f"the decoupling matrix of {name} is singular", sign=0)
                     for i, (p, name) in enumerate(zip(self._plans, self._layer_names)))

    def monitor_names(self) -> tuple:
        """Names of the monitors of :meth:`monitor_specs`, in order."""
        return tuple(s.name for s in self.monitor_specs())

    def monitor_signs(self):
        """The sign of each monitor at regular states (0: unknown)."""
        return tuple(s.sign for s in self.monitor_specs())

    def monitor_values(self, t, x, d) -> list:
        """Values of the monitors of :meth:`monitor_specs` at (t, x) from the diagnostics d of
        the same point (:meth:`evaluate_fast`)."""
        return [float(np.real(v)) for v in d.dets]

    monitors = monitor_values

    def monitor_values_batch(self, t, X, traj=None) -> np.ndarray:
        """The monitors along samples (K, n_monitors), from the batch kernel where it runs."""
        _, _, dets = traj if traj is not None else self.trajectory_values(np.asarray(t, dtype=float), X)
        return np.asarray(dets, dtype=float).reshape(len(X), -1)

    @property
    def input_bound(self):
        """The bound on |u_i| beyond which a state is refused (a copy), or None."""
        return None if self._input_bound is None else self._input_bound.copy()

    @property
    def periodic_outputs(self) -> dict:
        """``{output index: period}`` of the outputs wrapped into (-period/2, period/2]."""
        return dict(self._periodic)

    def reset(self) -> None:
        """Nothing to reset: the law is a static state feedback (the Controller contract)."""

    def kernel_handle(self):
        """(compiled module, ctx) for the compiled closed loop, or None on the Python backend."""
        return self._ev.handle()

    def flight_kernel(self) -> FlightKernel | None:
        """Its :class:`~hierlin.control.protocols.FlightKernel`: this law's compiled kernel, held
        at each instant; the C loop computes the layer determinants of exactly this class.
        None for a subclass that replaces :meth:`control_unchecked` (the kernel is then not
        what it computes)."""
        if type(self).control_unchecked is not LinearizingController.control_unchecked:
            return None
        model = getattr(self, "model", None)
        return FlightKernel(self, 0, FLIGHT_MONITORS_LINEARIZING if type(self) is LinearizingController else None,
                            model_params=model.params if isinstance(model, QuadLoad) else None)

    def evaluate_fast(self, t: float, x: np.ndarray):
        """u, dets and v at (t, x), for a simulation loop (no validation; the compiled kernel
        where it accepts the state, else the generated Python, which raises
        :class:`SingularStateError` at a singular state as :meth:`__call__` does)."""
        return self._evaluate_fast(t, x)

    def singular_condition(self, t, x):
        """(name, sentence) of the physical condition met at a singular state, or (None, "")
        when the controller does not know its system's conditions (the generic case)."""
        return None, ""

    def _singular_error(self, message, *, which, value, t, x):
        try:
            cond, text = self.singular_condition(t, np.asarray(x, dtype=float))
        except Exception:  # the diagnosis must never mask the original error
            cond, text = None, ""
        if text:
            message = f"{message}; {text}"
        return SingularStateError(message, which=which, value=value, t=t, condition=cond,
                                  state=np.array(x, dtype=float))

    def _raise_if_singular(self, d: Diagnostics, x):
        for plan, beta, det in zip(self._plans, d.betas, d.dets):
            det = np.asarray(det)
            rows = np.prod(np.linalg.norm(beta, axis=-1), axis=-1)
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(rows > 0, np.abs(det) / np.where(rows > 0, rows, 1.0), 0.0)
            bad = ~np.isfinite(det) | (ratio <= self.singular_tol)
            if np.any(bad):
                k = int(np.argmax(np.atleast_1d(bad)))
                val = float(np.atleast_1d(det)[k])
                tk = float(np.atleast_1d(np.broadcast_to(d.t, np.shape(det)))[k]) if np.ndim(det) else float(d.t)
                where = "" if np.ndim(det) == 0 else f" (row {k})"
                xk = np.atleast_2d(x)[k]
                raise self._singular_error(
                    f"the input transformation is singular at t = {tk:.6g}{where}: "
                    f"{plan.monitor} = {val:.3e} at the state {xk.tolist()}",
                    which=plan.monitor, value=val, t=tk, x=xk)
        if not np.all(np.isfinite(d.u)):
            k = int(np.argmax(~np.all(np.isfinite(np.atleast_2d(d.u)), axis=-1)))
            tk = float(np.ravel(d.t)[k if np.ndim(d.t) else 0])
            raise self._singular_error(
                f"the control is not finite at t = {tk:.6g}: a denominator of the linearizing "
                "transformation vanishes at this state", which="nonfinite", value=0.0, t=tk,
                x=np.atleast_2d(x)[k])
        self._check_conditions(d, x)
        if self._input_bound is not None:
            U = np.atleast_2d(d.u)
            over = np.any(np.abs(U) > self._input_bound, axis=-1)
            if np.any(over):
                k = int(np.argmax(over))
                i = int(np.argmax(np.abs(U[k]) / self._input_bound))
                tk = float(np.ravel(d.t)[k if np.ndim(d.t) else 0])
                raise self._singular_error(
                    f"the control u[{i}] = {U[k, i]:.3e} at t = {tk:.6g} exceeds input_bound = "
                    f"{self._input_bound[i]:.3e}: no vehicle applies it; the state is at a singular "
                    "condition", which="input_bound", value=float(U[k, i]), t=tk, x=np.atleast_2d(x)[k])

    def _check_conditions(self, d, x) -> None:
        """A subclass that knows its system's singular conditions refuses states near them
        (after the determinants, before the input bound); the generic law knows none."""

    def _evaluate(self, t: np.ndarray, x: np.ndarray) -> Diagnostics:
        if x.ndim == 1:
            return self._evaluate_one(float(t), x)
        with np.errstate(all="ignore"):
            return self._evaluate_batch(t, x)

    def _evaluate_one(self, t: float, x: np.ndarray) -> Diagnostics:
        comps = x.tolist()
        ref = reference_jet(self.reference, t, self._ref_order).tolist()
        vjets: list = [None] * len(self._F)
        u = np.zeros(self._n_inputs)
        xis, vs, betas, dets = [], [], [], []
        for plan in self._plans:
            sig = [ref[k][c] if kind == "ref" else vjets[c][k] for kind, c, k in plan.sources]
            try:
                out = plan.fn.scalar(*comps, *sig)
            except (ZeroDivisionError, OverflowError, ValueError) as exc:
                raise self._singular_error(
                    f"the input transformation is not defined at t = {t:.6g}, x = {comps}: "
                    f"{exc} (a denominator vanishes)", which=plan.monitor, value=0.0, t=t, x=x) from None
            pos, xi_layer = 0, []
            for j, r in enumerate(plan.degrees):
                xi = np.array(out[pos:pos + r], dtype=float)
                period = self._periodic.get(plan.first_output + j)
                if period is not None:
                    xi[0] = xi[0] - period * math.floor(xi[0] / period + 0.5)
                xi_layer.append(xi)
                pos += r
            m = plan.m
            beta = np.array(out[pos:pos + m * m], dtype=float).reshape(m, m)
            b = np.array(out[pos + m * m:pos + m * m + m], dtype=float)
            v = np.array([self._F[plan.first_output + j] @ xi for j, xi in enumerate(xi_layer)])
            for j, xi in enumerate(xi_layer):
                vjets[plan.first_output + j] = (self._vjet[plan.first_output + j] @ xi).tolist()
            if m == 1:
                det = beta[0, 0]
                if det == 0 or not math.isfinite(det):
                    raise self._singular_error(
                        f"{plan.monitor} = {det} at t = {t:.6g}, x = {comps}: the input "
                        "transformation is singular", which=plan.monitor, value=float(det), t=t, x=x)
                with np.errstate(over="ignore"):  # an overflow is refused as a non-finite u
                    sol = (v - b) / det
            else:
                det = float(np.linalg.det(beta))
                try:
                    sol = np.linalg.solve(beta, v - b)
                except np.linalg.LinAlgError:
                    sol = np.full(m, np.inf)
            u[list(plan.input_indices)] = sol
            xis.extend(xi_layer)
            vs.extend(v.tolist())
            betas.append(beta)
            dets.append(float(det))
        return Diagnostics(t=t, u=u, xi=tuple(xis), v=np.array(vs), betas=tuple(betas), dets=tuple(dets))

    def _evaluate_batch(self, t: np.ndarray, x: np.ndarray) -> Diagnostics:
        N = x.shape[0]
        comps = list(x.T)
        tb = np.broadcast_to(t, (N,))
        ref = reference_jet(self.reference, tb, self._ref_order)  # (N, K+1, 4)
        vjets: list = [None] * len(self._F)
        u = np.zeros((N, self._n_inputs))
        xis, vs, betas, dets = [], [], [], []
        for plan in self._plans:
            sig = [ref[:, k, c] if kind == "ref" else vjets[c][:, k] for kind, c, k in plan.sources]
            out = [np.broadcast_to(np.asarray(o, dtype=float), (N,)) for o in plan.fn.vector(*comps, *sig)]
            pos, xi_layer = 0, []
            for j, r in enumerate(plan.degrees):
                xi = np.stack(out[pos:pos + r], axis=-1)
                period = self._periodic.get(plan.first_output + j)
                if period is not None:
                    xi[:, 0] = xi[:, 0] - period * np.floor(xi[:, 0] / period + 0.5)
                xi_layer.append(xi)
                pos += r
            m = plan.m
            beta = np.stack(out[pos:pos + m * m], axis=-1).reshape(N, m, m)
            b = np.stack(out[pos + m * m:pos + m * m + m], axis=-1)
            v = np.stack([xi @ self._F[plan.first_output + j] for j, xi in enumerate(xi_layer)], axis=-1)
            for j, xi in enumerate(xi_layer):
                vjets[plan.first_output + j] = xi @ self._vjet[plan.first_output + j].T
            det = np.linalg.det(beta)
            regular = np.isfinite(det) & (det != 0)
            sol = np.full((N, m), np.inf)
            if np.any(regular):
                sol[regular] = np.linalg.solve(beta[regular], (v - b)[regular][..., None])[..., 0]
            u[:, list(plan.input_indices)] = sol
            xis.extend(xi_layer)
            vs.append(v)
            betas.append(beta)
            dets.append(det)
        return Diagnostics(t=tb.copy(), u=u, xi=tuple(xis), v=np.concatenate(vs, axis=-1),
                           betas=tuple(betas), dets=tuple(dets))


_LAW_CACHE: dict = {}
_WARNED: set = set()


def _warn_once(message: str) -> None:
    if message not in _WARNED:
        _WARNED.add(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def _version() -> str:
    return __version__


def _law_data(lin: Linearization) -> dict:
    """The numeric side of a linearization as plain data (JSON-serializable): per layer the
    generated Python source, its arguments and where each signal argument comes from. The
    generated code depends on the linearization only (gains enter numerically), so it is made
    once per Linearization object in a process, and stored in the on-disk cache."""
    hit = _LAW_CACHE.get(id(lin))
    if hit is not None and hit[0] is lin:
        return hit[1]
    vnames = [v for layer in lin.layers for v in layer.virtual_inputs]
    layers, j0 = [], 0
    for li, layer in enumerate(lin.layers):
        exprs = [e for chain in layer.xi for e in chain]
        exprs += [e for row in layer.beta for e in row]
        exprs += list(layer.b)
        sigs = sorted({s for e in exprs for s in se.sympify(e).free_symbols if parse_signal(s)},
                      key=lambda s: parse_signal(s))
        sources = []
        for s in sigs:
            name, k = parse_signal(s)
            if name in FLAT_OUTPUT_NAMES:
                sources.append(["ref", FLAT_OUTPUT_NAMES.index(name), k])
            elif name in vnames[:j0]:
                sources.append(["v", vnames.index(name), k])
            else:
                raise InvalidInputError(
                    f"signal {name!r} in {layer.name} is neither a reference column "
                    f"{FLAT_OUTPUT_NAMES} nor the virtual input of an earlier layer"
                )
        fn = generate_python(exprs, list(lin.system.states) + sigs, name=f"layer{li + 1}")
        m = len(layer.input_indices)
        layers.append({"name": layer.name, "inputs": list(layer.inputs),
                       "input_indices": list(layer.input_indices),
                       "output_names": list(layer.output_names),
                       "virtual_inputs": list(layer.virtual_inputs),
                       "degrees": list(layer.relative_degrees), "m": m, "first": j0,
                       "monitor": _layer_monitor_name(li, m), "fn_name": fn.name,
                       "arg_names": list(fn.arg_names), "n_outputs": fn.n_outputs,
                       "n_operations": fn.n_operations, "source": fn.source, "sources": sources})
        j0 += len(layer.relative_degrees)
    law = {"n_states": len(lin.system.states), "n_inputs": len(lin.system.inputs),
           "state_names": [str(s) for s in lin.system.states], "input_names": list(lin.system.inputs),
           "signal_orders": dict(lin.signal_orders), "dimension": lin.dimension, "layers": layers}
    _LAW_CACHE[id(lin)] = (lin, law)
    return law


_PLANS_CACHE: dict = {}


def _plans_from_law(law: dict) -> tuple:
    key = id(law)
    hit = _PLANS_CACHE.get(key)
    if hit is not None and hit[0] is law:
        return hit[1]
    plans = []
    for layer in law["layers"]:
        fn = compile_python(layer["source"], layer["fn_name"], layer["arg_names"], layer["n_outputs"],
                            layer["n_operations"])
        plans.append(_LayerPlan(fn=fn, sources=tuple(tuple(s) for s in layer["sources"]),
                                degrees=tuple(layer["degrees"]), m=layer["m"],
                                input_indices=tuple(layer["input_indices"]),
                                first_output=layer["first"], monitor=layer["monitor"]))
    plans = tuple(plans)
    _PLANS_CACHE[key] = (law, plans)
    return plans
