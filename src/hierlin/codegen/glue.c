/* The CPython extension around a controller kernel (hierlin/codegen/build.py fills in the
   placeholders): control, control_batch and the DOP853 closed loop simulate. The ctx layout
   and the status codes come from hierlin/codegen/abi.py (the ABI placeholder below). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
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
#define NP @NP@

@KERNEL@

@BATCHKERNEL@

@REFERENCE@

@DYNAMICS@

@ABI@


/* check_state for the LANES states of a batch block at once (xv[i]: entry i of each lane's
   state): the same tests in the same order with the same arithmetic, so the same status per
   lane; lanes l >= nl (padding) are not checked. */
static void check_lanes(const hv *xv, const ctx_t *s, Py_ssize_t nl, int *rc)
{
    int i, k, l, code[LANES] = {0};
    hv acc = hv_zero;
    hvi big = {0};
    for (i = 0; i < NX; i++) { acc += 0.0 * xv[i]; big |= hv_abs(xv[i]) > HL_STATE_MAX; }
    for (l = 0; l < LANES; l++) if (acc[l] != 0.0 || big[l]) code[l] = HL_STATUS_NONFINITE_STATE;
    for (k = 0; k < s->nunit; k++) {
        int a = (int)s->unit[2 * k], n = (int)s->unit[2 * k + 1];
        const double lo = (1.0 - s->tol) * (1.0 - s->tol), hi = (1.0 + s->tol) * (1.0 + s->tol);
        hv q = hv_zero;
        hvi ok;
        for (i = 0; i < n; i++) q += xv[a + i] * xv[a + i];
        ok = (q >= lo) & (q <= hi);
        for (l = 0; l < LANES; l++) if (!code[l] && !ok[l]) code[l] = HL_STATUS_UNIT_NORM - k;
    }
    for (k = 0; k < s->northo; k++) {
        int a = (int)s->ortho[2 * k], b = (int)s->ortho[2 * k + 1];
        hv d = xv[a] * xv[b] + xv[a + 1] * xv[b + 1] + xv[a + 2] * xv[b + 2];
        hv nb = hv_sqrt(xv[b] * xv[b] + xv[b + 1] * xv[b + 1] + xv[b + 2] * xv[b + 2]);
        hvi bad = hv_abs(d) > s->tol * (1.0 + nb);
        for (l = 0; l < LANES; l++) if (!code[l] && bad[l]) code[l] = HL_STATUS_ORTHOGONALITY - k;
    }
    for (l = 0; l < nl && l < LANES; l++) rc[l] = code[l];
}

static int control_one(double t, const double *x, const double *refin, const ctx_t *s,
                       double *u, double *dets, int check, double *xi, double *v)
{
    double ref[4 * (KREF + 1)];
    if (check) { int c = check_state(x, s); if (c) return c; }
    if (refin) memcpy(ref, refin, sizeof ref);
    else if (s->kind == HL_REF_JET_FROM_PYTHON) return HL_STATUS_NO_REFERENCE;
    else hl_reference(s->kind, s->rp, t, KREF, ref);
    {
        int rc = hl_kernel(x, ref, s->P, s->F, u, dets, xi, v);
        return rc ? rc : input_bound(u, s);
    }
}

/* An output buffer of exactly n float64 items in one dimension (u: a (4, 1) or (5,) array is a
   mistake, not room to spare) */
static int getout(PyObject *o, Py_buffer *b, Py_ssize_t n, const char *name)
{
    if (getbuf(o, b, 1, n, name)) return -1;
    if (b->ndim != 1 || b->len != n * 8) {
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous float64 buffer of shape (%zd,)", name, n);
        PyBuffer_Release(b);
        return -1;
    }
    return 0;
}

/* numpy's C API for the one-state call: a float64 ndarray's data without the buffer protocol
   (numpy's buffer export costs about 40 ns an array, a tenth of an unchecked call) and the new
   u array (PyArray_SimpleNew, without numpy.empty's Python call). Imported on the first call;
   where it cannot be (np_state -1), the buffer protocol serves alone. */
static int np_state = 0;

static void np_init(void)
{
    if (np_state == 0) {
        if (_import_array() < 0) { PyErr_Clear(); np_state = -1; }
        else np_state = 1;
    }
}

/* The data of o if it is an aligned, C-contiguous, native float64 ndarray (writable if asked)
   of at least n items (exactly n in one dimension if exact); NULL (no error set) otherwise:
   the caller then takes the buffer protocol, which also explains a refusal. */
static double *np_data(PyObject *o, Py_ssize_t n, int writable, int exact)
{
    PyArrayObject *a = (PyArrayObject *)o;
    if (np_state != 1 || !PyArray_CheckExact(o)) return NULL;
    if (PyArray_TYPE(a) != NPY_DOUBLE || !PyArray_ISNOTSWAPPED(a) || !PyArray_ISALIGNED(a)
        || !PyArray_IS_C_CONTIGUOUS(a) || (writable && !PyArray_ISWRITEABLE(a))) return NULL;
    if (exact ? (PyArray_NDIM(a) != 1 || PyArray_DIM(a, 0) != n) : PyArray_SIZE(a) < n) return NULL;
    return (double *)PyArray_DATA(a);
}

/* control(t, x, u, dets, ctx, check[, ref[, v]]) -> status, or, with u None, the new u array
   on success and the status otherwise. The kernel writes into locals that are copied out at
   the end, and only on success: u, dets and v may overlap x (numpy's rule for out=: the result
   is as if computed into a temporary), and a refusal writes nothing. */
static PyObject *py_control(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer bx, bu, bd, bc, br, bv;
    int hx = 0, hu = 0, hd = 0, hc = 0, hr = 0, hv_ = 0;
    ctx_t s;
    double t, u[NU], dets[NL], v[NOUT];
    const double *xp;
    double *up = NULL;
    PyObject *unew = NULL, *result = NULL;
    int check, rc;
    if (nargs < 6) { PyErr_SetString(PyExc_TypeError, "control: 6 or 7 arguments"); return NULL; }
    t = PyFloat_AsDouble(args[0]);
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    check = (int)PyLong_AsLong(args[5]);
    np_init();
    if (!(xp = np_data(args[1], NX, 0, 1))) {
        if (getbuf(args[1], &bx, 0, NX, "x")) goto done;
        hx = 1; xp = (const double *)bx.buf;
        /* exactly one state: a batch or a longer vector is refused (the caller's general path
           then evaluates or explains it), never read as its first NX numbers */
        if (bx.len != NX * 8) { result = PyLong_FromLong(HL_STATUS_NONFINITE_STATE); goto done; }
    }
    if (args[2] == Py_None) {
        npy_intp dim = NU;
        if (np_state != 1) { PyErr_SetString(PyExc_TypeError, "control: u is required (numpy's C API is unavailable)"); goto done; }
        if (!(unew = PyArray_SimpleNew(1, &dim, NPY_DOUBLE))) goto done;
        up = (double *)PyArray_DATA((PyArrayObject *)unew);
    } else if (!(up = np_data(args[2], NU, 1, 1))) {
        if (getout(args[2], &bu, NU, "u")) goto done;
        hu = 1; up = (double *)bu.buf;
    }
    if (getbuf(args[3], &bd, 1, NL, "dets")) goto done;
    hd = 1;
    if (getbuf(args[4], &bc, 0, 1, "ctx")) goto done;
    hc = 1;
    if (nargs > 6 && args[6] != Py_None) {
        if (getbuf(args[6], &br, 0, 4 * (KREF + 1), "ref")) goto done;
        hr = 1;
    }
    if (nargs > 7 && args[7] != Py_None) {
        if (getbuf(args[7], &bv, 1, NOUT, "v")) goto done;
        hv_ = 1;
    }
    if (parse_ctx((const double *)bc.buf, bc.len / 8, &s)) { bad_ctx(); goto done; }
    rc = control_one(t, xp, hr ? (const double *)br.buf : NULL, &s, u, dets, check, NULL, hv_ ? v : NULL);
    if (rc == 0) {   /* the outputs only on success: a refusal leaves them as they were */
        memcpy(up, u, sizeof u); memcpy(bd.buf, dets, sizeof dets);
        if (hv_) memcpy(bv.buf, v, sizeof v);
    }
    if (unew && rc == 0) { result = unew; unew = NULL; }
    else result = PyLong_FromLong(rc);
done:
    Py_XDECREF(unew);
    if (hx) PyBuffer_Release(&bx);
    if (hu) PyBuffer_Release(&bu);
    if (hd) PyBuffer_Release(&bd);
    if (hc) PyBuffer_Release(&bc);
    if (hr) PyBuffer_Release(&br);
    if (hv_) PyBuffer_Release(&bv);
    return result;
}

/* The process whose OpenMP threads run the batches. libgomp is not fork-safe: in a child forked
   after the parent ran a parallel region (a process pool, for instance) a parallel region hangs,
   so a forked child runs its batches serially (its parallelism is the pool's). */
static long omp_owner = 0;

/* One block of LANES states of a batch: returns the status of its first failing row (and the
   row), 0 when all succeed. Padding lanes repeat the block's last state. The block's states and
   reference jets go to the kernel as vectors over the lanes: the jets from R (passed in), or
   shared (one time for the whole batch: computed once by the caller), or computed here for the
   lanes' times at once (hl_reference_lanes; lane by lane for the kinds it leaves out). */
static int batch_block(Py_ssize_t blk, Py_ssize_t N, Py_ssize_t nt, const double *T, const double *X,
                       const double *R, const hv *shared_ref, double *U, double *D, double *XIO,
                       const ctx_t *s, int check, Py_ssize_t *row)
{
    const double *xs[LANES], *rows[LANES];
    double *us[LANES], *ds[LANES], *xis[LANES];
    double ujunk[LANES][NU], djunk[LANES][NL], xijunk[LANES][NXI];
    hv xv[HL_KERNEL_ARGS], refbuf[4 * (KREF + 1)];   /* xv: the state, then the kernel's arguments */
    const hv *refv = shared_ref;
    int rc[LANES], l, k;
    Py_ssize_t i0 = blk * LANES, nl = N - i0 < LANES ? N - i0 : LANES, idx[LANES];
    for (l = 0; l < LANES; l++) {
        Py_ssize_t i = i0 + (l < nl ? l : nl - 1);
        idx[l] = i;
        xs[l] = X + i * NX;
        us[l] = l < nl ? U + i * NU : ujunk[l];
        ds[l] = l < nl ? D + i * NL : djunk[l];
        xis[l] = (XIO && l < nl) ? XIO + i * NXI : xijunk[l];
        rc[l] = 0;
    }
    for (k = 0; k < NX; k++) xv[k] = hv_rows(xs, k);
    if (check) check_lanes(xv, s, nl, rc);
    if (R) {
        for (l = 0; l < LANES; l++) rows[l] = R + idx[l] * 4 * (KREF + 1);
        for (k = 0; k < 4 * (KREF + 1); k++) refbuf[k] = hv_rows(rows, k);
        refv = refbuf;
    } else if (s->kind == HL_REF_JET_FROM_PYTHON) {
        for (l = 0; l < nl; l++) if (!rc[l]) rc[l] = HL_STATUS_NO_REFERENCE;
        for (k = 0; k < 4 * (KREF + 1); k++) refbuf[k] = hv_zero;
        refv = refbuf;
    } else if (!refv) {
        hv tv;
        for (l = 0; l < LANES; l++) tv[l] = T[nt == 1 ? 0 : idx[l]];
        if (hl_reference_lanes(s->kind, s->rp, tv, KREF, refbuf)) {
            double jets[LANES][4 * (KREF + 1)];
            for (l = 0; l < LANES; l++) { hl_reference(s->kind, s->rp, tv[l], KREF, jets[l]); rows[l] = jets[l]; }
            for (k = 0; k < 4 * (KREF + 1); k++) refbuf[k] = hv_rows(rows, k);
        }
        refv = refbuf;
    }
    hl_kernel_lanes(xv, refv, s->P, s->F, us, ds, rc, XIO ? xis : NULL);
    for (l = 0; l < nl; l++) if (!rc[l]) rc[l] = input_bound(us[l], s);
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
    if (parse_ctx((const double *)bc.buf, bc.len / 8, &s)) {
        PyBuffer_Release(&bt); PyBuffer_Release(&bx); PyBuffer_Release(&bu); PyBuffer_Release(&bd); PyBuffer_Release(&bc);
        if (have_ref) PyBuffer_Release(&br);
        if (have_xi) PyBuffer_Release(&bxi);
        return bad_ctx();
    }
    {
        const double *T = (const double *)bt.buf, *X = (const double *)bx.buf;
        const double *R = have_ref ? (const double *)br.buf : NULL;
        double *U = (double *)bu.buf, *D = (double *)bd.buf;
        double *XIO = have_xi ? (double *)bxi.buf : NULL;
        Py_ssize_t nblocks = (N + LANES - 1) / LANES, blk;
        /* threads only for batches long enough to pay for waking them: one thread does 4096
           states in ~0.4 ms, and a wake-up that waits for a busy core costs ~8 ms (docs/speed.md
           section 6), so a simulation's outputs (a few thousand samples) stay on one thread */
        int parallel = nthreads > 1 && N > 4096;
        /* one time for all states: the jet once, broadcast over the lanes */
        double jet1[4 * (KREF + 1)];
        hv shared[4 * (KREF + 1)];
        const hv *sref = NULL;
        if (nt == 1 && !R && s.kind != HL_REF_JET_FROM_PYTHON) {
            hl_reference(s.kind, s.rp, T[0], KREF, jet1);
            for (i = 0; i < 4 * (KREF + 1); i++) shared[i] = jet1[i] - hv_zero;  /* keeps the sign of a zero */
            sref = shared;
        }
        if (parallel) {
            long me = (long)getpid();
            if (!omp_owner) omp_owner = me;
            else if (omp_owner != me) parallel = 0;
        }
        Py_BEGIN_ALLOW_THREADS
        if (parallel) {
            /* dynamic chunks of 4 blocks (32 states, a few microseconds): on a shared machine a
               thread that loses its core leaves its blocks to the others, where a static split
               waits for it (measured: two threads at a quarter of one thread's rate) */
            #pragma omp parallel for schedule(dynamic, 4) num_threads(nthreads)
            for (blk = 0; blk < nblocks; blk++) {
                Py_ssize_t r = -1;
                int c = batch_block(blk, N, nt, T, X, R, sref, U, D, XIO, &s, check, &r);
                if (c) {
                    #pragma omp critical
                    { if (first_row < 0 || r < first_row) { first_row = r; first_rc = c; } }
                }
            }
        } else {
            for (blk = 0; blk < nblocks; blk++) {
                Py_ssize_t r = -1;
                int c = batch_block(blk, N, nt, T, X, R, sref, U, D, XIO, &s, check, &r);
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

/* The dense output of an accepted step [t0, t0 + hh] (SciPy's Dop853DenseOutput): three more
   stages K[13..15], then the interpolant's coefficients F[0..6]; 0 or the failing rhs status. */
static int dense_coefficients(double t0, double hh, const double *y0, const double *y1, double K[16][NX],
                              const ctx_t *s, double F[7][NX], long *nrhs)
{
    double tmp[NX], u[NU], d[NL];
    int i, j, k, rc;
    for (k = 0; k < 3; k++) {
        int st = 13 + k;
        for (i = 0; i < NX; i++) { double acc = 0.0; for (j = 0; j < st; j++) acc += K[j][i] * DOP_A_EXTRA[k][j]; tmp[i] = y0[i] + acc * hh; }
        rc = closed_rhs(t0 + DOP_C_EXTRA[k] * hh, tmp, s, K[st], u, d); (*nrhs)++;
        if (rc) return rc;
    }
    for (i = 0; i < NX; i++) {
        double dy = y1[i] - y0[i];
        F[0][i] = dy;
        F[1][i] = hh * K[0][i] - dy;
        F[2][i] = 2.0 * dy - hh * (K[12][i] + K[0][i]);
    }
    for (k = 0; k < 4; k++)
        for (i = 0; i < NX; i++) { double acc = 0.0; for (j = 0; j < 16; j++) acc += DOP_D[k][j] * K[j][i]; F[3 + k][i] = hh * acc; }
    return 0;
}

/* y(t) on the step [t0, t0 + hh] from its coefficients, in SciPy's order of operations */
static void dense_eval(double t, double t0, double hh, const double *y0, double F[7][NX], double *y)
{
    double xx = (t - t0) / hh;
    int i, k;
    for (i = 0; i < NX; i++) y[i] = 0.0;
    for (k = 0; k < 7; k++) {
        for (i = 0; i < NX; i++) y[i] += F[6 - k][i];
        if (k % 2 == 0) for (i = 0; i < NX; i++) y[i] *= xx;
        else for (i = 0; i < NX; i++) y[i] *= 1.0 - xx;
    }
    for (i = 0; i < NX; i++) y[i] += y0[i];
}

/* simulate(x0, t_end, rtol, atol, max_step, h0, ctx, T_out, X_out, cap, margin, crawl_h, t_eval, X_eval) ->
   (status, n_saved, n_steps, n_rhs, t_stop, n_eval)
   Samples: the state at each time of t_eval (increasing, in [0, t_end]) from the dense output of
   the accepted step [t_k, t_k+1) that holds it (the last step holds t_end), as
   hierlin.sim.ode.sample_segments does on SciPy's steps; n_eval of them are written (those
   before the stop). A failing extra stage of the dense output stops the run with its status,
   the step not accepted.
   status (hierlin.codegen.abi.KernelStatus): OK completed; SINGULAR_LAYER + l layer l singular
   (kernel); DETERMINANT_MONITOR + l det of layer l changed sign or fell below margin times its
   initial value; STEP_COLLAPSED; BUFFER_FULL; NONFINITE_LAYER + l non-finite.
   A ctx of kind 0 (a reference without a C form) raises ValueError: the loop cannot call
   Python for the jet, and must not track zeros. */
static PyObject *py_simulate(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer bx0, bc, bt, bX, bte, bXe;
    ctx_t s;
    double t_end, rtol, atol, max_step, h, margin, crawl_h = 0.0, t = 0.0;
    int rejected = 0;
    long crawl = 0;
    Py_ssize_t cap, nsaved = 0, neval = 0, ie = 0;
    long nsteps = 0, nrhs = 0;
    int status = HL_STATUS_OK, i, j, k, rc;
    double y[NX], ynew[NX], K[16][NX], tmp[NX], err3[NX], err5[NX], u[NU], d0[NL], dcur[NL], F[7][NX];
    if (nargs != 14) { PyErr_SetString(PyExc_TypeError, "simulate: 14 arguments"); return NULL; }
    if (getbuf(args[0], &bx0, 0, NX, "x0")) return NULL;
    t_end = PyFloat_AsDouble(args[1]); rtol = PyFloat_AsDouble(args[2]); atol = PyFloat_AsDouble(args[3]);
    max_step = PyFloat_AsDouble(args[4]); h = PyFloat_AsDouble(args[5]);
    if (getbuf(args[6], &bc, 0, 1, "ctx")) { PyBuffer_Release(&bx0); return NULL; }
    cap = PyLong_AsSsize_t(args[9]);
    margin = PyFloat_AsDouble(args[10]);
    crawl_h = PyFloat_AsDouble(args[11]);
    if (getbuf(args[7], &bt, 1, cap, "T_out")) { PyBuffer_Release(&bx0); PyBuffer_Release(&bc); return NULL; }
    if (getbuf(args[8], &bX, 1, cap * NX, "X_out")) { PyBuffer_Release(&bx0); PyBuffer_Release(&bc); PyBuffer_Release(&bt); return NULL; }
    if (getbuf(args[12], &bte, 0, 0, "t_eval")) { PyBuffer_Release(&bx0); PyBuffer_Release(&bc); PyBuffer_Release(&bt); PyBuffer_Release(&bX); return NULL; }
    neval = bte.len / 8;
    if (getbuf(args[13], &bXe, 1, neval * NX, "X_eval")) { PyBuffer_Release(&bx0); PyBuffer_Release(&bc); PyBuffer_Release(&bt); PyBuffer_Release(&bX); PyBuffer_Release(&bte); return NULL; }
#define HL_RELEASE_SIM() do { PyBuffer_Release(&bx0); PyBuffer_Release(&bc); PyBuffer_Release(&bt); PyBuffer_Release(&bX); PyBuffer_Release(&bte); PyBuffer_Release(&bXe); } while (0)
    if (parse_ctx((const double *)bc.buf, bc.len / 8, &s)) {
        HL_RELEASE_SIM();
        return bad_ctx();
    }
    if (s.kind == HL_REF_JET_FROM_PYTHON) {
        HL_RELEASE_SIM();
        PyErr_SetString(PyExc_ValueError, "simulate: the reference has no C form (kind 0); the compiled "
                        "closed loop cannot evaluate it (Reference.c_form() is None)");
        return NULL;
    }
    memcpy(y, bx0.buf, sizeof y);
    {
        double *TO = (double *)bt.buf, *XO = (double *)bX.buf, *XE = (double *)bXe.buf;
        const double *TE = (const double *)bte.buf;
        Py_BEGIN_ALLOW_THREADS
        rc = closed_rhs(t, y, &s, K[0], u, d0); nrhs++;
        if (rc) status = rc;
        TO[0] = t; memcpy(XO, y, sizeof y); nsaved = 1;
        while (ie < neval && TE[ie] <= t) { memcpy(XE + ie * NX, y, sizeof y); ie++; }  /* t_eval[0] = 0: x0 itself */
        while (!status && t < t_end) {
            double hh = fmin(h, t_end - t), errn, err5n, err3n, denom, fac;
            int fail = 0;
            if (hh < 10.0 * 2.220446049250313e-16 * fmax(1.0, fabs(t))) { status = HL_STATUS_STEP_COLLAPSED; break; }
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
                double t_new = t + hh;
                /* the samples this step holds: [t, t_new), and at the last step every one left */
                if (ie < neval && (TE[ie] < t_new || t_new >= t_end)) {
                    rc = dense_coefficients(t, hh, y, ynew, K, &s, F, &nrhs);
                    if (rc) { status = rc; break; }
                    while (ie < neval && (TE[ie] < t_new || t_new >= t_end)) {
                        if (TE[ie] == t) memcpy(XE + ie * NX, y, sizeof y);
                        else dense_eval(TE[ie], t, hh, y, F, XE + ie * NX);
                        ie++;
                    }
                }
                fac = errn == 0.0 ? 10.0 : fmin(10.0, 0.9 * pow(errn, -1.0 / 8.0));
                if (rejected) fac = fmin(1.0, fac);
                rejected = 0;
                /* monitors: sign change or fall below margin of each layer determinant */
                for (k = 0; k < NL; k++) {
                    if (dcur[k] * d0[k] <= 0.0 || fabs(dcur[k]) < margin * fabs(d0[k])) { status = HL_STATUS_DETERMINANT_MONITOR + k; }
                }
                t += hh; memcpy(y, ynew, sizeof y); memcpy(K[0], K[12], sizeof K[0]);
                nsteps++;
                /* a crawl: CRAWL_STEPS accepted steps in a row shorter than crawl_h */
                crawl = hh < crawl_h ? crawl + 1 : 0;
                if (crawl >= HL_CRAWL_STEPS && !status) status = HL_STATUS_STEP_CRAWL;
                if (nsaved < cap) { TO[nsaved] = t; memcpy(XO + nsaved * NX, y, sizeof y); nsaved++; }
                else { status = HL_STATUS_BUFFER_FULL; }
                h = fmin(hh * fac, max_step);
            } else {
                h = hh * fmax(0.2, 0.9 * pow(errn, -1.0 / 8.0));
                rejected = 1;
            }
        }
        Py_END_ALLOW_THREADS
    }
    HL_RELEASE_SIM();
#undef HL_RELEASE_SIM
    return Py_BuildValue("(inlldn)", status, nsaved, nsteps, nrhs, t, ie);
}

/* ---------------- the sample-and-hold flight (hierlin/codegen/flight.c) ---------------- */
@FLIGHT@

static PyMethodDef methods[] = {
    {"control", (PyCFunction)(void (*)(void))py_control, METH_FASTCALL, "u = k(t, x)"},
    {"control_batch", (PyCFunction)(void (*)(void))py_control_batch, METH_FASTCALL, "batched u = k(t, x)"},
    {"simulate", (PyCFunction)(void (*)(void))py_simulate, METH_FASTCALL, "DOP853 closed loop"},
    {"fly", (PyCFunction)(void (*)(void))py_fly, METH_FASTCALL, "sample-and-hold flight"},
    {"fly_batch", (PyCFunction)(void (*)(void))py_fly_batch, METH_FASTCALL, "sample-and-hold flights, OpenMP"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "@MODNAME@", NULL, -1, methods};

PyMODINIT_FUNC PyInit_@MODNAME@(void)
{
    PyObject *m = PyModule_Create(&moddef);
    if (m && PyModule_AddIntConstant(m, "N_OPERATIONS", @NOPS@) < 0) { Py_DECREF(m); return NULL; }
    return m;
}
