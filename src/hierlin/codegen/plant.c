/* The quad-load plant held over one control period, shared by the compiled flight (flight.c,
   in every controller's extension) and the plant's own hold extension (hold.c, for the Python
   sample-and-hold loop hierlin/sim/sampled.py): the external forces, the plant's xdot with the
   flight context's parameters and forces, and the RK4 substeps of sampled.py's hold_interval,
   operation for operation; the rotors and motors of a RotorQuadLoad (hierlin/vehicles/rotors.py's
   saturate and rotorcraft.py's dynamics) and the drag and wind of an Aerodynamics
   (hierlin/vehicles/wind.py), operation for operation too. Needs NX, the flight context's offsets (FL_*, hierlin/codegen/abi.py)
   and the generated plant (hl_quadload, hl_quadload_forced) before it. */

/* the external forces F = [F_L, F_B] at t (Disturbance.forces): constant, (1 - cos) gust, the
   random table's row floor(t / random_hold); -1 when the table is too short */
static int fl_forces(const double *fc, const double *rtab, double t, double *F)
{
    int i;
    double gs = fc[FL_GUST_START], gd = fc[FL_GUST_DURATION];
    for (i = 0; i < 3; i++) { F[i] = fc[FL_LOAD + i]; F[3 + i] = fc[FL_DRONE + i]; }
    if (gd > 0 && gs <= t && t <= gs + gd) {
        double s = 0.5 * (1 - cos(2 * 3.141592653589793 * (t - gs) / gd));
        for (i = 0; i < 3; i++) { F[i] = F[i] + s * fc[FL_GUST_LOAD + i]; F[3 + i] = F[3 + i] + s * fc[FL_GUST_DRONE + i]; }
    }
    if (fc[FL_RANDOM_LOAD] != 0.0 || fc[FL_RANDOM_DRONE] != 0.0) {
        double kk = floor(t / fc[FL_RANDOM_HOLD]);
        const double *r;
        if (!(kk >= 0.0 && kk < fc[FL_N_TABLE])) return -1;
        r = rtab + 6 * (Py_ssize_t)kk;
        for (i = 0; i < 3; i++) {
            F[i] = F[i] + fc[FL_RANDOM_LOAD] * r[i];
            F[3 + i] = F[3 + i] + fc[FL_RANDOM_DRONE] * r[3 + i];
        }
    }
    return 0;
}

/* the wind at t (Wind.velocity): mean, (1 - cos) gust, Dryden turbulence interpolated linearly
   on its grid (Dryden.velocity; the series is the table's rows from turb_row on, 3 per point) */
static void fl_wind(const double *fc, const double *rtab, double t, double *w)
{
    int i;
    double gs = fc[FL_WIND_GUST_START], gd = fc[FL_WIND_GUST_DURATION];
    for (i = 0; i < 3; i++) w[i] = fc[FL_WIND_MEAN + i];
    if (gs <= t && t <= gs + gd) {
        double s = 0.5 * (1 - cos(2 * 3.141592653589793 * (t - gs) / gd));
        for (i = 0; i < 3; i++) w[i] = w[i] + s * fc[FL_WIND_GUST + i];
    }
    if (fc[FL_TURBULENCE] != 0.0) {
        const double *U = rtab + 6 * (Py_ssize_t)fc[FL_TURB_ROW], *ax = fc + FL_WIND_AXES;
        double dt = fc[FL_TURB_DT], a, v[3];
        Py_ssize_t k = (Py_ssize_t)(t / dt), kmax = (Py_ssize_t)fc[FL_TURB_N] - 2;
        if (k > kmax) k = kmax;
        if (k < 0) k = 0;
        a = (t - k * dt) / dt;
        for (i = 0; i < 3; i++) v[i] = U[3 * k + i] * (1 - a) + U[3 * (k + 1) + i] * a;
        for (i = 0; i < 3; i++) w[i] = w[i] + (ax[3 * i] * v[0] + ax[3 * i + 1] * v[1] + ax[3 * i + 2] * v[2]);
    }
}

/* drag on the load and the drone through their airspeeds (Aerodynamics.forces): F = [F_L, F_B] */
static void fl_aero(const double *fc, const double *rtab, double t, const double *x, double *F)
{
    double q0 = x[0], q1 = x[1], q2 = x[2], q3 = x[3], vx = x[10], vy = x[11], vz = x[12];
    double p1 = x[13], p2 = x[14], p3 = x[15], w1 = x[16], w2 = x[17], w3 = x[18], l = fc[FL_PARAMS + 2];
    double w[3] = {0.0, 0.0, 0.0}, bx, by, bz, lx, ly, lz, cL, cB;
    (void)q3;
    if (fc[FL_WIND] != 0.0) fl_wind(fc, rtab, t, w);
    bx = vx - l * (w2 * p3 - w3 * p2) - w[0];
    by = vy - l * (w3 * p1 - w1 * p3) - w[1];
    bz = vz - l * (w1 * p2 - w2 * p1) - w[2];
    lx = vx - w[0]; ly = vy - w[1]; lz = vz - w[2];
    cL = -0.5 * fc[FL_RHO] * fc[FL_LOAD_CDA] * sqrt(lx * lx + ly * ly + lz * lz);
    cB = -0.5 * fc[FL_RHO] * fc[FL_DRONE_CDA] * sqrt(bx * bx + by * by + bz * bz);
    F[0] = cL * lx; F[1] = cL * ly; F[2] = cL * lz;
    F[3] = cB * bx; F[4] = cB * by; F[5] = cB * bz;
    if (fc[FL_ROTOR_DRAG] != 0.0) {
        double e1 = 2 * (q1 * q3 + q0 * q2), e2 = 2 * (q2 * q3 - q0 * q1), e3 = 1 - 2 * (q1 * q1 + q2 * q2);
        double along = e1 * bx + e2 * by + e3 * bz, k = fc[FL_ROTOR_DRAG];
        F[3] = F[3] - k * (bx - along * e1); F[4] = F[4] - k * (by - along * e2); F[5] = F[5] - k * (bz - along * e3);
    }
}

/* every external force at (t, x) (sampled.py's held_rhs and total_forces): the drag and wind,
   plus the disturbance; -1 when the random table is too short */
static int fl_all_forces(const double *fc, const double *rtab, double t, const double *x, double *F)
{
    int i;
    if (fc[FL_AERO] == 0.0) return fl_forces(fc, rtab, t, F);
    fl_aero(fc, rtab, t, x, F);
    if (fc[FL_DISTURBANCE] != 0.0) {
        double D[6];
        if (fl_forces(fc, rtab, t, D)) return -1;
        for (i = 0; i < 6; i++) F[i] = F[i] + D[i];
    }
    return 0;
}

/* the quad-load's xdot with the context's parameters, and its forces where it has a
   disturbance or drag; -1 when the random table is too short */
static int fl_quadload_rhs(const double *fc, const double *rtab, double t, const double *x, const double *u,
                           double *xd)
{
    if (fc[FL_DISTURBANCE] != 0.0 || fc[FL_AERO] != 0.0) {
        double F[6];
        if (fl_all_forces(fc, rtab, t, x, F)) return -1;
        hl_quadload_forced(fc + FL_PARAMS, x, u, F, xd);
    } else {
        hl_quadload(fc + FL_PARAMS, x, u, xd);
    }
    return 0;
}

/* rotors.py's _interval: [a, b] of s with lo <= c_i + d_i s <= hi for every i; 0 when empty */
static int fl_interval(const double *c, const double *d, double lo, double hi, double *ab)
{
    double a = -INFINITY, b = INFINITY;
    int i;
    for (i = 0; i < 4; i++) {
        double s1, s2, mn, mx;
        if (fabs(d[i]) < 1e-15) {
            if (c[i] < lo - 1e-12 || c[i] > hi + 1e-12) return 0;
            continue;
        }
        s1 = (lo - c[i]) / d[i]; s2 = (hi - c[i]) / d[i];
        mn = s2 < s1 ? s2 : s1; mx = s2 > s1 ? s2 : s1;   /* Python's min(s1, s2), max(s1, s2) */
        if (mn > a) a = mn;
        if (mx < b) b = mx;
    }
    ab[0] = a; ab[1] = b;
    return a <= b + 1e-15;
}

/* rotors.py's _largest_fraction: the largest s in [0, 1] for which some yaw is feasible */
static double fl_largest_fraction(const double *b, const double *r, const double *y, double lo, double hi)
{
    double c[4], ab[2], la[4], lb[4], ua[4], ub[4], s = 1.0;
    int i, j, n = 0;
    for (i = 0; i < 4; i++) c[i] = b[i] + r[i];
    if (fl_interval(c, y, lo, hi, ab)) return 1.0;
    for (i = 0; i < 4; i++) {
        double e1, e2, g, v;
        if (fabs(y[i]) < 1e-15) {
            if (r[i] > 0.0) { v = (hi - b[i]) / r[i]; if (v < s) s = v; }
            else if (r[i] < 0.0) { v = (lo - b[i]) / r[i]; if (v < s) s = v; }
            continue;
        }
        e1 = (lo - b[i]) / y[i]; e2 = (hi - b[i]) / y[i]; g = -r[i] / y[i];
        la[n] = y[i] > 0.0 ? e1 : e2; ua[n] = y[i] > 0.0 ? e2 : e1; lb[n] = g; ub[n] = g;
        n++;
    }
    for (i = 0; i < n; i++)
        for (j = 0; j < n; j++) {
            double g = lb[i] - ub[j];
            if (g > 0.0) { double v = -(la[i] - ua[j]) / g; if (v < s) s = v; }
        }
    return s > 0.0 ? s : 0.0;   /* max(s, 0.0) */
}

/* RotorQuadLoad.commanded_thrusts: the rotor thrust commands of a commanded u = [f, M]
   (rotors.saturate under the context's limits, then A^-1 u clipped to the limits) */
static void fl_rotor_command(const double *fc, const double *u, double *tc)
{
    const double *Ai = fc + FL_ALLOC_INV;
    double uu[4], t[4];
    int i, j;
    for (i = 0; i < 4; i++) uu[i] = u[i];
    if (fc[FL_ROTOR_LIMITS] != 0.0) {
        double lo = fc[FL_T_MIN], hi = fc[FL_T_MAX];
        int inside = 1;
        for (i = 0; i < 4; i++) {
            double acc = 0.0;
            for (j = 0; j < 4; j++) acc += Ai[4 * i + j] * u[j];
            if (!(acc >= lo && acc <= hi)) inside = 0;
        }
        if (!inside) {
            double f = u[0], base[4], rp[4], y[4], c[4], ab[2], s, M3;
            if (4 * lo > f) f = 4 * lo;   /* min(max(u[0], 4 lo), 4 hi) */
            if (4 * hi < f) f = 4 * hi;
            for (i = 0; i < 4; i++) {
                base[i] = Ai[4 * i] * f;
                rp[i] = Ai[4 * i + 1] * u[1] + Ai[4 * i + 2] * u[2];
                y[i] = Ai[4 * i + 3];
            }
            s = fl_largest_fraction(base, rp, y, lo, hi);
            for (i = 0; i < 4; i++) c[i] = base[i] + s * rp[i];
            if (fl_interval(c, y, lo, hi, ab)) {
                M3 = u[3];
                if (ab[0] > M3) M3 = ab[0];
                if (ab[1] < M3) M3 = ab[1];
            } else {
                M3 = 0.0;
            }
            uu[0] = f; uu[1] = s * u[1]; uu[2] = s * u[2]; uu[3] = M3;
        }
    }
    for (i = 0; i < 4; i++) {
        double acc = 0.0;
        for (j = 0; j < 4; j++) acc += Ai[4 * i + j] * uu[j];
        t[i] = acc;
    }
    if (fc[FL_ROTOR_LIMITS] != 0.0) {
        double lo = fc[FL_T_MIN], hi = fc[FL_T_MAX];
        for (i = 0; i < 4; i++) {   /* np.clip */
            if (t[i] < lo) t[i] = lo;
            if (t[i] > hi) t[i] = hi;
        }
    }
    for (i = 0; i < 4; i++) tc[i] = t[i];
}

/* RotorQuadLoad.dynamics_unchecked (+ force_terms): x = [quad-load (19), thrusts t (4)], tc the
   rotor commands held over the period: the quad-load driven by the applied wrench A t, and the
   motors t' = (tc - t) / tau */
static int fl_rotor_rhs(const double *fc, const double *rtab, double t, const double *x, const double *tc,
                        double *xd)
{
    const double *A = fc + FL_ALLOC, *tr = x + 19;
    double applied[4];
    int i, j;
    for (i = 0; i < 4; i++) {
        double acc = 0.0;
        for (j = 0; j < 4; j++) acc += A[4 * i + j] * tr[j];
        applied[i] = acc;
    }
    if (fl_quadload_rhs(fc, rtab, t, x, applied, xd)) return -1;
    for (i = 0; i < 4; i++) xd[19 + i] = (tc[i] - tr[i]) / fc[FL_TAU];
    return 0;
}

/* a plant's xdot at (t, x) with the held input u: 0, or -1 (no random table row) */
typedef int (*fl_rhs_fn)(const double *fc, const double *rtab, double t, const double *x, const double *u,
                         double *xd);

#ifndef FL_NXP
#define FL_NXP (NX + 4)   /* the longest plant state: the quad-load's and four rotor thrusts */
#endif

/* n_sub classical RK4 substeps of length h from t with u held (sampled.py's hold_interval) of a
   state of n entries (at most FL_NXP): x is advanced in place; stops after the first substep
   whose state is not finite. Returns FL_STATUS_COMPLETED, FL_STATUS_NONFINITE_STATE or
   FL_STATUS_NO_TABLE_ROW. */
static int fl_hold_n(fl_rhs_fn rhs, int n, const double *fc, const double *rtab, double t, double h, long n_sub,
                     const double *u, double *x)
{
    double tmp[FL_NXP], k1[FL_NXP], k2[FL_NXP], k3[FL_NXP], k4[FL_NXP];
    long j;
    int i;
#define FL_EVAL(tt, xx, dd) rhs(fc, rtab, (tt), (xx), u, (dd))
    for (j = 0; j < n_sub; j++) {
        double tj = t + j * h;
        HL_RK4_SUBSTEP(n, x, tj, h, tmp, k1, k2, k3, k4, FL_EVAL, return FL_STATUS_NO_TABLE_ROW);  /* rk4.c */
        for (i = 0; i < n; i++) if (!isfinite(x[i])) return FL_STATUS_NONFINITE_STATE;
    }
#undef FL_EVAL
    return FL_STATUS_COMPLETED;
}

/* fl_hold_n of an NX-entry state */
static int fl_hold(fl_rhs_fn rhs, const double *fc, const double *rtab, double t, double h, long n_sub,
                   const double *u, double *x)
{
    return fl_hold_n(rhs, NX, fc, rtab, t, h, n_sub, u, x);
}
