/* Included once by every extension that holds compiled baselines (hierlin/codegen/baseline_kernel.py:
   chart_c_source); the hover LQR laws call hb_lqr_input. Needs <math.h>. */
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
