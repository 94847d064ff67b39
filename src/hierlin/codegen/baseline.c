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

/* The hover LQR's chart, as hierlin/control/baselines.py and hierlin/quadload/state.py write it:
   the quaternion of a rotation matrix (Shepperd's branch choice, q0 >= 0), the product and the
   logarithm of quaternions (scalar first). */
static void hb_rot_to_quat(const double *M, double *q)
{
    const double tr = M[0] + M[4] + M[8];
    double s, best = tr;
    int i = 0, k;
    /* the first largest of (tr, M00, M11, M22), as numpy.argmax */
    if (M[0] > best) { i = 1; best = M[0]; }
    if (M[4] > best) { i = 2; best = M[4]; }
    if (M[8] > best) i = 3;
    if (i == 0) {
        s = 2.0 * sqrt(1.0 + tr);
        q[0] = 0.25 * s; q[1] = (M[7] - M[5]) / s; q[2] = (M[2] - M[6]) / s; q[3] = (M[3] - M[1]) / s;
    } else if (i == 1) {
        s = 2.0 * sqrt(1.0 + M[0] - M[4] - M[8]);
        q[0] = (M[7] - M[5]) / s; q[1] = 0.25 * s; q[2] = (M[1] + M[3]) / s; q[3] = (M[2] + M[6]) / s;
    } else if (i == 2) {
        s = 2.0 * sqrt(1.0 + M[4] - M[0] - M[8]);
        q[0] = (M[2] - M[6]) / s; q[1] = (M[1] + M[3]) / s; q[2] = 0.25 * s; q[3] = (M[5] + M[7]) / s;
    } else {
        s = 2.0 * sqrt(1.0 + M[8] - M[0] - M[4]);
        q[0] = (M[3] - M[1]) / s; q[1] = (M[2] + M[6]) / s; q[2] = (M[5] + M[7]) / s; q[3] = 0.25 * s;
    }
    if (q[0] < 0) for (k = 0; k < 4; k++) q[k] = -q[k];
}

static void hb_quat_mul(const double *a, const double *b, double *c)
{
    c[0] = a[0] * b[0] - (a[1] * b[1] + a[2] * b[2] + a[3] * b[3]);
    c[1] = a[0] * b[1] + b[0] * a[1] + (a[2] * b[3] - a[3] * b[2]);
    c[2] = a[0] * b[2] + b[0] * a[2] + (a[3] * b[1] - a[1] * b[3]);
    c[3] = a[0] * b[3] + b[0] * a[3] + (a[1] * b[2] - a[2] * b[1]);
}

/* the rotation vector of a unit quaternion (q and -q alike) */
static void hb_quat_log(const double *q, double *theta)
{
    const double sg = q[0] >= 0 ? 1.0 : -1.0;
    const double v[3] = {sg * q[1], sg * q[2], sg * q[3]};
    const double s = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    int i;
    if (s < 1e-12) { for (i = 0; i < 3; i++) theta[i] = 2.0 * v[i]; return; }
    {
        const double a = 2.0 * atan2(s, sg * q[0]);
        for (i = 0; i < 3; i++) theta[i] = a * v[i] / s;
    }
}

/* u = u_0 - K delta: delta = (theta, out[att .. att + 13)), theta the rotation vector of the
   attitude error (att = 4: out[0..4) is the quaternion error; att = 9: out[0..9) is the
   reference attitude row by row, the error is q_r^-1 q), u_0 = out[att + 13 .. att + 17) */
static void hb_lqr_input(const double *x, const double *out, int att, const double *K, double *u)
{
    double qe[4], delta[16];
    int i, j;
    if (att == 9) {
        double qr[4], qi[4];
        hb_rot_to_quat(out, qr);
        qi[0] = qr[0]; qi[1] = -qr[1]; qi[2] = -qr[2]; qi[3] = -qr[3];
        hb_quat_mul(qi, x, qe);
    } else {
        for (i = 0; i < 4; i++) qe[i] = out[i];
    }
    hb_quat_log(qe, delta);
    for (i = 0; i < 13; i++) delta[3 + i] = out[att + i];
    for (i = 0; i < 4; i++) {
        double acc = 0.0;
        for (j = 0; j < 16; j++) acc += K[16 * i + j] * delta[j];
        u[i] = out[att + 13 + i] - acc;
    }
}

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
