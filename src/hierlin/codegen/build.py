"""Compiled controller kernels: generated C, built with the system C compiler into a small
CPython extension, cached on disk.

What is compiled: the whole control law (reference jet for Saddle/Hover, every layer's
expressions, eq. 13, the numeric solve of beta), the manifold checks, a batched loop over
states (OpenMP over the cores), the model's vector fields (generated from the same symbolic
system) and a DOP853 integrator (SciPy's coefficients) for the fast closed loop.

Cache: ``$HIERLIN_CACHE_DIR``, else ``$XDG_CACHE_HOME/hierlin``, else ``~/.cache/hierlin``.
An entry is keyed by a SHA-256 of everything that changes the expressions or the binary
(package version, model and parameters, layer outputs, compiler and flags, Python version,
platform); it holds the extension, the generated Python of the fallback path and a metadata
file with the content hash of the extension. Entries are written to a temporary name and
renamed into place (concurrent processes race harmlessly), and an entry whose metadata or
checksum does not match is rebuilt, never trusted.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import warnings
from pathlib import Path

import numpy as np

from hierlin.errors import HierlinError

__all__ = ["cache_dir", "reference_kind", "build_extension", "compiler_available", "lookup"]

CFLAGS = ["-O2", "-march=native", "-fno-math-errno", "-fPIC", "-shared", "-fopenmp", "-std=c99",
          "-Wno-unused-variable", "-Wno-unused-function"]


def cache_dir() -> Path:
    """Where compiled kernels live (see the module docstring)."""
    env = os.environ.get("HIERLIN_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "hierlin"


def compiler() -> str | None:
    """The C compiler: $CC when set (and only it), else Python's configured one, cc or gcc."""
    env = os.environ.get("CC")
    if env:
        return shutil.which(env.split()[0])
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    return shutil.which(cc) or shutil.which("cc") or shutil.which("gcc")


def compiler_available() -> bool:
    return compiler() is not None


def reference_kind(reference) -> tuple[int, np.ndarray]:
    """(kind, parameters) of a reference the C code evaluates itself: 1 Saddle, 2 Hover;
    (0, []) for any other (its jet is then computed in Python and passed in)."""
    from hierlin.references.base import Hover, Saddle

    if type(reference) is Saddle:
        return 1, np.array([reference.period, reference.radius, reference.amplitude, reference.offset])
    if type(reference) is Hover:
        return 2, np.array([*reference.position, reference.yaw])
    return 0, np.zeros(4)


_GLUE = r"""
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>
#include <unistd.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#define NX @NX@
#define NU @NU@
#define NL @NL@
#define KREF @KREF@
#define NOUT @NOUT@
#define LANES @LANES@
#define NXI @NXI@

@KERNEL@

@BATCHKERNEL@

@REFERENCE@

@DYNAMICS@

/* ctx: [kind, rp0..rp3, tol, n_unit, (start, len)*, n_ortho, (a, b)*, P..., F...] with the
   offsets of P and F given by the Python side as the last two entries of the header */
typedef struct { int kind; const double *rp; double tol; int nunit; const double *unit;
                 int northo; const double *ortho; const double *P; const double *F; } ctx_t;

static void parse_ctx(const double *c, ctx_t *s)
{
    int o = 0;
    s->kind = (int)c[o++]; s->rp = c + o; o += 4; s->tol = c[o++];
    s->nunit = (int)c[o++]; s->unit = c + o; o += 2 * s->nunit;
    s->northo = (int)c[o++]; s->ortho = c + o; o += 2 * s->northo;
    s->P = c + (int)c[o]; s->F = c + (int)c[o + 1];
}

static int check_state(const double *x, const ctx_t *s)
{
    int i, k;
    double acc = 0.0;
    for (i = 0; i < NX; i++) acc += 0.0 * x[i];   /* NaN iff some entry is NaN or infinite */
    if (acc != 0.0) return -1;
    for (k = 0; k < s->nunit; k++) {
        int a = (int)s->unit[2 * k], n = (int)s->unit[2 * k + 1];
        double q = 0.0;
        for (i = 0; i < n; i++) q += x[a + i] * x[a + i];
        /* | sqrt(q) - 1 | <= tol without the square root */
        if (!(q >= (1.0 - s->tol) * (1.0 - s->tol) && q <= (1.0 + s->tol) * (1.0 + s->tol))) return -(10 + k);
    }
    for (k = 0; k < s->northo; k++) {
        int a = (int)s->ortho[2 * k], b = (int)s->ortho[2 * k + 1];
        double d = x[a] * x[b] + x[a + 1] * x[b + 1] + x[a + 2] * x[b + 2];
        double nb = sqrt(x[b] * x[b] + x[b + 1] * x[b + 1] + x[b + 2] * x[b + 2]);
        if (fabs(d) > s->tol * (1.0 + nb)) return -(20 + k);
    }
    return 0;
}

static int control_one(double t, const double *x, const double *refin, const ctx_t *s,
                       double *u, double *dets, int check, double *xi, double *v)
{
    double ref[4 * (KREF + 1)];
    if (check) { int c = check_state(x, s); if (c) return c; }
    if (refin) memcpy(ref, refin, sizeof ref); else hl_reference(s->kind, s->rp, t, KREF, ref);
    return hl_kernel(x, ref, s->P, s->F, u, dets, xi, v);
}

static int getbuf(PyObject *o, Py_buffer *b, int writable, Py_ssize_t n, const char *name)
{
    if (PyObject_GetBuffer(o, b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return -1;
    if (b->itemsize != 8 || !b->format || strcmp(b->format, "d") != 0 || b->len < n * 8) {
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous float64 buffer of at least %zd items", name, n);
        PyBuffer_Release(b);
        return -1;
    }
    return 0;
}

/* control(t, x, u, dets, ctx, check[, ref[, v]]) -> status */
static PyObject *py_control(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer bx, bu, bd, bc, br, bv;
    ctx_t s;
    double t;
    int check, rc, have_ref = 0, have_v = 0;
    if (nargs < 6) { PyErr_SetString(PyExc_TypeError, "control: 6 or 7 arguments"); return NULL; }
    t = PyFloat_AsDouble(args[0]);
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    check = (int)PyLong_AsLong(args[5]);
    if (getbuf(args[1], &bx, 0, NX, "x")) return NULL;
    if (getbuf(args[2], &bu, 1, NU, "u")) { PyBuffer_Release(&bx); return NULL; }
    if (getbuf(args[3], &bd, 1, NL, "dets")) { PyBuffer_Release(&bx); PyBuffer_Release(&bu); return NULL; }
    if (getbuf(args[4], &bc, 0, 1, "ctx")) { PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bd); return NULL; }
    if (nargs > 6 && args[6] != Py_None) {
        if (getbuf(args[6], &br, 0, 4 * (KREF + 1), "ref")) { PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bd); PyBuffer_Release(&bc); return NULL; }
        have_ref = 1;
    }
    if (nargs > 7 && args[7] != Py_None) {
        if (getbuf(args[7], &bv, 1, NOUT, "v")) { PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bd); PyBuffer_Release(&bc); if (have_ref) PyBuffer_Release(&br); return NULL; }
        have_v = 1;
    }
    parse_ctx((const double *)bc.buf, &s);
    rc = control_one(t, (const double *)bx.buf, have_ref ? (const double *)br.buf : NULL, &s,
                     (double *)bu.buf, (double *)bd.buf, check, NULL, have_v ? (double *)bv.buf : NULL);
    PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bd); PyBuffer_Release(&bc);
    if (have_ref) PyBuffer_Release(&br);
    if (have_v) PyBuffer_Release(&bv);
    return PyLong_FromLong(rc);
}

/* The process whose OpenMP threads run the batches. libgomp is not fork-safe: in a child forked
   after the parent ran a parallel region (a process pool, for instance) a parallel region hangs,
   so a forked child runs its batches serially (its parallelism is the pool's). */
static long omp_owner = 0;

/* One block of LANES states of a batch: returns the status of its first failing row (and the
   row), 0 when all succeed. Padding lanes repeat the block's last state. */
static int batch_block(Py_ssize_t blk, Py_ssize_t N, Py_ssize_t nt, const double *T, const double *X,
                       const double *R, double *U, double *D, double *XIO, const ctx_t *s, int check,
                       Py_ssize_t *row)
{
    const double *xs[LANES], *refs[LANES];
    double *us[LANES], *ds[LANES], *xis[LANES];
    double refbuf[LANES][4 * (KREF + 1)], ujunk[LANES][NU], djunk[LANES][NL], xijunk[LANES][NXI];
    int rc[LANES], l;
    Py_ssize_t i0 = blk * LANES, nl = N - i0 < LANES ? N - i0 : LANES;
    for (l = 0; l < LANES; l++) {
        Py_ssize_t i = i0 + (l < nl ? l : nl - 1);
        xs[l] = X + i * NX;
        if (R) refs[l] = R + i * 4 * (KREF + 1);
        else { hl_reference(s->kind, s->rp, nt == 1 ? T[0] : T[i], KREF, refbuf[l]); refs[l] = refbuf[l]; }
        us[l] = l < nl ? U + i * NU : ujunk[l];
        ds[l] = l < nl ? D + i * NL : djunk[l];
        xis[l] = (XIO && l < nl) ? XIO + i * NXI : xijunk[l];
        rc[l] = (check && l < nl) ? check_state(xs[l], s) : 0;
    }
    hl_kernel_lanes(xs, refs, s->P, s->F, us, ds, rc, XIO ? xis : NULL);
    for (l = 0; l < nl; l++) if (rc[l]) { *row = i0 + l; return rc[l]; }
    return 0;
}

/* control_batch(t, X, U, D, ctx, check, nthreads[, REF[, XI]]) -> (status, row) of the first failure */
static PyObject *py_control_batch(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer bt, bx, bu, bd, bc, br, bxi;
    ctx_t s;
    Py_ssize_t N, nt, i;
    int check, nthreads, have_ref = 0, have_xi = 0, first_rc = 0;
    Py_ssize_t first_row = -1;
    if (nargs < 7) { PyErr_SetString(PyExc_TypeError, "control_batch: 7 or 8 arguments"); return NULL; }
    if (getbuf(args[0], &bt, 0, 1, "t")) return NULL;
    if (getbuf(args[1], &bx, 0, NX, "X")) { PyBuffer_Release(&bt); return NULL; }
    N = bx.len / (8 * NX);
    nt = bt.len / 8;
    if (getbuf(args[2], &bu, 1, N * NU, "U")) { PyBuffer_Release(&bt); PyBuffer_Release(&bx); return NULL; }
    if (getbuf(args[3], &bd, 1, N * NL, "D")) { PyBuffer_Release(&bt); PyBuffer_Release(&bx); PyBuffer_Release(&bu); return NULL; }
    if (getbuf(args[4], &bc, 0, 1, "ctx")) { PyBuffer_Release(&bt); PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bd); return NULL; }
    check = (int)PyLong_AsLong(args[5]);
    nthreads = (int)PyLong_AsLong(args[6]);
    if (nargs > 7 && args[7] != Py_None) {
        if (getbuf(args[7], &br, 0, N * 4 * (KREF + 1), "REF")) { PyBuffer_Release(&bt); PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bd); PyBuffer_Release(&bc); return NULL; }
        have_ref = 1;
    }
    if (nargs > 8 && args[8] != Py_None) {
        if (getbuf(args[8], &bxi, 1, N * NXI, "XI")) { PyBuffer_Release(&bt); PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bd); PyBuffer_Release(&bc); if (have_ref) PyBuffer_Release(&br); return NULL; }
        have_xi = 1;
    }
    parse_ctx((const double *)bc.buf, &s);
    {
        const double *T = (const double *)bt.buf, *X = (const double *)bx.buf;
        const double *R = have_ref ? (const double *)br.buf : NULL;
        double *U = (double *)bu.buf, *D = (double *)bd.buf;
        double *XIO = have_xi ? (double *)bxi.buf : NULL;
        Py_ssize_t nblocks = (N + LANES - 1) / LANES, blk;
        int parallel = nthreads > 1 && N > 64;
        if (parallel) {
            long me = (long)getpid();
            if (!omp_owner) omp_owner = me;
            else if (omp_owner != me) parallel = 0;
        }
        Py_BEGIN_ALLOW_THREADS
        if (parallel) {
            #pragma omp parallel for schedule(static) num_threads(nthreads)
            for (blk = 0; blk < nblocks; blk++) {
                Py_ssize_t r = -1;
                int c = batch_block(blk, N, nt, T, X, R, U, D, XIO, &s, check, &r);
                if (c) {
                    #pragma omp critical
                    { if (first_row < 0 || r < first_row) { first_row = r; first_rc = c; } }
                }
            }
        } else {
            for (blk = 0; blk < nblocks; blk++) {
                Py_ssize_t r = -1;
                int c = batch_block(blk, N, nt, T, X, R, U, D, XIO, &s, check, &r);
                if (c && (first_row < 0 || r < first_row)) { first_row = r; first_rc = c; }
            }
        }
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&bt); PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bd); PyBuffer_Release(&bc);
    if (have_ref) PyBuffer_Release(&br);
    if (have_xi) PyBuffer_Release(&bxi);
    return Py_BuildValue("(in)", first_rc, first_row);
}

/* ---------------- closed loop: DOP853 (Hairer's coefficients, as in SciPy) ---------------- */
@DOPCOEF@

static int closed_rhs(double t, const double *x, const ctx_t *s, double *xdot, double *u, double *dets)
{
    int rc = control_one(t, x, NULL, s, u, dets, 0, NULL, NULL);
    if (rc) return rc;
    hl_dynamics(x, u, xdot);
    return 0;
}

static double scaled_sq(const double *e, const double *y0, const double *y1, double rtol, double atol)
{
    double acc = 0.0; int i;
    for (i = 0; i < NX; i++) {
        double sc = atol + rtol * fmax(fabs(y0[i]), fabs(y1[i]));
        acc += (e[i] / sc) * (e[i] / sc);
    }
    return acc;
}

/* simulate(x0, t_end, rtol, atol, max_step, h0, ctx, T_out, X_out, cap, margin) ->
   (status, n_saved, n_steps, n_rhs, t_stop)
   status: 0 completed; l + 1 layer l singular (kernel); 50 + l det of layer l changed sign or
   fell below margin times its initial value; 90 step size collapsed; 91 output buffer full;
   100 + l non-finite */
static PyObject *py_simulate(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer bx0, bc, bt, bX;
    ctx_t s;
    double t_end, rtol, atol, max_step, h, margin, t = 0.0;
    int rejected = 0;
    Py_ssize_t cap, nsaved = 0;
    long nsteps = 0, nrhs = 0;
    int status = 0, i, j, k, rc;
    double y[NX], ynew[NX], K[16][NX], tmp[NX], err3[NX], err5[NX], u[NU], d0[NL], dcur[NL];
    if (nargs != 11) { PyErr_SetString(PyExc_TypeError, "simulate: 11 arguments"); return NULL; }
    if (getbuf(args[0], &bx0, 0, NX, "x0")) return NULL;
    t_end = PyFloat_AsDouble(args[1]); rtol = PyFloat_AsDouble(args[2]); atol = PyFloat_AsDouble(args[3]);
    max_step = PyFloat_AsDouble(args[4]); h = PyFloat_AsDouble(args[5]);
    if (getbuf(args[6], &bc, 0, 1, "ctx")) { PyBuffer_Release(&bx0); return NULL; }
    cap = PyLong_AsSsize_t(args[9]);
    margin = PyFloat_AsDouble(args[10]);
    if (getbuf(args[7], &bt, 1, cap, "T_out")) { PyBuffer_Release(&bx0); PyBuffer_Release(&bc); return NULL; }
    if (getbuf(args[8], &bX, 1, cap * NX, "X_out")) { PyBuffer_Release(&bx0); PyBuffer_Release(&bc); PyBuffer_Release(&bt); return NULL; }
    parse_ctx((const double *)bc.buf, &s);
    memcpy(y, bx0.buf, sizeof y);
    {
        double *TO = (double *)bt.buf, *XO = (double *)bX.buf;
        Py_BEGIN_ALLOW_THREADS
        rc = closed_rhs(t, y, &s, K[0], u, d0); nrhs++;
        if (rc) status = rc;
        TO[0] = t; memcpy(XO, y, sizeof y); nsaved = 1;
        while (!status && t < t_end) {
            double hh = fmin(h, t_end - t), errn, err5n, err3n, denom, fac;
            int fail = 0;
            if (hh < 10.0 * 2.220446049250313e-16 * fmax(1.0, fabs(t))) { status = 90; break; }
            for (k = 1; k < 12 && !fail; k++) {
                for (i = 0; i < NX; i++) { double acc = 0.0; for (j = 0; j < k; j++) acc += DOP_A[k][j] * K[j][i]; tmp[i] = y[i] + hh * acc; }
                rc = closed_rhs(t + DOP_C[k] * hh, tmp, &s, K[k], u, dcur); nrhs++;
                if (rc) fail = rc;
            }
            if (!fail) {
                for (i = 0; i < NX; i++) { double acc = 0.0; for (j = 0; j < 12; j++) acc += DOP_B[j] * K[j][i]; ynew[i] = y[i] + hh * acc; }
                rc = closed_rhs(t + hh, ynew, &s, K[12], u, dcur); nrhs++;
                if (rc) fail = rc;
            }
            if (fail) { h = 0.5 * hh; if (h < 1e-12 * t_end) { status = fail; } continue; }
            for (i = 0; i < NX; i++) {
                double a3 = 0.0, a5 = 0.0;
                for (j = 0; j < 13; j++) { a3 += DOP_E3[j] * K[j][i]; a5 += DOP_E5[j] * K[j][i]; }
                err3[i] = a3; err5[i] = a5;
            }
            /* SciPy's DOP853 error norm: |h| ‖e5‖² / sqrt((‖e5‖² + 0.01 ‖e3‖²) n) */
            err5n = scaled_sq(err5, y, ynew, rtol, atol);
            err3n = scaled_sq(err3, y, ynew, rtol, atol);
            denom = err5n + 0.01 * err3n;
            errn = (err5n == 0.0 && err3n == 0.0) ? 0.0 : fabs(hh) * err5n / sqrt(denom * NX);
            if (errn < 1.0) {
                fac = errn == 0.0 ? 10.0 : fmin(10.0, 0.9 * pow(errn, -1.0 / 8.0));
                if (rejected) fac = fmin(1.0, fac);
                rejected = 0;
                /* monitors: sign change or fall below margin of each layer determinant */
                for (k = 0; k < NL; k++) {
                    if (dcur[k] * d0[k] <= 0.0 || fabs(dcur[k]) < margin * fabs(d0[k])) { status = 50 + k; }
                }
                t += hh; memcpy(y, ynew, sizeof y); memcpy(K[0], K[12], sizeof K[0]);
                nsteps++;
                if (nsaved < cap) { TO[nsaved] = t; memcpy(XO + nsaved * NX, y, sizeof y); nsaved++; }
                else { status = 91; }
                h = fmin(hh * fac, max_step);
            } else {
                h = hh * fmax(0.2, 0.9 * pow(errn, -1.0 / 8.0));
                rejected = 1;
            }
        }
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&bx0); PyBuffer_Release(&bc); PyBuffer_Release(&bt); PyBuffer_Release(&bX);
    return Py_BuildValue("(inlld)", status, nsaved, nsteps, nrhs, t);
}

static PyMethodDef methods[] = {
    {"control", (PyCFunction)(void (*)(void))py_control, METH_FASTCALL, "u = k(t, x)"},
    {"control_batch", (PyCFunction)(void (*)(void))py_control_batch, METH_FASTCALL, "batched u = k(t, x)"},
    {"simulate", (PyCFunction)(void (*)(void))py_simulate, METH_FASTCALL, "DOP853 closed loop"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "@MODNAME@", NULL, -1, methods};

PyMODINIT_FUNC PyInit_@MODNAME@(void)
{
    PyObject *m = PyModule_Create(&moddef);
    if (m && PyModule_AddIntConstant(m, "N_OPERATIONS", @NOPS@) < 0) { Py_DECREF(m); return NULL; }
    return m;
}
"""


def _dop_coefficients() -> str:
    """SciPy's DOP853 tableau (Hairer's coefficients) as C constants."""
    from scipy.integrate._ivp import dop853_coefficients as c

    rows = ",\n".join("{" + ", ".join(repr(float(v)) for v in row) + "}" for row in c.A[:12, :12])
    vec = lambda name, v: (f"static const double {name}[{len(v)}] = {{"
                           + ", ".join(repr(float(x)) for x in v) + "};")
    return (f"static const double DOP_A[12][12] = {{\n{rows}}};\n" + vec("DOP_B", c.B) + "\n"
            + vec("DOP_C", c.C[:12]) + "\n" + vec("DOP_E3", c.E3) + "\n" + vec("DOP_E5", c.E5) + "\n")


def dynamics_c_source(system, n_inputs: int) -> str:
    """C of ``hl_dynamics(x, u, xdot)`` = f0(x) + sum_i g_i(x) u_i from the symbolic system
    (printed like the kernel, :func:`hierlin.codegen.c_kernel._c`)."""
    import symengine as se

    from hierlin.codegen.c_kernel import SYMBOL_PREFIX, _c

    us = [se.Symbol(f"u_in{i}") for i in range(n_inputs)]
    exprs = [d + sum((g[k] * us[i] for i, g in enumerate(system.fields) if g[k] != 0), se.Integer(0))
             for k, d in enumerate(system.drift)]
    rep, red = se.cse(exprs)
    lines = ["static void hl_dynamics(const double *restrict x, const double *restrict u, double *restrict xdot)", "{",
             f"    double w[{max(1, len(rep))}];", "    (void)w;"]
    lines += [f"    const double {SYMBOL_PREFIX}{s} = x[{i}];" for i, s in enumerate(system.states)]
    lines += [f"    const double {SYMBOL_PREFIX}{s} = u[{i}];" for i, s in enumerate(us)]
    lines += [f"    w[{str(s)[1:]}] = {_c(e)};" for s, e in rep]
    lines += [f"    xdot[{i}] = {_c(e)};" for i, e in enumerate(red)]
    lines.append("}")
    return "\n".join(lines) + "\n"


def extension_source(spec, system, modname: str) -> str:
    from hierlin.codegen.c_kernel import LANES, batch_kernel_source, kernel_source, reference_c_source

    src = _GLUE
    for key, val in (("@NX@", str(spec.n_states)), ("@NU@", str(spec.n_inputs)),
                     ("@NL@", str(len(spec.layers))), ("@KREF@", str(spec.ref_order)), ("@NOUT@", str(spec.n_outputs)),
                     ("@KERNEL@", kernel_source(spec)), ("@BATCHKERNEL@", batch_kernel_source(spec)),
                     ("@LANES@", str(LANES)), ("@NOPS@", str(spec.n_operations)),
                     ("@NXI@", str(spec.n_xi)), ("@REFERENCE@", reference_c_source()),
                     ("@DYNAMICS@", dynamics_c_source(system, spec.n_inputs)),
                     ("@DOPCOEF@", _dop_coefficients()), ("@MODNAME@", modname)):
        src = src.replace(key, val)
    return src


def _cpu_flags() -> str:
    """The CPU's instruction-set flags (the kernels are built with -march=native, so a cache
    shared between machines, e.g. a home directory on a cluster, must not hand one CPU's
    kernel to another)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(("flags", "Features")):
                    return hashlib.sha256(line.encode()).hexdigest()[:16]
    except OSError:
        pass
    return platform.processor()


def cache_key(parts: dict) -> str:
    from hierlin.codegen.c_kernel import KERNEL_REVISION, taylor_enabled

    full = dict(parts)
    full.update(python=sys.version, platform=platform.platform(), machine=platform.machine(),
                cflags=CFLAGS, cpu=_cpu_flags(), kernel=KERNEL_REVISION, taylor=taylor_enabled())
    return hashlib.sha256(json.dumps(full, sort_keys=True, default=str).encode()).hexdigest()[:24]


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _load_module(path: Path, modname: str):
    loader = importlib.machinery.ExtensionFileLoader(modname, str(path))
    spec = importlib.util.spec_from_file_location(modname, str(path), loader=loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def _paths(key: str):
    modname = f"_hierlin_{key}"
    entry = cache_dir() / key
    so = entry / (modname + (sysconfig.get_config_var("EXT_SUFFIX") or ".so"))
    return modname, entry, so, entry / "meta.json"


_LOADED: dict = {}


def lookup(key: str):
    """(module, meta) for a valid cache entry, else None; a corrupt or stale entry is removed
    (with a warning) so that it is rebuilt."""
    if key in _LOADED:
        return _LOADED[key]
    modname, entry, so, meta_path = _paths(key)
    if not entry.exists():
        return None
    try:
        meta = json.loads(meta_path.read_text())
        if meta.get("key") == key and meta.get("sha256") == _sha256_file(so):
            _LOADED[key] = (_load_module(so, modname), meta)
            return _LOADED[key]
    except (OSError, ValueError, ImportError):
        pass
    warnings.warn(f"hierlin: cache entry {entry} is corrupt or stale; rebuilding it", RuntimeWarning)
    shutil.rmtree(entry, ignore_errors=True)
    return None


def build_extension(key: str, make_source, *, extra_meta: dict | None = None):
    """Load the extension for ``key`` from the cache or build it.

    Parameters
    ----------
    key : str
        Cache key (see :func:`cache_key`).
    make_source : callable
        ``modname -> C source``; only called on a miss.
    extra_meta : dict, optional
        Stored beside the binary and returned on a hit (e.g. the generated Python sources).

    Returns
    -------
    (module, meta) : the loaded extension and the stored metadata.
    """
    cc = compiler()
    if cc is None:
        raise HierlinError("no C compiler found (set CC); the compiled backend is unavailable")
    hit = lookup(key)
    if hit is not None:
        return hit
    root = cache_dir()
    modname, entry, so, meta_path = _paths(key)
    root.mkdir(parents=True, exist_ok=True)
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{key}.", dir=root))
    try:
        src = tmpdir / f"{modname}.c"
        src.write_text(make_source(modname))
        out = tmpdir / so.name
        inc = sysconfig.get_paths()["include"]
        cmd = [cc, *CFLAGS, f"-I{inc}", str(src), "-o", str(out), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise HierlinError(f"compiling the controller kernel failed ({' '.join(cmd)}):\n{proc.stderr[-2000:]}")
        meta = {"key": key, "sha256": _sha256_file(out), "modname": modname, **(extra_meta or {})}
        (tmpdir / "meta.json").write_text(json.dumps(meta))
        staged = root / f".{key}.ready.{os.getpid()}"
        os.replace(tmpdir, staged)
        # Another process may have finished first: a valid entry is never replaced (a process
        # may be loading it); lookup() removes an invalid one, so the rename below only meets
        # an entry that appeared in between, and then that one is used.
        hit = lookup(key)
        if hit is not None:
            shutil.rmtree(staged, ignore_errors=True)
            return hit
        try:
            os.replace(staged, entry)
        except OSError:
            shutil.rmtree(staged, ignore_errors=True)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    hit = lookup(key)
    if hit is None:
        raise HierlinError(f"cache entry {entry} could not be loaded after building it")
    return hit
