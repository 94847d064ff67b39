"""The two evaluators of a :class:`~hierlin.control.linearizing.LinearizingController`, one per
backend, with the same methods: each answers a call or returns None, and the controller then
takes its general path (the generated Python, which also explains a refusal). So no method of
the controller asks which backend it has.

* :class:`PythonEvaluator` — the Python backend: it never answers (the generated Python is the
  general path itself).
* :class:`KernelEvaluator` — the compiled kernel (:mod:`hierlin.codegen.build`) with its ctx
  (:func:`hierlin.codegen.abi.pack_ctx`): the reference's C form, the state checks, the gains.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from hierlin.codegen.abi import pack_ctx
from hierlin.references.base import reference_jet

__all__ = ["FastDiagnostics", "PythonEvaluator", "KernelEvaluator"]


@dataclass(frozen=True)
class FastDiagnostics:
    """What the compiled kernel returns for a loop: t, u, the determinants and v; ``zdd``, the
    reference's z_d''(t) where the law has it at hand (the robust law's C; None: the monitors
    evaluate the reference)."""

    t: float
    u: np.ndarray
    dets: tuple
    v: np.ndarray
    zdd: float | None = None


class PythonEvaluator:
    """The Python backend: every call goes the general path."""

    backend = "python"
    operations = None

    def handle(self):
        return None

    def call(self, t, x):
        return None

    def unchecked(self, t, x, out=None):
        return None

    def fast(self, t, x):
        return None

    def batch(self, t, x, *, check: bool, full: bool = False):
        return None


class KernelEvaluator(PythonEvaluator):
    """The compiled kernel of a law.

    Parameters
    ----------
    module : module
        The built extension (``control``, ``control_batch``, ``simulate``).
    reference : Reference
        Its C form goes into the ctx; without one (None) the jet is computed in Python and
        passed on every call.
    state_checks : dict
        ``{"unit": [(start, length)], "ortho": [(a, b)], "tol": float}``.
    P, F : numpy.ndarray
        The packed eq. (13) matrices and gain rows.
    u_max : array_like, optional
        Bound on |u_i| (the controller's ``input_bound``); a larger input is refused.
    n_inputs, n_layers, n_outputs, dimension, ref_order : int
        Sizes of the law.
    """

    backend = "compiled"

    def __init__(self, module, reference, state_checks, P, F, *, n_inputs, n_layers, n_outputs,
                 dimension, ref_order, u_max=None):
        form = reference.c_form()
        self.module = module
        self.reference = reference
        self.ctx = pack_ctx(form, state_checks, P, F, u_max)
        self.ref_kind = 0 if form is None else int(form[0])
        self.n_inputs, self.n_layers, self.n_outputs = n_inputs, n_layers, n_outputs
        self.dimension, self.ref_order = dimension, ref_order
        self.scratch = np.empty(n_layers)  # determinants of the fast paths (discarded)
        self.nthreads = max(1, min(os.cpu_count() or 1, 8))
        self.operations = int(getattr(module, "N_OPERATIONS", -1))
        self._control = module.control          # the hot paths look these up once
        self._in_c = self.ref_kind != 0
        # the same memory as memoryviews: a memoryview hands out its buffer without numpy's
        # export, per array and call (a share of the unchecked call benchmarks/run.py times)
        self._ctx_view, self._scratch_view = memoryview(self.ctx), memoryview(self.scratch)
        if self._in_c:
            self.unchecked = self._unchecked_bound()

    def _unchecked_bound(self):
        """:meth:`unchecked` for a reference with a C form, its attribute lookups done once
        (locals of a closure: fewer lookups in the unchecked call benchmarks/run.py times)."""
        control, scratch, ctx = self._control, self._scratch_view, self._ctx_view

        def unchecked(t, x, out=None):
            r = control(t, x, out, scratch, ctx, 0, None)
            if out is None:  # the new u, or the status of a refusal
                return None if type(r) is int else r
            return out if r == 0 else None

        unchecked.__doc__ = KernelEvaluator.unchecked.__doc__
        return unchecked

    def handle(self):
        """(module, ctx) for the compiled closed loop."""
        return self.module, self.ctx

    def _jet(self, t):
        if self.ref_kind:
            return None
        return np.ascontiguousarray(reference_jet(self.reference, t, self.ref_order))

    def call(self, t, x):
        """u with the kernel's own state checks, or None (not a plain float64 state, or refused)."""
        if type(x) is not np.ndarray or x.dtype != np.float64 or not x.flags.c_contiguous:
            return None
        if x.ndim == 1:
            if type(t) is not float and (not isinstance(t, (float, int)) or isinstance(t, bool)
                                         or abs(t) > 2 ** 1023):
                return None  # the general path checks it (and says why)
            if not math.isfinite(t):
                return None
            # u None: the extension allocates u and returns it, or returns the refusal's status
            u = self._control(float(t), x, None, self._scratch_view, self._ctx_view, 1,
                              None if self._in_c else self._jet(t))
            return None if type(u) is int else u
        if x.ndim == 2:
            return self.batch(t, x, check=True)
        return None

    def unchecked(self, t, x, out=None):
        """u without state checks (into ``out`` when given: the extension checks its buffer and
        raises TypeError, ValueError or BufferError), or None where the kernel refuses (``out`` untouched)."""
        r = self._control(t, x, out, self._scratch_view, self._ctx_view, 0, None if self._in_c else self._jet(t))
        if out is None:  # the new u, or the status of a refusal
            return None if type(r) is int else r
        return out if r == 0 else None

    def fast(self, t, x):
        """FastDiagnostics (u, dets, v), or None where the kernel refuses."""
        u = np.empty(self.n_inputs)
        dets = np.empty(self.n_layers)
        v = np.empty(self.n_outputs)
        rc = self.module.control(t, x, u, dets, self.ctx, 0, self._jet(t), v)
        return FastDiagnostics(t=t, u=u, dets=tuple(dets.tolist()), v=v) if rc == 0 else None

    def batch(self, t, x, *, check: bool, full: bool = False):
        """U for a batch (``full``: (U, D, XI)), or None where the kernel refuses a row."""
        try:
            tb = np.ascontiguousarray(np.asarray(t, dtype=float).reshape(-1))
        except (TypeError, ValueError):
            return None
        N = x.shape[0]
        if tb.size not in (1, N) or not np.all(np.isfinite(tb)):
            return None
        U = np.empty((N, self.n_inputs))
        D = np.empty((N, self.n_layers))
        XI = np.empty((N, self.dimension)) if full else None
        if N == 0:  # the extension asks for at least one state; an empty batch has nothing to do
            return (U, D, XI) if full else U
        ref = None if self.ref_kind else self._jet(np.broadcast_to(tb, (N,)))
        rc, _ = self.module.control_batch(tb, x, U, D, self.ctx, int(check), self.nthreads, ref, XI)
        if rc != 0:
            return None
        return (U, D, XI) if full else U
