/* The robust law's own extension (hierlin/codegen/robust_kernel.py fills in the placeholders):
   the C99 export of the law (hierlin/codegen/robust_c.py: its header and its source, pasted
   in below, with the prefix of its names) stepped from Python, its state in a float64 buffer
   the caller owns.

     state_size()              float64 entries of the state buffer (sizeof the struct)
     flat_size()               entries of the state written out (dump/load)
     reset(s)                  @N@_robust_reset
     The law's numbers are its plan p (a float64 vector, p[0] its length: robust_c.py's
     _planned), read through the calling thread's rb_plan, which every entry point sets.

     step(p, s, b, t, x, u) -> rc   @N@_robust_step; on a code other than 0 the state is put back as
                               it was before the call (the Python law then says why, from it),
                               through b (a second buffer of state_size(), the caller's: the
                               struct may be too large for the stack)
     fast(p, s, t, x, u, dets, v, zdd) -> rc   the law at (t, x) with the present state, not
                               advancing it (RobustController.evaluate_fast): u, beta1 and
                               det beta2, v, and zdd[0] = z_d''(t) of the reference (for N1)
     dump(s, out), load(s, a)  the state as flat float64 (the layout below), and back
     fly(...), fly_batch(...)  the compiled sample-and-hold flight (flight_loop.c, the loop every
                               law shares; hierlin/sim/flight.py) with this law at each instant:
                               its ctx is the plan, followed by the struct a single flight steps
                               (fly; a ctx of the plan alone: a state of the flight's own),
                               fly_batch one state per flight; each is reset at the flight's start

   The flat layout: the state's fields in the order of hierlin/codegen/robust_state.py (which
   generates the struct, rg_flat's statements and RG_FLAT below), each row-major, ints as
   doubles; the rings in their slots. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <string.h>

@HEADER@

@SOURCE@

typedef struct @N@_robust_state rg_state;
#define RG_FLAT @FLAT_SIZE@
#define RG_STATE_DOUBLES ((Py_ssize_t)((sizeof(rg_state) + sizeof(double) - 1) / sizeof(double)))

/* a C-contiguous float64 buffer of at least n items */
static int rg_buf(PyObject *o, Py_buffer *b, int writable, Py_ssize_t n, const char *name)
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

/* the law at (t, x) with the present state (RobustController.evaluate_fast): the jet with
   layer 1's and layer 2's shifts, the kernel, the thrust's cancellation of d1^, and each
   chain's input as the chain is expected to see it, v = K (z, xi + c) or F (xi + c); zdd (NULL:
   not wanted) z_d''(t) of the reference's jet, for N1 = v1 + g + z_d'' of the paper law's
   monitors (written also where the kernel refuses) */
static int rg_fast(const rg_state *s, double t, const double *x, double *u, double *dets, double *v, double *zdd)
{
    double R[RB_NREF], refs[RB_NREF], F[16], w[4], xs[16];
    int i, j, rc;
    rb_jet(t, R);
    if (zdd) *zdd = R[4 * 2 + 2];
    rb_layer1(R, x, s, refs);
    rb_layer2(s, w);
    rb_shift(refs, w);
    rb_gains(s, F);
    if ((rc = rb_kernel(x, refs, F, u, dets, xs)) != 0) return rc;
    if (s->d_hat[0] != 0.0) u[0] -= s->d_hat[0] / dets[0];
    for (j = 0; j < 16; j++) xs[j] += s->c_hat[j];
    for (i = 0; i < 4; i++) {
        double a = 0.0;
        if (s->integrating[i]) {
            for (j = 0; j < 16; j++) a += RB_KC[i][j] * xs[j];
            v[i] = RB_KZ[i] * s->z[i] + a;
        } else {
            for (j = 0; j < 16; j++) a += RB_FC[i][j] * xs[j];
            v[i] = a;
        }
    }
    return 0;
}

/* whether p[0] = v can be the length of a plan of this build: its fixed part (RB_PLAN_FIXED
   entries, this shape's) and the reference's parameters after it (at least one) */
static int rg_plan_length_ok(double v)
{
    return v >= (double)(RB_PLAN_FIXED + 1) && v < 1e9 && v == floor(v);
}

/* ------------------------------------------------------------------ the compiled flight */
#define NX 19
#define NU 4
#define NL 2
#define NOUT 4
#define getbuf rg_buf
#include <unistd.h>
static long omp_owner = 0;   /* the process whose OpenMP runtime flies batches (glue.c's rule) */

@FLIGHT_PLANT@

/* the robust law's hooks of the shared flight loop (flight_loop.c): its ctx is its plan (p[0]
   doubles), then, for a single flight, the law's own struct, which the flight steps (the law's
   state is then the flight's last, as after the Python loop); without it, and for the flights of
   a batch, each flight steps a state of its own */
typedef struct { const double *plan; rg_state *state; } fl_law;
typedef rg_state fl_law_state;
#define FL_OWN_RHS(x, u, xd) (-1)   /* the law predicts with the quad-load: no plant of its own */
#define FL_CTX_WRITABLE 1   /* a single flight steps the law's struct in its ctx */

static int fl_law_parse(const double *buf, Py_ssize_t n, int batch, fl_law *law)
{
    Py_ssize_t np_ = n >= 1 && rg_plan_length_ok(buf[0]) ? (Py_ssize_t)buf[0] : 0;
    if (np_ < 1 || np_ > n) return -1;
    law->plan = buf;
    law->state = (!batch && n >= np_ + RG_STATE_DOUBLES) ? (rg_state *)(void *)(buf + np_) : NULL;  /* the caller's, writable */
    return 0;
}

static PyObject *fl_law_bad(void)
{
    PyErr_SetString(PyExc_ValueError, "fly: ctx must be the robust law's plan (its first entry its length), "
                    "optionally followed by its state");
    return NULL;
}

static fl_law_state *fl_law_start(const fl_law *law, fl_law_state *own)
{
    fl_law_state *st = law->state ? law->state : own;
    rb_plan = law->plan;   /* this thread's: a batch's flights run on OpenMP's threads */
    @N@_robust_reset(st);
    return st;
}

/* the monitors' part (RobustController.evaluate_fast): rg_fast, z_d''(t) with it */
static int fl_law_diagnostics(const fl_law *law, const fl_law_state *st, double t, const double *x, int want_zdd,
                              double *u, double *dets, double *v, double *zdd)
{
    rb_plan = law->plan;
    return rg_fast(st, t, x, u, dets, v, want_zdd ? zdd : NULL);
}

/* the law's step at a control instant; a refusal (any nonzero code) stops the C loop, and the
   Python loop flies the run from its start (a stateful law is not resumed mid-run) */
static int fl_control(const double *fc, const fl_law *law, fl_law_state *st, double t, const double *x, double *u)
{
    (void)fc;
    rb_plan = law->plan;
    return @N@_robust_step(st, t, x, u);
}

@FLIGHT_LOOP@

static PyObject *py_state_size(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self; (void)args; (void)nargs;
    return PyLong_FromSsize_t(RG_STATE_DOUBLES);
}

static PyObject *py_flat_size(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self; (void)args; (void)nargs;
    return PyLong_FromSsize_t(RG_FLAT);
}

static PyObject *py_reset(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer bs;
    (void)self;
    if (nargs != 1) { PyErr_SetString(PyExc_TypeError, "reset: 1 argument"); return NULL; }
    if (rg_buf(args[0], &bs, 1, RG_STATE_DOUBLES, "s")) return NULL;
    @N@_robust_reset((rg_state *)bs.buf);
    PyBuffer_Release(&bs);
    Py_RETURN_NONE;
}

/* the plan p (a float64 vector whose first entry is its length) as this thread's rb_plan, for
   the duration of the call (the caller releases b) */
static int rg_plan(PyObject *o, Py_buffer *b)
{
    if (rg_buf(o, b, 0, 1, "p")) return -1;
    {
        const double *p = (const double *)b->buf;
        if (!rg_plan_length_ok(p[0]) || (Py_ssize_t)p[0] > b->len / 8) {
            PyErr_SetString(PyExc_ValueError, "p must be the robust law's plan (its first entry its length)");
            PyBuffer_Release(b);
            return -1;
        }
        rb_plan = p;
    }
    return 0;
}

/* the buffers b[0..n) of the arguments args[arg[k]]: b[0] the plan (rg_plan), then each a
   C-contiguous float64 buffer of at least need[k] items, writable where writable[k]; on failure
   those had are released and -1 returned (the error set) */
static int rg_args(PyObject *const *args, int n, const int *arg, const char *const *names, const Py_ssize_t *need,
                   const int *writable, Py_buffer *b)
{
    int i, k;
    if (rg_plan(args[arg[0]], &b[0])) return -1;
    for (k = 1; k < n; k++)
        if (rg_buf(args[arg[k]], &b[k], writable[k], need[k], names[k])) {
            for (i = 0; i < k; i++) PyBuffer_Release(&b[i]);
            return -1;
        }
    return 0;
}

static PyObject *py_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* args: p, s, b, t, x, u; the buffers of every one but t, in that order */
    static const int arg[5] = {0, 1, 2, 4, 5}, writable[5] = {0, 1, 1, 0, 1};
    static const char *const names[5] = {"p", "s", "b", "x", "u"};
    const Py_ssize_t need[5] = {1, RG_STATE_DOUBLES, RG_STATE_DOUBLES, 19, 4};
    Py_buffer b[5];
    double t;
    int rc, i;
    (void)self;
    if (nargs != 6) { PyErr_SetString(PyExc_TypeError, "step: 6 arguments"); return NULL; }
    t = PyFloat_AsDouble(args[3]);
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    if (rg_args(args, 5, arg, names, need, writable, b)) return NULL;
    if (b[2].buf == b[1].buf) {
        PyErr_SetString(PyExc_ValueError, "step: b must be another buffer than s");
        for (i = 0; i < 5; i++) PyBuffer_Release(&b[i]);
        return NULL;
    }
    memcpy(b[2].buf, b[1].buf, sizeof(rg_state));
    rc = @N@_robust_step((rg_state *)b[1].buf, t, (const double *)b[3].buf, (double *)b[4].buf);
    if (rc != 0) memcpy(b[1].buf, b[2].buf, sizeof(rg_state));
    for (i = 0; i < 5; i++) PyBuffer_Release(&b[i]);
    return PyLong_FromLong(rc);
}

static PyObject *py_fast(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    /* args: p, s, t, x, u, dets, v, zdd; the buffers of every one but t, in that order */
    static const int arg[7] = {0, 1, 3, 4, 5, 6, 7}, writable[7] = {0, 0, 0, 1, 1, 1, 1};
    static const char *const names[7] = {"p", "s", "x", "u", "dets", "v", "zdd"};
    const Py_ssize_t need[7] = {1, RG_STATE_DOUBLES, 19, 4, 2, 4, 1};
    Py_buffer b[7];
    double t;
    int rc, i;
    (void)self;
    if (nargs != 8) { PyErr_SetString(PyExc_TypeError, "fast: 8 arguments"); return NULL; }
    t = PyFloat_AsDouble(args[2]);
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    if (rg_args(args, 7, arg, names, need, writable, b)) return NULL;
    rc = rg_fast((const rg_state *)b[1].buf, t, (const double *)b[2].buf, (double *)b[3].buf, (double *)b[4].buf,
                 (double *)b[5].buf, (double *)b[6].buf);
    for (i = 0; i < 7; i++) PyBuffer_Release(&b[i]);
    return PyLong_FromLong(rc);
}

/* the state <-> the flat layout (module comment); to 1 (dump) or from it */
static void rg_flat(rg_state *s, double *a, int to)
{
    int i, k = 0;
#define RG_D(field) do { if (to) a[k] = (field); else (field) = a[k]; k++; } while (0)
#define RG_I(field) do { if (to) a[k] = (double)(field); else (field) = (int)a[k]; k++; } while (0)
#define RG_L(field) do { if (to) a[k] = (double)(field); else (field) = (long)a[k]; k++; } while (0)
@FLAT_BODY@
#undef RG_D
#undef RG_I
#undef RG_L
}

static PyObject *py_dump_load(PyObject *const *args, Py_ssize_t nargs, int to)
{
    Py_buffer bs, ba;
    if (nargs != 2) { PyErr_SetString(PyExc_TypeError, "dump/load: 2 arguments"); return NULL; }
    if (rg_buf(args[0], &bs, !to, RG_STATE_DOUBLES, "s")) return NULL;
    if (rg_buf(args[1], &ba, to, RG_FLAT, to ? "out" : "a")) { PyBuffer_Release(&bs); return NULL; }
    rg_flat((rg_state *)bs.buf, (double *)ba.buf, to);
    PyBuffer_Release(&bs); PyBuffer_Release(&ba);
    Py_RETURN_NONE;
}

static PyObject *py_dump(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    return py_dump_load(args, nargs, 1);
}

static PyObject *py_load(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    return py_dump_load(args, nargs, 0);
}

static PyMethodDef methods[] = {
    {"state_size", (PyCFunction)(void (*)(void))py_state_size, METH_FASTCALL, "float64 entries of the state"},
    {"flat_size", (PyCFunction)(void (*)(void))py_flat_size, METH_FASTCALL, "entries of the dumped state"},
    {"reset", (PyCFunction)(void (*)(void))py_reset, METH_FASTCALL, "reset(s)"},
    {"step", (PyCFunction)(void (*)(void))py_step, METH_FASTCALL, "step(p, s, b, t, x, u) -> rc"},
    {"fast", (PyCFunction)(void (*)(void))py_fast, METH_FASTCALL, "fast(p, s, t, x, u, dets, v, zdd) -> rc"},
    {"dump", (PyCFunction)(void (*)(void))py_dump, METH_FASTCALL, "dump(s, out)"},
    {"load", (PyCFunction)(void (*)(void))py_load, METH_FASTCALL, "load(s, a)"},
    {"fly", (PyCFunction)(void (*)(void))py_fly, METH_FASTCALL, "sample-and-hold flight"},
    {"fly_batch", (PyCFunction)(void (*)(void))py_fly_batch, METH_FASTCALL, "sample-and-hold flights, OpenMP"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "@MODNAME@", NULL, -1, methods};

PyMODINIT_FUNC PyInit_@MODNAME@(void)
{
    return PyModule_Create(&moddef);
}
