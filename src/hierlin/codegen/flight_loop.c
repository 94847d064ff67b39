/* The compiled sample-and-hold flight's loop (hierlin/sim/flight.py is its Python side; the Python
   loop hierlin/sim/sampled.py is its reference, statement for statement): at each control
   instant the law on the measured state (delay in whole periods, noise drawn in Python, the
   projection onto the manifold), the actuator limits, the input held over the period, the plant
   integrated by classical RK4 substeps with the external forces. The flight context's layout
   (FL_* offsets) and the FL_STATUS_* codes come from hierlin/codegen/abi.py; the quad-load
   plant with runtime parameters (hl_quadload, hl_quadload_forced) is generated from
   hierlin/quadload/model.py; its forces and the RK4 hold over a period (fl_forces,
   fl_quadload_rhs, fl_hold) are plant.c, shared with the plant's hold extension (hold.c).
   The statuses of the run are decided in Python (the shared Watch) from what this loop returns.

   One loop for every law: the extension that includes it defines the law before it (flight.c:
   a linearizing law's compiled kernel, in every controller's extension; robust_glue.c: the
   robust law's step, in its own extension):
     fl_law, fl_law_state        what the law reads, shared by a batch's flights (its ctx), and
                                 one flight's own state (a stateful law's: on the flight's stack)
     fl_law_parse(buf, n, batch, &law)   the law from the ctx argument (0, or nonzero:
                                 fl_law_bad()); batch: for the flights of fly_batch
     fl_law_start(&law, &own)    a flight's start: the state it steps (its own, on its stack,
                                 or the law's, given in the ctx of a single flight), reset
     fl_control(fc, &law, &st, t, x, u)   the input at a control instant (nonzero: refused)
     fl_law_diagnostics(&law, &st, t, x, want_zdd, u, dets, v, &zdd)   the monitors' part of
                                 the law at (t, x), not advancing the state (nonzero: refused)
     FL_OWN_RHS(x, u, xd)        the controller's own system (plant kind 0), or -1 where none
     FL_CTX_WRITABLE             1 where a single flight may write into its ctx (the law's state)
   and NX, NU, NL, NOUT, getbuf and omp_owner. */

/* the plant's xdot: 0 the controller's own system (the kernel's dynamics), 1 the quad-load with
   the context's parameters (and forces when there is a disturbance or drag), 2 the quad-load
   with its rotors and motors (x of NX + 4 entries, u the rotor commands held over the period) */
static int fl_rhs(const double *fc, const double *rtab, double t, const double *x, const double *u, double *xd)
{
    if (fc[FL_PLANT] == 0.0) return FL_OWN_RHS(x, u, xd);
    if (fc[FL_PLANT] == 2.0) return fl_rotor_rhs(fc, rtab, t, x, u, xd);
    return fl_quadload_rhs(fc, rtab, t, x, u, xd);
}

/* the plant state's entries: NX, and four rotor thrusts more for plant 2 */
static int fl_nxp(const double *fc)
{
    return fc[FL_PLANT] == 2.0 ? NX + 4 : NX;
}

/* normalize_state: q and p to unit norm, omega's component along p removed */
static void fl_project(double *x)
{
    double n, d;
    int i;
    n = sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2] + x[3] * x[3]);
    for (i = 0; i < 4; i++) x[i] = x[i] / n;
    n = sqrt(x[13] * x[13] + x[14] * x[14] + x[15] * x[15]);
    for (i = 13; i < 16; i++) x[i] = x[i] / n;
    d = x[13] * x[16] + x[14] * x[17] + x[15] * x[18];
    for (i = 0; i < 3; i++) x[16 + i] = x[16 + i] - d * x[13 + i];
}

/* The run's monitors at (t, x) in the Watch's order (hierlin/sim/events.py), as the Python loop
   computes them one state at a time: monitors = 1 the layer determinants
   (LinearizingController.monitor_values), 2 those and R(3,3), N1, f / (m g), sqrt(R11^2 + R21^2)
   (HierarchicalController.monitor_values, the controller's model in model_params); tension = 1
   the quad-load's cable tension with the held input u and the forces F (QuadLoad.monitor_values;
   RotorQuadLoad's: the applied thrust A t of the rotor states, for plant 2).
   The law's part comes from its fl_law_diagnostics (u, the determinants, v and, for 2, z_d''(t)).
   A state the law refuses gets NaN for the controller's monitors (the Watch hands it to the
   Python loop, which names the refusal). */
/* the cable tension of the quad-load with parameters pp at x under the thrust f, without
   external forces (QuadLoad.tension_unchecked), and (p, R e3) (its factor of f) */
static double fl_tension(const double *pp, const double *x, double f, double *pRe3)
{
    const double *p = x + 13, *w = x + 16;
    double q0 = x[0], q1 = x[1], q2 = x[2], q3 = x[3], m = pp[0] + pp[1];
    double re0 = 2 * (q1 * q3 + q0 * q2), re1 = 2 * (q2 * q3 - q0 * q1), re2 = 1 - 2 * (q1 * q1 + q2 * q2);  /* R e3 */
    double pd0 = w[1] * p[2] - w[2] * p[1], pd1 = w[2] * p[0] - w[0] * p[2], pd2 = w[0] * p[1] - w[1] * p[0];
    *pRe3 = p[0] * re0 + p[1] * re1 + p[2] * re2;
    return pp[1] * (pp[0] * pp[2] * (pd0 * pd0 + pd1 * pd1 + pd2 * pd2) - f * *pRe3) / m;
}

/* R(3,3) and sqrt(R11^2 + R21^2) (|cos pitch|) of x's attitude */
static void fl_tilt(const double *x, double *R33, double *cos_pitch)
{
    double q0 = x[0], q1 = x[1], q2 = x[2], q3 = x[3];
    double R11 = 1.0 - 2.0 * (q2 * q2 + q3 * q3), R21 = 2.0 * (q1 * q2 + q0 * q3);
    *R33 = 1.0 - 2.0 * (q1 * q1 + q2 * q2);
    *cos_pitch = sqrt(R11 * R11 + R21 * R21);
}

static void fl_monitors(const double *fc, const fl_law *s, const fl_law_state *st, double t, const double *x,
                        const double *uh, const double *F, double *g)
{
    int mk = (int)fc[FL_MONITORS], n = 0, i;
    if (mk) {
        double u[NU], dets[NL], v[NOUT], zdd = 0.0;
        int rc = fl_law_diagnostics(s, st, t, x, mk == 2, u, dets, v, &zdd);
        for (i = 0; i < NL; i++) g[n++] = rc ? NAN : dets[i];
        if (mk == 2) {
            const double *mp = fc + FL_MODEL_PARAMS;
            double R33, cos_pitch;
            fl_tilt(x, &R33, &cos_pitch);
            g[n++] = R33;
            g[n++] = rc ? NAN : v[0] + mp[3] + zdd;
            g[n++] = rc ? NAN : u[0] / ((mp[0] + mp[1]) * mp[3]);
            g[n++] = cos_pitch;
        }
    }
    if (fc[FL_TENSION] != 0.0) {
        const double *pp = fc + FL_PARAMS, *p = x + 13;
        double m = pp[0] + pp[1], T, pRe3, f = uh[0];
        if (fc[FL_PLANT] == 2.0) {
            const double *A = fc + FL_ALLOC;
            f = A[0] * x[19] + A[1] * x[20] + A[2] * x[21] + A[3] * x[22];
        }
        T = fl_tension(pp, x, f, &pRe3);
        if (F) T = T + (-pp[1] * (p[0] * F[3] + p[1] * F[4] + p[2] * F[5]) + pp[0] * (p[0] * F[0] + p[1] * F[1] + p[2] * F[2])) / m;
        g[n++] = T;
    }
}

/* A supervisor's hand-back test at an instant its primary (the law) flew
   (SupervisedController._hand_back): the seven normalized conditions of
   hierlin.control.supervised.CONDITIONS at the measured state x with the law's input u — R(3,3),
   N1 / g and f / (m g) from the law's monitors (its state after the step, the model's
   parameters), -p3, -(p, R e3), |cos pitch|, the model's tension / (m_L g) with u — each at least
   its exit floor (the context's exit_floors) by 1e-9 relative, else 1: the C loop stops, and the
   Python loop flies the run from its start with the supervisor, which decides (C and Python
   agree to rounding). */
static int fl_hand_back(const double *fc, const fl_law *s, const fl_law_state *st, double t, const double *x,
                        const double *u)
{
    const double *mp = fc + FL_MODEL_PARAMS, *floor_ = fc + FL_EXIT_FLOORS;
    double uf[NU], dets[NL], v[NOUT], zdd = 0.0, c[7], pRe3, T;
    int i;
    if (fl_law_diagnostics(s, st, t, x, 1, uf, dets, v, &zdd) != 0) return 1;  /* the law refuses x */
    T = fl_tension(mp, x, u[0], &pRe3);
    fl_tilt(x, &c[0], &c[5]);
    c[1] = (v[0] + mp[3] + zdd) / mp[3];
    c[2] = -x[15];
    c[3] = -pRe3;
    c[4] = uf[0] / ((mp[0] + mp[1]) * mp[3]);
    c[6] = T / (mp[1] * mp[3]);
    for (i = 0; i < 7; i++)
        if (!(c[i] >= floor_[i] + 1e-9 * fmax(1.0, fabs(floor_[i])))) return 1;
    return 0;
}

/* the Watch's tests of one step (Watch.first_event): a monitor non-finite, zero or of another
   sign than at the step's start, or below margin times its initial magnitude */
static int fl_event(const double *fc, const double *g0, const double *gp, const double *g)
{
    int i, n = (int)fc[FL_N_MONITORS];
    double margin = fc[FL_MARGIN];
    for (i = 0; i < n; i++) {
        double a = gp[i], b = g[i];
        if (!isfinite(b) || b == 0.0 || (b > 0.0) != (a > 0.0) || (a == 0.0)) return 1;
        if (margin != 0.0 && fabs(b) / fabs(g0[i]) < margin) return 1;
    }
    return 0;
}

/* One flight. T (n_int + 1), X ((n_int + 1) x nxp; nxp = fl_nxp(fc)), U (n_int x NU, the applied inputs), FR
   ((n_int + 1) x 6, the forces at the instants; NULL: not wanted). Returns the FL_STATUS; *kstop
   the instant where it stopped, *nsaved the samples written, *nrhs the right-hand sides. */
static int fly_one(const double *x0, const double *fc, const fl_law *s, const double *noise, const double *rtab,
                   double *T, double *X, double *U, double *FR, double *G, Py_ssize_t *kstop, Py_ssize_t *nsaved,
                   long *nrhs)
{
    const Py_ssize_t nm = (Py_ssize_t)fc[FL_N_MONITORS];
    double Fm[6];
    const int forced = fc[FL_DISTURBANCE] != 0.0 || fc[FL_AERO] != 0.0, rotors = fc[FL_PLANT] == 2.0;
    const int nxp = fl_nxp(fc);
    const size_t nb = nxp * sizeof(double);
    Py_ssize_t n_int = (Py_ssize_t)fc[FL_N_INT], delay = (Py_ssize_t)fc[FL_DELAY], k;
    double dt = fc[FL_DT], t_end = fc[FL_T_END], ms = fc[FL_MAX_SUBSTEP];
    double x[FL_NXP], xm[FL_NXP], xn[FL_NXP], u[NU], tc[4];
    int i, status = FL_STATUS_COMPLETED;
    const double *std = fc + FL_STD;
    fl_law_state own, *st = fl_law_start(s, &own);
    *nrhs = 0;
    *kstop = n_int;
    memcpy(x, x0, nb);
    T[0] = 0.0;
    memcpy(X, x, nb);
    if (FR && forced && fl_all_forces(fc, rtab, 0.0, x, FR)) { *kstop = 0; *nsaved = 1; return FL_STATUS_NO_TABLE_ROW; }
    for (k = 0; k < n_int; k++) {
        double t = k * dt, t_next, span, h, nsub_d;
        long nsub;
        if (delay) memcpy(xm, X + nxp * (k - delay > 0 ? k - delay : 0), nb);
        else memcpy(xm, x, nb);
        if (fc[FL_NOISE] != 0.0) {
            for (i = 0; i < nxp; i++) xm[i] = xm[i] + std[i] * noise[k * nxp + i];
            fl_project(xm);   /* the rotor thrusts have no constraint (RotorQuadLoad.project) */
        }
        if (fl_control(fc, s, st, t, xm, u)) { status = FL_STATUS_REFUSED; *kstop = k; break; }
        for (i = 0; i < NU; i++) if (!isfinite(u[i])) break;
        if (i < NU) { status = FL_STATUS_REFUSED; *kstop = k; break; }
        if (fc[FL_HAND_BACK] != 0.0 && fl_hand_back(fc, s, st, t, xm, u)) { status = FL_STATUS_REFUSED; *kstop = k; break; }
        if (fc[FL_LIMITS] != 0.0) {
            double lo = fc[FL_F_MIN], hi = fc[FL_F_MAX];
            if (lo > u[0]) u[0] = lo;      /* min(max(f, f_min), f_max), as Python's min and max */
            if (hi < u[0]) u[0] = hi;
            for (i = 0; i < 3 && 1 + i < NU; i++) {   /* [f, M]: a law of 4 inputs (fl_bad_context) */
                double m = fc[FL_M_MAX + i];
                if (u[1 + i] < -m) u[1 + i] = -m;
                if (u[1 + i] > m) u[1 + i] = m;
            }
        }
        memcpy(U + k * NU, u, sizeof u);
        if (G && k == 0) {  /* the start's monitors, with the first input */
            if (forced && fl_all_forces(fc, rtab, 0.0, x, Fm)) { status = FL_STATUS_NO_TABLE_ROW; *kstop = 0; break; }
            fl_monitors(fc, s, st, 0.0, x, u, forced ? Fm : NULL, G);
        }
        t_next = (k + 1) * dt;
        if (t_end < t_next) t_next = t_end;
        span = t_next - t;
        nsub_d = ceil(span / ms - 1e-9);
        nsub = nsub_d < 1.0 ? 1 : (long)nsub_d;
        h = span / nsub;
        memcpy(xn, x, nb);
#if NU == 4
        if (rotors) fl_rotor_command(fc, u, tc);  /* plant.c: allocation, saturation */
#endif
        status = fl_hold_n(fl_rhs, nxp, fc, rtab, t, h, nsub, rotors ? tc : u, xn);  /* plant.c */
        *nrhs += 4 * nsub;
        if (status) { *kstop = k; break; }
        memcpy(x, xn, nb);
        T[k + 1] = t_next;
        memcpy(X + (k + 1) * nxp, x, nb);
        if (forced && (FR || G) && fl_all_forces(fc, rtab, t_next, x, FR ? FR + 6 * (k + 1) : Fm)) {
            status = FL_STATUS_NO_TABLE_ROW; *kstop = k + 1; break;
        }
        if (G) {
            fl_monitors(fc, s, st, t_next, x, u, forced ? (FR ? FR + 6 * (k + 1) : Fm) : NULL, G + nm * (k + 1));
            if (fl_event(fc, G, G + nm * k, G + nm * (k + 1))) { status = FL_STATUS_EVENT; *kstop = k + 1; break; }
        }
    }
    *nsaved = (status ? *kstop : n_int) + 1;
    if (status == FL_STATUS_REFUSED && *kstop == 0) *nsaved = 1;
    return status;
}

/* the monitors a context asks fl_monitors for: the law's (1: its NL determinants; 2: those and
   four more) and the tension */
static Py_ssize_t fl_monitor_count(const double *fc)
{
    int mk = (int)fc[FL_MONITORS];
    return (mk == 1 ? NL : mk == 2 ? NL + 4 : 0) + (fc[FL_TENSION] != 0.0 ? 1 : 0);
}

/* NULL where the flight context is one fly_one can fly, else what is wrong with it: the instants
   (n_int >= 1, dt, max_substep > 0), the delay (whole periods, >= 0), the monitors (n_monitors the
   count that monitors and tension ask for, so that G is as long as what is written into it) */
static const char *fl_bad_context(const double *fc)
{
    double d = fc[FL_DELAY], mk = fc[FL_MONITORS];
    if (!(fc[FL_N_INT] >= 1.0) || !(fc[FL_DT] > 0.0) || !(fc[FL_MAX_SUBSTEP] > 0.0) || !(fc[FL_T_END] > 0.0))
        return "the context's n_int, dt, max_substep and t_end must be positive";
    if (!(d >= 0.0) || d != floor(d) || d > 1e15)
        return "the context's delay must be a whole number of periods, 0 or more";
    if (!(mk == 0.0 || mk == 1.0 || mk == 2.0) || fc[FL_N_MONITORS] != (double)fl_monitor_count(fc))
        return "the context's n_monitors must be the count its monitors and tension ask for";
    if (NU != 4 && (fc[FL_PLANT] != 0.0 || fc[FL_LIMITS] != 0.0))
        return "the quad-load plants and the actuator limits take u = [f, M1, M2, M3]: a law of 4 inputs";
    return NULL;
}

/* fly(x0, fctx, ctx, noise, rtab, T, X, U, FR, G) -> (status, k_stop, n_saved, n_rhs);
   noise (n_int x nxp), rtab (n_table x 6, then the turbulence's series), FR and G ((n_int + 1) x n_monitors) may be None where
   the flight has none. */
static PyObject *py_fly(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer b[10];
    int have[10] = {0}, i, status = 0;
    fl_law s;
    Py_ssize_t n_int, kstop = 0, nsaved = 0, need[10], nxp;
    long nrhs = 0;
    int tab;
    const char *names[10] = {"x0", "fctx", "ctx", "noise", "rtab", "T", "X", "U", "FR", "G"};
    if (nargs != 10) { PyErr_SetString(PyExc_TypeError, "fly: 10 arguments"); return NULL; }
    if (getbuf(args[1], &b[1], 0, FL_STD + NX, "fctx")) return NULL;
    have[1] = 1;
    {
        const double *fc = (const double *)b[1].buf;
        if (b[1].len / 8 < FL_STD + fl_nxp(fc)) {
            PyErr_SetString(PyExc_TypeError, "fly: fctx must hold a standard deviation for every state entry");
            goto fail;
        }
        const char *why = fl_bad_context(fc);
        if (why) {
            PyErr_Format(PyExc_ValueError, "fly: %s", why);
            goto fail;
        }
        nxp = fl_nxp(fc);
        n_int = (Py_ssize_t)fc[FL_N_INT];
        need[4] = fc[FL_TURBULENCE] != 0.0 ? 6 * (Py_ssize_t)fc[FL_TURB_ROW] + 3 * (Py_ssize_t)fc[FL_TURB_N]
                                            : 6 * (Py_ssize_t)fc[FL_N_TABLE];
        tab = fc[FL_N_TABLE] > 0 || fc[FL_TURBULENCE] != 0.0;
    }
    need[0] = nxp; need[2] = 1; need[3] = n_int * nxp;
    need[5] = n_int + 1; need[6] = (n_int + 1) * nxp; need[7] = n_int * NU; need[8] = 6 * (n_int + 1);
    need[9] = (n_int + 1) * (Py_ssize_t)((const double *)b[1].buf)[FL_N_MONITORS];
    for (i = 0; i < 10; i++) {
        if (i == 1 || args[i] == Py_None) continue;
        if (getbuf(args[i], &b[i], i >= 5 || (i == 2 && FL_CTX_WRITABLE), need[i] > 0 ? need[i] : 1, names[i]))
            goto fail;
        have[i] = 1;
    }
    if (!have[0] || !have[2] || !have[5] || !have[6] || !have[7]
        || (((const double *)b[1].buf)[FL_NOISE] != 0.0 && !have[3])
        || (tab && !have[4])
        || (((const double *)b[1].buf)[FL_N_MONITORS] > 0 && !have[9])) {
        PyErr_SetString(PyExc_TypeError, "fly: x0, ctx, T, X, U are required, and noise / rtab / G where the context has them");
        goto fail;
    }
    if (fl_law_parse((const double *)b[2].buf, b[2].len / 8, 0, &s)) {
        for (i = 0; i < 10; i++) if (have[i]) PyBuffer_Release(&b[i]);
        return fl_law_bad();
    }
    {
        const double *fc = (const double *)b[1].buf;
        Py_BEGIN_ALLOW_THREADS
        status = fly_one((const double *)b[0].buf, fc, &s, have[3] ? (const double *)b[3].buf : NULL,
                         have[4] ? (const double *)b[4].buf : NULL, (double *)b[5].buf, (double *)b[6].buf,
                         (double *)b[7].buf, have[8] ? (double *)b[8].buf : NULL, have[9] ? (double *)b[9].buf : NULL,
                         &kstop, &nsaved, &nrhs);
        Py_END_ALLOW_THREADS
    }
    for (i = 0; i < 10; i++) if (have[i]) PyBuffer_Release(&b[i]);
    return Py_BuildValue("(innl)", status, kstop, nsaved, nrhs);
fail:
    for (i = 0; i < 10; i++) if (have[i]) PyBuffer_Release(&b[i]);
    return NULL;
}

/* fly_batch(X0, FCTX, ctx, NOISE, RTAB, T, X, U, FR, G, OUT, cap, nf, nthreads): N flights,
   flight i with x0 = X0[i], its context FCTX[i] (nf doubles each), its noise NOISE[i] (cap x NX)
   and its random force table RTAB[i] (ntab x 6; ntab, the largest n_table of the batch, is
   RTAB's length / (6 N)), writing T[i] (cap + 1), X[i] ((cap + 1) x NX), U[i] (cap x NU),
   FR[i] ((cap + 1) x 6), G[i] ((cap + 1) x n_monitors; every flight has the same monitors) and
   OUT[i] = (status, k_stop, n_saved, n_rhs). cap: the largest n_int of the batch. One flight per
   OpenMP task (omp_owner decides, as for control_batch). */
static PyObject *py_fly_batch(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer b[11];
    int have[11] = {0}, i, nthreads;
    fl_law s;
    Py_ssize_t N, cap, nf, ntab = 0, f, nm;
    const char *names[11] = {"X0", "FCTX", "ctx", "NOISE", "RTAB", "T", "X", "U", "FR", "G", "OUT"};
    if (nargs != 14) { PyErr_SetString(PyExc_TypeError, "fly_batch: 14 arguments"); return NULL; }
    cap = PyLong_AsSsize_t(args[11]);
    nf = PyLong_AsSsize_t(args[12]);
    nthreads = (int)PyLong_AsLong(args[13]);
    if (PyErr_Occurred()) return NULL;
    if (nf < FL_STD + NX || cap < 1) { PyErr_SetString(PyExc_ValueError, "fly_batch: bad cap or context size"); return NULL; }
    if (getbuf(args[0], &b[0], 0, NX, "X0")) return NULL;
    have[0] = 1;
    N = b[0].len / (8 * NX);
    if (getbuf(args[1], &b[1], 0, N * nf, "FCTX")) goto fail;
    have[1] = 1;
    nm = (Py_ssize_t)((const double *)b[1].buf)[FL_N_MONITORS];
    {
        Py_ssize_t need[11] = {0, N * nf, 1, N * cap * NX, 6 * N, N * (cap + 1), N * (cap + 1) * NX,
                               N * cap * NU, N * (cap + 1) * 6, N * (cap + 1) * (nm > 0 ? nm : 1), 4 * N};
        for (i = 2; i < 11; i++) {
            if (args[i] == Py_None) continue;
            if (getbuf(args[i], &b[i], i >= 5, need[i], names[i])) goto fail;
            have[i] = 1;
        }
    }
    if (!have[1] || !have[2] || !have[5] || !have[6] || !have[7] || !have[10] || (nm > 0 && !have[9])) {
        PyErr_SetString(PyExc_TypeError, "fly_batch: X0, FCTX, ctx, T, X, U, OUT are required, and G with monitors");
        goto fail;
    }
    if (have[4]) ntab = b[4].len / (8 * 6 * N);
    for (f = 0; f < N; f++) {
        const double *fc = (const double *)b[1].buf + f * nf;
        const char *why = fl_bad_context(fc);
        if (why) {
            PyErr_Format(PyExc_ValueError, "fly_batch: flight %zd: %s", f, why);
            goto fail;
        }
        if (fc[FL_PLANT] == 2.0) {
            PyErr_SetString(PyExc_ValueError, "fly_batch: a flight with rotors is flown by fly (one at a time)");
            goto fail;
        }
        if (fc[FL_N_INT] > cap || fc[FL_N_INT] < 1 || (fc[FL_NOISE] != 0.0 && !have[3])
            || (fc[FL_N_TABLE] > 0 && (!have[4] || fc[FL_N_TABLE] > ntab)) || fc[FL_N_MONITORS] != (double)nm) {
            PyErr_Format(PyExc_ValueError, "fly_batch: flight %zd's context does not fit the buffers", f);
            goto fail;
        }
    }
    if (fl_law_parse((const double *)b[2].buf, b[2].len / 8, 1, &s)) {
        for (i = 0; i < 11; i++) if (have[i]) PyBuffer_Release(&b[i]);
        return fl_law_bad();
    }
    {
        const double *X0 = (const double *)b[0].buf, *FC = (const double *)b[1].buf;
        const double *NOISE = have[3] ? (const double *)b[3].buf : NULL, *RT = have[4] ? (const double *)b[4].buf : NULL;
        double *TT = (double *)b[5].buf, *XX = (double *)b[6].buf, *UU = (double *)b[7].buf;
        double *FR = have[8] ? (double *)b[8].buf : NULL, *GG = have[9] ? (double *)b[9].buf : NULL;
        double *OUT = (double *)b[10].buf;
        int parallel = nthreads > 1 && N > 1;
        if (parallel) {
            long me = (long)getpid();
            if (!omp_owner) omp_owner = me;
            else if (omp_owner != me) parallel = 0;
        }
        Py_BEGIN_ALLOW_THREADS
        if (nthreads < 1) nthreads = 1;
        #pragma omp parallel for schedule(dynamic, 1) num_threads(nthreads) if (parallel)
        for (f = 0; f < N; f++) {
            Py_ssize_t kstop = 0, nsaved = 0;
            long nrhs = 0;
            int st = fly_one(X0 + f * NX, FC + f * nf, &s, NOISE ? NOISE + f * cap * NX : NULL,
                             RT ? RT + f * ntab * 6 : NULL, TT + f * (cap + 1), XX + f * (cap + 1) * NX,
                             UU + f * cap * NU, FR ? FR + f * (cap + 1) * 6 : NULL,
                             GG ? GG + f * (cap + 1) * nm : NULL, &kstop, &nsaved, &nrhs);
            OUT[4 * f] = st; OUT[4 * f + 1] = (double)kstop; OUT[4 * f + 2] = (double)nsaved; OUT[4 * f + 3] = (double)nrhs;
        }
        Py_END_ALLOW_THREADS
    }
    for (i = 0; i < 11; i++) if (have[i]) PyBuffer_Release(&b[i]);
    Py_RETURN_NONE;
fail:
    for (i = 0; i < 11; i++) if (have[i]) PyBuffer_Release(&b[i]);
    return NULL;
}
