/* The robust hierarchical law's sampled-data step (hierlin/control/robust.py,
   RobustController.control_unchecked), operation for operation where it can be: the
   measurement filter, the prediction through the measurement delay, the estimate of the
   chains' defects and corrections, the integral action with its window, the Simpson average
   over the predicted period. Package data of hierlin.codegen.robust_c, which puts before it
   the reference (@N@_reference), the kernel (@N@_kernel), the plant (hl_quadload) and the
   design's constants (RB_*); @N@ is the export's name, @NAME@ its upper case.

   Each option's code is under #if RB_MAY(RB_flag) and, inside, if (RB_flag): the export defines
   RB_MAY(f) as f and the flags as 0 or 1, so the preprocessor drops an option that is off; the
   extension defines RB_MAY(f) as 1 and reads the flags from the plan, so laws that differ only
   in their options share one build. */

/* ------------------------------------------------------------------ ring buffers */
static int rb_meas_slot(const struct @N@_robust_state *s, int k) { return (s->meas_first + k) % RB_W; }
static int rb_input_slot(const struct @N@_robust_state *s, int k) { return (s->inputs_first + k) % RB_HIST; }

static void rb_copy(double *dst, const double *src, int n)
{
    int i;
    for (i = 0; i < n; i++) dst[i] = src[i];
}

/* ------------------------------------------------------------------ the model */
/* RK4 substeps of the model with u held (sampled.py's hold_interval, plant.c's fl_hold_n):
   n_sub = max(1, ceil(span / max_substep - 1e-9)) of span / n_sub; 0 when a substep is not finite */
static int rb_advance(const double *x, const double *u, double t, double span, double *out)
{
    double n_sub = ceil(span / RB_MAX_SUBSTEP - 1e-9), h, tmp[19], k1[19], k2[19], k3[19], k4[19];
    long j, n;
    int i;
    if (n_sub < 1.0) n_sub = 1.0;
    n = (long)n_sub;
    h = span / n;
    rb_copy(out, x, 19);
    /* the nominal model has no forces of time: the substep's instants are not read */
#define RB_EVAL(tt, xx, dd) ((void)(tt), hl_quadload(RB_PP, (xx), u, (dd)), 0)
    for (j = 0; j < n; j++) {
        HL_RK4_SUBSTEP(19, out, t + j * h, h, tmp, k1, k2, k3, k4, RB_EVAL, return 0);  /* rk4.c */
        for (i = 0; i < 19; i++) if (!isfinite(out[i])) return 0;
    }
#undef RB_EVAL
    return 1;
}

/* the input the loop holds: the limits applied (ActuatorLimits.apply) */
static void rb_held(const double *u, double *out)
{
    int i;
    rb_copy(out, u, 4);
#if RB_MAY(RB_HAS_LIMITS)
    if (RB_HAS_LIMITS) {
        out[0] = out[0] < RB_F_MIN ? RB_F_MIN : out[0];
        out[0] = out[0] > RB_F_MAX ? RB_F_MAX : out[0];
        for (i = 1; i < 4; i++) {
            out[i] = out[i] < -RB_M_MAX[i - 1] ? -RB_M_MAX[i - 1] : out[i];
            out[i] = out[i] > RB_M_MAX[i - 1] ? RB_M_MAX[i - 1] : out[i];
        }
    }
#else
    (void)i;
#endif
}

/* the model from x at ta to tb >= ta through the inputs held at the instants in between
   (RobustController._propagate); 0 where an input of the span is not in the history */
/* the held inputs of the instants in [ta, tb): their count, the first's place in the ring's
   order in *first (-1: none; RobustController._held_between) */
static int rb_held_between(const struct @N@_robust_state *s, double ta, double tb, int *first)
{
    double eps = 1e-9 * fmax(1.0, fabs(tb));
    int k, count = 0;
    *first = -1;
    for (k = 0; k < s->n_inputs; k++) {
        double ti = s->input_t[rb_input_slot(s, k)];
        if (ta - eps <= ti && ti < tb - eps) { if (*first < 0) *first = k; count++; }
    }
    return count;
}

static int rb_propagate(const struct @N@_robust_state *s, const double *x, double ta, double tb, double *out)
{
    double eps = 1e-9 * fmax(1.0, fabs(tb)), y[19];
    int k, first, count;
    rb_copy(out, x, 19);
    if (tb - ta <= eps) return 1;
    count = rb_held_between(s, ta, tb, &first);
    if (first < 0 || fabs(s->input_t[rb_input_slot(s, first)] - ta) > eps
        || count != (int)floor((tb - ta) / RB_T + 0.5)) return 0;
    for (k = first; k < first + count; k++) {
        int j = rb_input_slot(s, k);
        rb_copy(y, out, 19);
        if (!rb_advance(y, s->input_u[j], s->input_t[j], RB_T, out)) return 0;
    }
    return 1;
}

/* ------------------------------------------------------------------ the law */
static void rb_jet(double t, double *R) { @N@_reference(RB_REF_KIND, RB_RP, t, RB_K, R); }

/* h (4) from the state and the jet, the yaw error wrapped into (-pi, pi] */
static void rb_outputs(const double *R, const double *x, double *h)
{
    double e = atan2(2 * (x[0] * x[3] + x[1] * x[2]), 1 - 2 * (x[2] * x[2] + x[3] * x[3])) - R[3];
    e -= RB_TWO_PI * floor(e / RB_TWO_PI + 0.5);
    h[0] = x[9] - R[2]; h[1] = x[7] - R[0]; h[2] = x[8] - R[1]; h[3] = e;
}

/* the kernel with the gain rows F and the input bound (control_batch's control_one without the
   state checks) */
static int rb_kernel(const double *x, const double *ref, const double *F, double *u, double *dets, double *xi)
{
    int i, rc = @N@_kernel(x, ref, RB_P, F, u, dets, xi, 0);
    if (rc == 0) for (i = 0; i < 4; i++) if (!(fabs(u[i]) <= RB_UMAX[i])) rc = RB_INPUT_BOUND;
    return rc;
}

/* the gain rows of layer 2's integrating chains (RobustController._gains): F + (K_xi - F) = K_xi
   on the chains that integrate, so that the kernel's v = F xi is the integral law's K_xi xi */
static void rb_gains(const struct @N@_robust_state *s, double *F)
{
    int i, j;
    rb_copy(F, RB_F, 16);
    if (RB_NEEDS_XI)
        for (i = 1; i < 4; i++) if (s->integrating[i]) for (j = 0; j < 16; j++) F[j] += RB_DK[i][j];
}

/* the jet of a state with layer 1's shifts (RobustController._layer1):
   z_d^(2+k) += v1^(k) - P1[k] xi1, v1^(k) of the augmented chain (integrating) or P1[k] (xi1 + c) */
static void rb_layer1(const double *R, const double *x, const struct @N@_robust_state *s, double *Rs)
{
    double xi0 = x[9] - R[2], xi1 = x[12] - R[4 + 2], xt0 = xi0 + s->c_hat[0], xt1 = xi1 + s->c_hat[1];
    int k;
    rb_copy(Rs, R, RB_NREF);
    for (k = 0; k < RB_NJET; k++) {
        double jet = s->integrating[0] ? s->z[0] * RB_G1[k][0] + (xt0 * RB_G1[k][1] + xt1 * RB_G1[k][2])
                                       : xt0 * RB_P1[k][0] + xt1 * RB_P1[k][1];
        Rs[4 * (2 + k) + 2] += jet - (xi0 * RB_P1[k][0] + xi1 * RB_P1[k][1]);
    }
}

/* layer 2's shifts of the top reference derivatives (RobustController._layer2_shift), w (4):
   the parts that do not depend on xi (K_xi xi is the kernel's own v, rb_gains), one for every
   point of an evaluation */
static void rb_layer2(const struct @N@_robust_state *s, double *w)
{
    int i, j;
    for (i = 0; i < 4; i++) {
        double kc = 0.0, fc = 0.0;
        for (j = 0; j < 16; j++) { kc += RB_KC[i][j] * s->c_hat[j]; fc += RB_FC[i][j] * s->c_hat[j]; }
        w[i] = (s->integrating[i] ? RB_KZ[i] * s->z[i] + kc : fc) - s->d_hat[i];
    }
}

/* the shifts w on a jet, in place */
static void rb_shift(double *Rs, const double *w)
{
    Rs[4 * 6 + 0] += w[1];
    Rs[4 * 6 + 1] += w[2];
    Rs[4 * 2 + 3] += w[3];
}

/* u (n, 4) of the law at the states X with the jets R (RobustController._evaluate); dets of
   the first point when not NULL; the first failing point's code */
static int rb_evaluate(const struct @N@_robust_state *s, int n, const double (*X)[19], const double (*R)[RB_NREF],
                       double (*U)[4], double *dets0)
{
    double refs[RB_NREF], F[16], w[4], d[2];
    int p, rc;
    rb_gains(s, F);
    rb_layer2(s, w);
    for (p = 0; p < n; p++) {
        rb_layer1(R[p], X[p], s, refs);
        rb_shift(refs, w);
        if ((rc = rb_kernel(X[p], refs, F, U[p], d, 0)) != 0) return rc;
        if (s->d_hat[0] != 0.0) U[p][0] -= s->d_hat[0] / d[0];  /* layer 1's estimate cancelled in the thrust */
        if (p == 0 && dets0) { dets0[0] = d[0]; dets0[1] = d[1]; }
    }
    return 0;
}

/* the Simpson average u of the law over the next period along the prediction with the input
   held, PASSES times, and what the predictions add to the held input, off: the part of u that
   cancels the estimates (d1^ / beta1 in the thrust; u with the layer-2 estimates zero, minus
   u, in the moments) taken out again (RobustController._average, _offset). The law at the
   prediction's first point is the law at (t, x), evaluated once */
static int rb_average(struct @N@_robust_state *s, double t, const double *x, const double *R0, double *u,
                      double *off)
{
    double X[RB_NPOINTS][19], R[RB_NPOINTS][RB_NREF], U[RB_NPOINTS][4], u0[4], ua[4];
    int rc, j, i, pass;
    rb_copy(X[0], x, 19);
    rb_copy(R[0], R0, RB_NREF);
    if ((rc = rb_evaluate(s, 1, (const double (*)[19])X, (const double (*)[RB_NREF])R, U, s->dets)) != 0) return rc;
    rb_copy(u0, U[0], 4);
    rb_copy(u, u0, 4);
    for (i = 0; i < 4; i++) off[i] = 0.0;
    if (RB_OFFSETS && s->d_hat[0] != 0.0) off[0] = s->d_hat[0] / s->dets[0];
    if (RB_OFFSETS && (s->d_hat[1] != 0.0 || s->d_hat[2] != 0.0 || s->d_hat[3] != 0.0)) {
        double saved[3];
        for (i = 0; i < 3; i++) { saved[i] = s->d_hat[i + 1]; s->d_hat[i + 1] = 0.0; }
        rc = rb_evaluate(s, 1, (const double (*)[19])X, (const double (*)[RB_NREF])R, U, 0);
        for (i = 0; i < 3; i++) s->d_hat[i + 1] = saved[i];
        if (rc != 0) return rc;
        for (i = 1; i < 4; i++) off[i] = U[0][i] - u[i];
    }
#if RB_MAY(RB_AVERAGE)
    if (RB_AVERAGE) {
        const double h = RB_T / RB_SUBSTEPS;
        for (j = 1; j <= RB_SUBSTEPS; j++) rb_jet(t + h * j, R[j]);
        for (pass = 0; pass < RB_PASSES; pass++) {
            rb_copy(X[0], x, 19);
            rb_held(u, ua);
            for (i = 0; i < 4; i++) ua[i] += off[i];
            for (j = 0; j < RB_SUBSTEPS; j++)
                if (!rb_advance(X[j], ua, t + h * j, h, X[j + 1])) return 0;
            if ((rc = rb_evaluate(s, RB_SUBSTEPS, (const double (*)[19])(X + 1), (const double (*)[RB_NREF])(R + 1),
                                  U + 1, 0)) != 0)
                return rc;
            rb_copy(U[0], u0, 4);
            for (i = 0; i < 4; i++) {
                double a = 0.0;
                for (j = 0; j <= RB_SUBSTEPS; j++) a += RB_SIMPSON[j] * U[j][i];
                u[i] = a;
            }
        }
    }
#else
    (void)t; (void)j; (void)i; (void)pass; (void)ua;
#endif
    return 0;
}

/* ------------------------------------------------------------------ the measurement */
/* the measurement y (taken at tau) with x_L, q, p filtered (RobustController._filtered); the
   prior written where there is one (returns 1) */
static int rb_filtered(const struct @N@_robust_state *s, double tau, const double *y, double *out, double *prior)
{
    int j, i;
    double tp;
    rb_copy(out, y, 19);
    if (s->n_meas == 0) return 0;
    j = rb_meas_slot(s, s->n_meas - 1);
    tp = s->meas_t[j];
    if (!rb_propagate(s, s->meas_y[j], tp, tau, prior)) return 0;
#if RB_MAY(RB_FILTER)
    if (RB_FILTER) {
        const double k = RB_KAPPA, hT = 0.5 * (tau - tp), *xp = prior;
        double pos, a[4], b[3], q[4], pp[3], dw[3], nq, np_, sg, d;
        for (i = 0; i < 3; i++) {
            pos = xp[7 + i] + hT * (y[10 + i] - xp[10 + i]);
            out[7 + i] = pos + k * (y[7 + i] - pos);
        }
        for (i = 0; i < 4; i++) a[i] = xp[i];
        for (i = 0; i < 3; i++) b[i] = 0.5 * hT * (y[4 + i] - xp[4 + i]);
        q[0] = a[0] - (a[1] * b[0] + a[2] * b[1] + a[3] * b[2]);
        q[1] = a[0] * b[0] + a[1] + (a[2] * b[2] - a[3] * b[1]);
        q[2] = a[0] * b[1] + a[2] + (a[3] * b[0] - a[1] * b[2]);
        q[3] = a[0] * b[2] + a[3] + (a[1] * b[1] - a[2] * b[0]);
        sg = copysign(1.0, q[0] * y[0] + q[1] * y[1] + q[2] * y[2] + q[3] * y[3]);
        for (i = 0; i < 4; i++) q[i] = (1.0 - k) * q[i] + k * sg * y[i];
        nq = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
        for (i = 0; i < 4; i++) out[i] = q[i] / nq;
        for (i = 0; i < 3; i++) dw[i] = y[16 + i] - xp[16 + i];
        pp[0] = xp[13] + hT * (dw[1] * xp[15] - dw[2] * xp[14]);
        pp[1] = xp[14] + hT * (dw[2] * xp[13] - dw[0] * xp[15]);
        pp[2] = xp[15] + hT * (dw[0] * xp[14] - dw[1] * xp[13]);
        for (i = 0; i < 3; i++) pp[i] = (1.0 - k) * pp[i] + k * y[13 + i];
        np_ = sqrt(pp[0] * pp[0] + pp[1] * pp[1] + pp[2] * pp[2]);
        for (i = 0; i < 3; i++) { pp[i] /= np_; out[13 + i] = pp[i]; }
        d = y[16] * pp[0] + y[17] * pp[1] + y[18] * pp[2];
        for (i = 0; i < 3; i++) out[16 + i] = y[16 + i] - d * pp[i];
    }
#else
    (void)i;
#endif
    return 1;
}

#if RB_MAY(RB_ESTIMATE)
/* the chains' defects from the difference e of measured and predicted chain entries over H:
   e = Phi delta, Phi_{j, j+k} = H^(k+1) / (k+1)!, the rows 1..r-1 (robust.py's _defects) */
static void rb_defects(const double *e, double H, double *out)
{
    static const int O[4] = {0, 2, 8, 14}, D[4] = {2, 6, 6, 2};
    double phi[6];
    int c, i, j, k;
    for (i = 0; i < 16; i++) out[i] = 0.0;
    for (k = 0; k < 6; k++) { double f = 1.0; for (j = 2; j <= k + 1; j++) f *= j; phi[k] = pow(H, k + 1) / f; }
    for (c = 0; c < 4; c++) {
        int o = O[c] + 1, n = D[c] - 1;
        for (i = n - 1; i >= 0; i--) {
            double v = e[o + i];
            for (j = i + 1; j < n; j++) v -= phi[j - i] * out[o + j];
            out[o + i] = v / phi[0];
        }
    }
}

/* the estimates from the defects m over the horizon H (RobustController._update_estimates) */
static void rb_update_estimates(struct @N@_robust_state *s, const double *m, double H, const double *c_then)
{
    static const int O[4] = {0, 2, 8, 14}, D[4] = {2, 6, 6, 2}, TOP[4] = {1, 7, 13, 15};
    const double a = RB_ALPHA, b = RB_CORRECTION_INF ? 1.0 : 1.0 - exp(-RB_CORRECTION_BANDWIDTH * H);
    double new_c[16], top[4];
    int i, j;
    rb_copy(new_c, s->c_hat, 16);
    for (i = 0; i < 4; i++) top[i] = m[TOP[i]];
#if RB_MAY(RB_CORRECT)
    if (RB_CORRECT) {
        for (i = 0; i < 4; i++) {
            int o = O[i], r = D[i];
            for (j = 1; j <= r; j++) {
                double deriv, target;
                if (j == 1 || s->n_updates == 0) deriv = 0.0;
                else {
                    double raw = (new_c[o + j - 1] - c_then[o + j - 1]) / H;
                    s->dc[o + j - 1] += b * (raw - s->dc[o + j - 1]);
                    deriv = s->dc[o + j - 1];
                }
                target = m[o + j - 1] + deriv;
                if (j < r) new_c[o + j] = s->c_hat[o + j] + a * (target - s->c_hat[o + j]);
                else top[i] = target;
            }
        }
        rb_copy(s->c_hat, new_c, 16);
    }
#else
    (void)c_then; (void)b; (void)j; (void)O; (void)D;
#endif
    for (i = 0; i < 4; i++) s->d_hat[i] = s->d_hat[i] + a * (top[i] - s->d_hat[i]);
    s->n_updates++;
}

/* the estimate from the measurement yf (taken at tau) against its prediction from the
   measurement RB_W back (RobustController._estimate); a kernel failure's code */
static int rb_estimate(struct @N@_robust_state *s, double tau, const double *yf, const double *prior)
{
    double H, xp[19], R[RB_NREF], refs[RB_NREF], u[4], d[2], xi0[16], xi1[16], e[16], m[16], c_then[16];
    int j, i, rc;
    if (s->n_meas < RB_W) return 0;
    j = rb_meas_slot(s, 0);
    H = tau - s->meas_t[j];
    if (H <= 1e-9 * fmax(1.0, fabs(tau))) return 0;
    rb_copy(c_then, s->meas_c[j], 16);
    if (RB_W == 1 && prior) rb_copy(xp, prior, 19);
    else if (!rb_propagate(s, s->meas_y[j], s->meas_t[j], tau, xp)) return 0;
    rb_jet(tau, R);
    rb_layer1(R, yf, s, refs);
    if ((rc = rb_kernel(yf, refs, RB_F, u, d, xi0)) != 0) return rc;
    rb_layer1(R, xp, s, refs);
    if ((rc = rb_kernel(xp, refs, RB_F, u, d, xi1)) != 0) return rc;
    for (i = 0; i < 16; i++) e[i] = xi0[i] - xi1[i];
    rb_defects(e, H, m);
    {   /* the predictions held the estimates: add back the mean the horizon's inputs held */
        static const int TOP[4] = {1, 7, 13, 15};
        double sum[4] = {0.0, 0.0, 0.0, 0.0};
        int k, first, count = rb_held_between(s, s->meas_t[j], tau, &first);
        for (k = first; k < first + count; k++)
            for (i = 0; i < 4; i++) sum[i] += s->input_dhat[rb_input_slot(s, k)][i];
        if (count) for (i = 0; i < 4; i++) m[TOP[i]] += sum[i] / count;
    }
    rb_update_estimates(s, m, H, c_then);
    return 0;
}
#endif

/* ------------------------------------------------------------------ the entry points */
void @N@_robust_reset(struct @N@_robust_state *s)
{
    int i;
    for (i = 0; i < 4; i++) { s->z[i] = 0.0; s->integrating[i] = 0; s->d_hat[i] = 0.0; s->h_prev[i] = 0.0; }
    for (i = 0; i < 16; i++) { s->c_hat[i] = 0.0; s->dc[i] = 0.0; }
    for (i = 0; i < 19; i++) s->x_filtered[i] = 0.0;
    s->dets[0] = s->dets[1] = 0.0;
    s->n_updates = 0;
    s->started = 0;
    s->t_prev = s->t0 = 0.0;
    s->n = 0;
    s->gaps = 0;
    s->n_meas = s->meas_first = 0;
    s->n_inputs = s->inputs_first = 0;
}

int @N@_robust_step(struct @N@_robust_state *s, double t, const double x[19], double u[4])
{
    double dt = 0.0, tau, yf[19], prior[19], xa[19], R[RB_NREF], h[4], uu[4], off[4];
    int i, rc, have_prior, slot;
    if (!isfinite(t)) return @NAME@_BAD_INPUT;
    for (i = 0; i < 19; i++) if (!isfinite(x[i])) return @NAME@_BAD_INPUT;
    if (s->started && !(t - s->t_prev > 0)) return @NAME@_NOT_INCREASING;
    if (s->started) dt = t - s->t_prev;
    if (!s->started || fabs(dt - RB_T) > 1e-9 * fmax(1.0, fabs(t))) {
        /* not one period after the last instant: the filter, the estimate's window and the
           delay's history start again here (the integral takes the gap whole) */
        if (s->started) s->gaps++;
        s->n_meas = s->meas_first = 0;
        s->n_inputs = s->inputs_first = 0;
        s->t0 = t;
        s->n = 0;
    }
    tau = s->n >= RB_DELAY ? t - RB_DELAY * RB_T : s->t0;   /* when the measurement was taken */
    have_prior = rb_filtered(s, tau, x, yf, prior);
#if RB_MAY(RB_ESTIMATE)
    if (RB_ESTIMATE && (rc = rb_estimate(s, tau, yf, have_prior ? prior : 0)) != 0) return rc;
#else
    (void)have_prior;
#endif
    if (!rb_propagate(s, yf, tau, t, xa)) rb_copy(xa, yf, 19);
    rb_jet(t, R);
    rb_outputs(R, xa, h);
#if RB_MAY(RB_INTEGRAL)
    for (i = 0; i < 4 && RB_INTEGRAL; i++) {
        double ab = fabs(h[i]);
        int start = !s->integrating[i] && ab <= RB_WINDOW[i];
        int stop = s->integrating[i] && ab > 2.0 * RB_WINDOW[i];
        if (start || stop) s->z[i] = 0.0;
        s->integrating[i] = (s->integrating[i] || start) && !stop;
        if (s->started) s->z[i] = s->z[i] + 0.5 * dt * (s->h_prev[i] + h[i]) * ((s->integrating[i] && !(start || stop)) ? 1.0 : 0.0);
    }
#endif
    if ((rc = rb_average(s, t, xa, R, uu, off)) != 0) return rc;
    if (s->n_meas > 0 && fabs(s->meas_t[rb_meas_slot(s, s->n_meas - 1)] - tau) <= 1e-9 * fmax(1.0, fabs(t)))
        s->n_meas--;  /* the same instant measured again (the delay's start): the latest counts */
    if (s->n_meas == RB_W) { s->meas_first = (s->meas_first + 1) % RB_W; s->n_meas--; }
    slot = rb_meas_slot(s, s->n_meas++);
    s->meas_t[slot] = tau;
    rb_copy(s->meas_y[slot], yf, 19);
    rb_copy(s->meas_c[slot], s->c_hat, 16);
    if (s->n_inputs == RB_HIST) { s->inputs_first = (s->inputs_first + 1) % RB_HIST; s->n_inputs--; }
    slot = rb_input_slot(s, s->n_inputs++);
    s->input_t[slot] = t;
    rb_held(uu, s->input_u[slot]);
    for (i = 0; i < 4; i++) {
        s->input_u[slot][i] += off[i];
        s->input_dhat[slot][i] = RB_OFFSETS ? s->d_hat[i] : 0.0;
    }
    s->n++;
    for (i = 0; i < 4; i++) s->h_prev[i] = h[i];
    s->t_prev = t;
    s->started = 1;
    rb_copy(s->x_filtered, yf, 19);
    for (i = 0; i < 4; i++) u[i] = uu[i];
    return 0;
}
