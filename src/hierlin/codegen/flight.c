/* The compiled flight of a linearizing law (hierlin/sim/flight.py): the law's hooks of the shared
   loop (flight_loop.c, appended after this file): the controller's compiled kernel
   (control_one, glue.c) at each control instant, or SampledDataController's Simpson average
   along its RK4 prediction; its ctx is the kernel's (parse_ctx); no state of its own. */

typedef ctx_t fl_law;
typedef int fl_law_state;   /* a static law has no state */
#define fl_law_parse(buf, n, batch, law) parse_ctx((buf), (n), (law))
#define fl_law_bad bad_ctx
#define FL_OWN_RHS(x, u, xd) (hl_dynamics((x), (u), (xd)), 0)
#define FL_CTX_WRITABLE 0   /* the kernel's ctx is read only */

static fl_law_state *fl_law_start(const fl_law *s, fl_law_state *own)
{
    (void)s;
    *own = 0;
    return own;
}

/* the controller's model in SampledDataController's prediction: the quad-load with the
   model's parameters (model = 1), else the kernel's own dynamics */
static void fl_model(const double *fc, const double *x, const double *u, double *xd)
{
    if (fc[FL_MODEL] != 0.0) hl_quadload(fc + FL_MODEL_PARAMS, x, u, xd);
    else hl_dynamics(x, u, xd);
}

/* the law at a control instant: the kernel (control_unchecked), or SampledDataController's
   Simpson average along its RK4 prediction with the controller's model */
static int fl_control(const double *fc, const ctx_t *s, fl_law_state *st, double t, const double *x, double *u)
{
    double dets[NL];
    int n = (int)fc[FL_SUBSTEPS], i, j, rc;
    (void)st;
    if (n == 0) return control_one(t, x, NULL, s, u, dets, 0, NULL, NULL);
    {
        double h = fc[FL_H_PRED], us[FL_MAX_SUBSTEPS + 1][NU], ua[NU];
        double xx[NX], tmp[NX], k1[NX], k2[NX], k3[NX], k4[NX];
        const double *w = fc + FL_WEIGHTS;
        if ((rc = control_one(t, x, NULL, s, us[0], dets, 0, NULL, NULL))) return rc;
        memcpy(xx, x, sizeof xx);
        for (j = 0; j < n; j++) {
            double tj = t + j * h;
            fl_model(fc, xx, us[j], k1);
            for (i = 0; i < NX; i++) tmp[i] = xx[i] + h / 2 * k1[i];
            if ((rc = control_one(tj + h / 2, tmp, NULL, s, ua, dets, 0, NULL, NULL))) return rc;
            fl_model(fc, tmp, ua, k2);
            for (i = 0; i < NX; i++) tmp[i] = xx[i] + h / 2 * k2[i];
            if ((rc = control_one(tj + h / 2, tmp, NULL, s, ua, dets, 0, NULL, NULL))) return rc;
            fl_model(fc, tmp, ua, k3);
            for (i = 0; i < NX; i++) tmp[i] = xx[i] + h * k3[i];
            if ((rc = control_one(tj + h, tmp, NULL, s, ua, dets, 0, NULL, NULL))) return rc;
            fl_model(fc, tmp, ua, k4);
            for (i = 0; i < NX; i++) xx[i] = xx[i] + h / 6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]);
            if ((rc = control_one(tj + h, xx, NULL, s, us[j + 1], dets, 0, NULL, NULL))) return rc;
        }
        for (i = 0; i < NU; i++) {
            double acc = 0.0;
            for (j = 0; j <= n; j++) acc += w[j] * us[j][i];
            u[i] = acc;
        }
    }
    return 0;
}


/* the monitors' part of the law at (t, x) (flight_loop.c's fl_monitors): the kernel's u, its
   determinants and v, and z_d''(t) from the reference's C form */
static int fl_law_diagnostics(const fl_law *s, const fl_law_state *st, double t, const double *x, int want_zdd,
                              double *u, double *dets, double *v, double *zdd)
{
    int rc = control_one(t, x, NULL, s, u, dets, 0, NULL, v);
    (void)st;
    if (want_zdd) {
        double ref[4 * (KREF + 1)];
        hl_reference(s->kind, s->rp, t, KREF, ref);
        *zdd = ref[4 * 2 + 2];
    }
    return rc;
}

