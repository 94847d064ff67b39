/* The references' C forms (hierlin/references/c_form.py gives the kinds and parameter layouts).
   @PREFIX@_reference(kind, rp, t, K, ref) writes ref[4 * k + c] = k-th time derivative of
   column c of (x_d, y_d, z_d, psi_d), k = 0..K; kind 0 (the jet comes from Python) and
   unknown kinds leave zeros: the callers never evaluate them. */
static void @PREFIX@_reference(int kind, const double *rp, double t, int K, double *ref)
{
    int k;
    for (k = 0; k <= K; k++) { ref[4 * k] = ref[4 * k + 1] = ref[4 * k + 2] = ref[4 * k + 3] = 0.0; }
    if (kind == @KIND_SADDLE@) {
        /* d^k/dt^k A cos(w t + phi) = A w^k cos(w t + phi + k pi/2): one cos and one sin per
           frequency, the phase shifts cycle through (c, -s, -c, s) */
        const double pi = 3.14159265358979323846;
        const double w = 2.0 * pi / rp[0], r = rp[1], amp = rp[2], off = rp[3];
        /* one sine and one cosine: the double frequency by the double-angle formulas */
        const double c1 = cos(w * t), s1 = sin(w * t), c2 = (c1 - s1) * (c1 + s1), s2 = 2.0 * s1 * c1;
        const double cx[4] = {c1, -s1, -c1, s1}, cy[4] = {s1, c1, -s1, -c1}, cz[4] = {c2, -s2, -c2, s2};
        double wk = 1.0, w2k = 1.0;
        for (k = 0; k <= K; k++) {
            ref[4 * k + 0] = r * wk * cx[k & 3];
            ref[4 * k + 1] = r * wk * cy[k & 3];
            ref[4 * k + 2] = amp * w2k * cz[k & 3];
            wk *= w; w2k *= 2.0 * w;
        }
        ref[2] += off;
    } else if (kind == @KIND_HOVER@) {
        ref[0] = rp[0]; ref[1] = rp[1]; ref[2] = rp[2]; ref[3] = rp[3];
    } else if (kind == @KIND_SINUSOIDS@) {
        /* per column: offset, n, then n times (amplitude, rate, phase);
           d^k/dt^k A cos(w t + phi) = A w^k cos(w t + phi + k pi/2), the same phase cycle */
        int c, j, o = 0;
        for (c = 0; c < 4; c++) {
            const int n = (int)rp[o + 1];
            ref[c] = rp[o];
            o += 2;
            for (j = 0; j < n; j++, o += 3) {
                const double amp = rp[o], w = rp[o + 1], arg = w * t + rp[o + 2];
                const double cs = cos(arg), sn = sin(arg);
                const double cyc[4] = {cs, -sn, -cs, sn};
                double awk = amp;
                for (k = 0; k <= K; k++) { ref[4 * k + c] += awk * cyc[k & 3]; awk *= w; }
            }
        }
    } else if (kind == @KIND_PIECEWISE_POLYNOMIAL@) {
        /* shift, n, nc, knots t_0..t_n, then per column its (n, nc) coefficients: segment i is
           sum_j a[i][j] tau^j, tau = (t - shift - t_i) / h_i, h_i = t_(i+1) - t_i; clamped to
           [t_0, t_n] with derivatives >= 1 zero outside; d^k/dt^k = h_i^-k d^k/dtau^k */
        const int n = (int)rp[1], nc = (int)rp[2];
        const double *tk = rp + 3, *coef = rp + 4 + n;
        const double ts = t - rp[0];
        const double tc = ts < tk[0] ? tk[0] : (ts > tk[n] ? tk[n] : ts);
        const int kmax = (ts < tk[0] || ts > tk[n]) ? 0 : K;
        int lo = 0, hi = n - 1, c, j;
        while (lo < hi) {   /* the last segment that starts at or before tc */
            const int mid = (lo + hi + 1) / 2;
            if (tk[mid] <= tc) lo = mid; else hi = mid - 1;
        }
        {
            const double h = tk[lo + 1] - tk[lo], tau = (tc - tk[lo]) / h;
            for (c = 0; c < 4; c++) {
                const double *a = coef + ((long)c * n + lo) * nc;
                double hk = 1.0;
                for (k = 0; k <= kmax && k < nc; k++) {
                    /* Horner on the k-th derivative; perm = j! / (j - k)!, from j = nc - 1 down,
                       exact in double (integers below 2^53 for any degree a spline uses) */
                    double perm = 1.0, acc = 0.0;
                    for (j = nc - 1; j > nc - 1 - k; j--) perm *= j;
                    for (j = nc - 1; j >= k; j--) {
                        acc = acc * tau + a[j] * perm;
                        if (j > k) perm = perm * (j - k) / j;
                    }
                    ref[4 * k + c] = acc / hk;
                    hk *= h;
                }
            }
        }
    }
}
