/* The quad-load plant's own extension (hierlin/codegen/hold_kernel.py fills in the
   placeholders): hold(x, u, t0, span, n_sub, fctx, rtab, out), the RK4 substeps of one control
   period of the Python sample-and-hold loop (hierlin/sim/sampled.py, hold_interval) with the
   plant's parameters and forces of the flight context (hierlin/codegen/abi.py FLIGHT_LAYOUT).
   The plant, its forces and the substeps are plant.c, the compiled flight's own (no copy). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define NX 19
#define NU 4
/* the ABI's ctx parser is compiled in for getbuf; this extension reads no ctx */
#define NP 0
#define NXI 0

@ABI@

@PLANT@

/* hold(x, u, t0, span, n_sub, fctx, rtab, out) -> FL_STATUS: out = the state after n_sub RK4
   substeps of length span / n_sub from t0 with u held (x is not written); FL_STATUS_COMPLETED
   (0), FL_STATUS_NONFINITE_STATE (out holds the first non-finite substep's state) or
   FL_STATUS_NO_TABLE_ROW (rtab, n_table x 6, does not reach a time met). rtab may be None
   where the context has no random forces and no turbulence. A context of plant 2 (a
   RotorQuadLoad) holds x and out of NX + 4 entries, and u is the commanded [f, M] that the
   rotors allocate and saturate (fl_rotor_command) once for the period. */
static PyObject *py_hold(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer bx, bu, bf, br, bo;
    double t0, span, h;
    long n_sub;
    int have_r = 0, rc, nxp, rotors;
    Py_ssize_t ntab;
    const double *fc;
    if (nargs != 8) { PyErr_SetString(PyExc_TypeError, "hold: 8 arguments"); return NULL; }
    t0 = PyFloat_AsDouble(args[2]);
    span = PyFloat_AsDouble(args[3]);
    n_sub = PyLong_AsLong(args[4]);
    if (PyErr_Occurred()) return NULL;
    if (n_sub < 1) { PyErr_SetString(PyExc_ValueError, "hold: n_sub must be at least 1"); return NULL; }
    if (getbuf(args[5], &bf, 0, FL_STD, "fctx")) return NULL;
    fc = (const double *)bf.buf;
    rotors = fc[FL_PLANT] == 2.0;
    nxp = rotors ? NX + 4 : NX;
    ntab = fc[FL_TURBULENCE] != 0.0 ? 6 * (Py_ssize_t)fc[FL_TURB_ROW] + 3 * (Py_ssize_t)fc[FL_TURB_N]
                                    : 6 * (Py_ssize_t)fc[FL_N_TABLE];
    if (getbuf(args[0], &bx, 0, nxp, "x")) { PyBuffer_Release(&bf); return NULL; }
    if (getbuf(args[1], &bu, 0, NU, "u")) { PyBuffer_Release(&bx); PyBuffer_Release(&bf); return NULL; }
    if (args[6] != Py_None) {
        if (getbuf(args[6], &br, 0, ntab, "rtab")) {
            PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bf); return NULL;
        }
        have_r = 1;
    } else if (ntab > 0) {
        PyErr_SetString(PyExc_TypeError, "hold: rtab is required where the context has a random force table or turbulence");
        PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bf); return NULL;
    }
    if (getbuf(args[7], &bo, 1, nxp, "out")) {
        PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bf);
        if (have_r) PyBuffer_Release(&br);
        return NULL;
    }
    h = span / n_sub;
    memmove(bo.buf, bx.buf, nxp * sizeof(double));
    if (rotors) {
        double tc[4];
        fl_rotor_command(fc, (const double *)bu.buf, tc);
        rc = fl_hold_n(fl_rotor_rhs, nxp, fc, have_r ? (const double *)br.buf : NULL, t0, h, n_sub, tc,
                       (double *)bo.buf);
    } else {
        rc = fl_hold(fl_quadload_rhs, fc, have_r ? (const double *)br.buf : NULL, t0, h, n_sub,
                     (const double *)bu.buf, (double *)bo.buf);
    }
    PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bf); PyBuffer_Release(&bo);
    if (have_r) PyBuffer_Release(&br);
    return PyLong_FromLong(rc);
}

static PyMethodDef methods[] = {
    {"hold", (PyCFunction)(void (*)(void))py_hold, METH_FASTCALL, "RK4 over one control period, input held"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "@MODNAME@", NULL, -1, methods};

PyMODINIT_FUNC PyInit_@MODNAME@(void)
{
    return PyModule_Create(&moddef);
}
