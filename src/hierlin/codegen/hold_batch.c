/* The quad-load plant held over one control period for many states at once
   (hierlin/codegen/hold_batch_kernel.py fills in the placeholders), for the vectorized
   Gymnasium environment (hierlin/envs.py, QuadLoadVectorEnv):
   hold_batch(X, U, T0, SPAN, NSUB, fctx, rtab, OUT, CODES, nthreads), row i the RK4 substeps
   of hold.c's hold(X[i], U[i], T0[i], SPAN[i], NSUB[i], fctx, rtab, OUT[i]) -- the same plant.c
   fl_hold with the same plant, so every row is the single hold's state bit for bit. Rows are
   spread over OpenMP threads (static schedule: every row costs the same). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>
#include <unistd.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#define NX 19
#define NU 4
/* the ABI's ctx parser is compiled in for getbuf; this extension reads no ctx */
#define NP 0
#define NXI 0

@ABI@

@PLANT@

/* libgomp is not fork-safe: a child forked after the parent ran a parallel region hangs in
   its own, so only the first process that ran one uses threads (as glue.c's omp_owner). */
static long omp_owner = 0;

/* hold_batch(X, U, T0, SPAN, NSUB, fctx, rtab, OUT, CODES, nthreads) -> None: for each of the
   N rows (N = len(T0)), OUT[i] = the state after NSUB[i] RK4 substeps of SPAN[i] / NSUB[i] from
   T0[i] with U[i] held, from X[i] (X, U, T0, SPAN, NSUB are float64 and not written; NSUB holds
   whole numbers >= 1, checked); CODES[i] = its FL_STATUS as a float (0 completed,
   FL_STATUS_NONFINITE_STATE, FL_STATUS_NO_TABLE_ROW). OUT may not overlap X. */
static PyObject *py_hold_batch(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer b[9];
    int have[9] = {0}, i, have_r = 0, nthreads, parallel;
    Py_ssize_t N, r;
    const double *fc, *NS;
    if (nargs != 10) { PyErr_SetString(PyExc_TypeError, "hold_batch: 10 arguments"); return NULL; }
    nthreads = (int)PyLong_AsLong(args[9]);
    if (PyErr_Occurred()) return NULL;
    if (getbuf(args[2], &b[2], 0, 0, "T0")) return NULL;
    have[2] = 1;
    N = b[2].len / 8;
    if (getbuf(args[0], &b[0], 0, N * NX, "X")) goto fail;
    have[0] = 1;
    if (getbuf(args[1], &b[1], 0, N * NU, "U")) goto fail;
    have[1] = 1;
    if (getbuf(args[3], &b[7], 0, N, "SPAN")) goto fail;
    have[7] = 1;
    if (getbuf(args[4], &b[8], 0, N, "NSUB")) goto fail;
    have[8] = 1;
    NS = (const double *)b[8].buf;
    for (r = 0; r < N; r++) {
        if (!(NS[r] >= 1.0 && NS[r] <= 1e9 && NS[r] == floor(NS[r]))) {
            PyErr_Format(PyExc_ValueError, "hold_batch: NSUB[%zd] must be a whole number of substeps >= 1", r);
            goto fail;
        }
    }
    if (getbuf(args[5], &b[3], 0, FL_STD, "fctx")) goto fail;
    have[3] = 1;
    fc = (const double *)b[3].buf;
    if (args[6] != Py_None) {
        if (getbuf(args[6], &b[4], 0, 6 * (Py_ssize_t)fc[FL_N_TABLE], "rtab")) goto fail;
        have[4] = have_r = 1;
    } else if (fc[FL_N_TABLE] > 0) {
        PyErr_SetString(PyExc_TypeError, "hold_batch: rtab is required where the context has a random force table");
        goto fail;
    }
    if (getbuf(args[7], &b[5], 1, N * NX, "OUT")) goto fail;
    have[5] = 1;
    if (getbuf(args[8], &b[6], 1, N, "CODES")) goto fail;
    have[6] = 1;
    parallel = nthreads > 1 && N > 1;
    if (parallel) {
        long me = (long)getpid();
        if (!omp_owner) omp_owner = me;
        else if (omp_owner != me) parallel = 0;
    }
    if (nthreads < 1) nthreads = 1;
    {
        const double *X = (const double *)b[0].buf, *U = (const double *)b[1].buf, *T0 = (const double *)b[2].buf;
        const double *SP = (const double *)b[7].buf;
        const double *RT = have_r ? (const double *)b[4].buf : NULL;
        double *OUT = (double *)b[5].buf, *CODES = (double *)b[6].buf;
        Py_BEGIN_ALLOW_THREADS
        #pragma omp parallel for schedule(static) num_threads(nthreads) if (parallel)
        for (r = 0; r < N; r++) {
            long n_sub = (long)NS[r];
            double h = SP[r] / n_sub;   /* as hold.c: span / n_sub */
            memmove(OUT + r * NX, X + r * NX, NX * sizeof(double));
            CODES[r] = (double)fl_hold(fl_quadload_rhs, fc, RT, T0[r], h, n_sub, U + r * NU, OUT + r * NX);
        }
        Py_END_ALLOW_THREADS
    }
    for (i = 0; i < 9; i++) if (have[i]) PyBuffer_Release(&b[i]);
    Py_RETURN_NONE;
fail:
    for (i = 0; i < 9; i++) if (have[i]) PyBuffer_Release(&b[i]);
    return NULL;
}

static PyMethodDef methods[] = {
    {"hold_batch", (PyCFunction)(void (*)(void))py_hold_batch, METH_FASTCALL,
     "RK4 over one control period for N states, each with its input held"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "@MODNAME@", NULL, -1, methods};

PyMODINIT_FUNC PyInit_@MODNAME@(void)
{
    return PyModule_Create(&moddef);
}
