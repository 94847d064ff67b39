/* The CPython extension around one compiled baseline (hierlin/codegen/baseline_kernel.py fills
   in the placeholders): control(t, x, u, ctx, check) and control_batch(T, X, U, ctx, check).
   The ctx layout and the status codes come from hierlin/codegen/abi.py: P holds the vehicle's
   constants (baseline_kernel.model_vector), F the gains. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define NX 19
#define NU 4
#define NP @NP@
#define NXI @NXI@

@ABI@

@REFERENCE@

@CHART@

@KERNEL@


/* control(t, x, u, ctx, check) -> status */
static PyObject *py_control(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer bx, bu, bc;
    ctx_t s;
    double t;
    int check, rc;
    if (nargs != 5) { PyErr_SetString(PyExc_TypeError, "control: 5 arguments"); return NULL; }
    t = PyFloat_AsDouble(args[0]);
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    check = (int)PyLong_AsLong(args[4]);
    if (getbuf(args[1], &bx, 0, NX, "x")) return NULL;
    if (getbuf(args[2], &bu, 1, NU, "u")) { PyBuffer_Release(&bx); return NULL; }
    if (getbuf(args[3], &bc, 0, 1, "ctx")) { PyBuffer_Release(&bx); PyBuffer_Release(&bu); return NULL; }
    if (parse_ctx((const double *)bc.buf, bc.len / 8, &s)) {
        PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bc);
        return bad_ctx();
    }
    rc = check ? check_state((const double *)bx.buf, &s) : 0;
    if (!rc) rc = hb_law(t, (const double *)bx.buf, &s, (double *)bu.buf);
    PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bc);
    return PyLong_FromLong(rc);
}

/* control_batch(T, X, U, ctx, check) -> (status, row) of the first failure; T of one entry
   (one time for all) or N */
static PyObject *py_control_batch(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer bt, bx, bu, bc;
    ctx_t s;
    Py_ssize_t N, nt, i, row = -1;
    int check, rc = 0;
    if (nargs != 5) { PyErr_SetString(PyExc_TypeError, "control_batch: 5 arguments"); return NULL; }
    check = (int)PyLong_AsLong(args[4]);
    if (getbuf(args[0], &bt, 0, 1, "T")) return NULL;
    if (getbuf(args[1], &bx, 0, NX, "X")) { PyBuffer_Release(&bt); return NULL; }
    N = bx.len / (8 * NX);
    nt = bt.len / 8;
    if (getbuf(args[2], &bu, 1, N * NU, "U")) { PyBuffer_Release(&bt); PyBuffer_Release(&bx); return NULL; }
    if (getbuf(args[3], &bc, 0, 1, "ctx")) { PyBuffer_Release(&bt); PyBuffer_Release(&bx); PyBuffer_Release(&bu); return NULL; }
    if ((nt != 1 && nt != N) || parse_ctx((const double *)bc.buf, bc.len / 8, &s)) {
        PyBuffer_Release(&bt); PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bc);
        return bad_ctx();
    }
    {
        const double *T = (const double *)bt.buf, *X = (const double *)bx.buf;
        double *U = (double *)bu.buf;
        Py_BEGIN_ALLOW_THREADS
        for (i = 0; i < N; i++) {
            rc = check ? check_state(X + i * NX, &s) : 0;
            if (!rc) rc = hb_law(nt == 1 ? T[0] : T[i], X + i * NX, &s, U + i * NU);
            if (rc) { row = i; break; }
        }
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&bt); PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bc);
    return Py_BuildValue("(in)", rc, row);
}

static PyMethodDef methods[] = {
    {"control", (PyCFunction)(void (*)(void))py_control, METH_FASTCALL, "u = k(t, x)"},
    {"control_batch", (PyCFunction)(void (*)(void))py_control_batch, METH_FASTCALL, "batched u = k(t, x)"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "@MODNAME@", NULL, -1, methods};

PyMODINIT_FUNC PyInit_@MODNAME@(void)
{
    PyObject *m = PyModule_Create(&moddef);
    if (m && PyModule_AddIntConstant(m, "N_OPERATIONS", @NOPS@) < 0) { Py_DECREF(m); return NULL; }
    return m;
}
