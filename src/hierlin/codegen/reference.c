/* The references' C forms (hierlin/references/c_form.py gives the kinds and parameter layouts).
   @PREFIX@_reference(kind, rp, t, K, ref) writes ref[4 * k + c] = k-th time derivative of
   column c of (x_d, y_d, z_d, psi_d), k = 0..K; kind 0 (the jet comes from Python) and
   unknown kinds leave zeros: the callers never evaluate them. */
/* sin and cos of x at once: x = n pi/2 + r with n = round(2 x / pi) (the 1.5 * 2^52 trick) and
   r by Cody-Waite (pi/2 in three parts, the first two of 24 bits: n times them is exact for
   |n| < 2^29), then Cephes' minimax polynomials on |r| <= pi/4 and the quadrant of n. Within
   2.3e-16 of libm for |x| <= 1e8 (tests/test_kernel_speed_api.py); beyond it, and for NaN or
   Inf, libm itself. The text is written once, as a macro, for double and for the batch
   kernel's vector type (@PREFIX@_reference_lanes): the same operations in the same order give
   the same bits in both, so batched and one-state controllers agree exactly. */
#define @PREFIX@_SINCOS_MAX 1.0e8
#define @PREFIX@_SINCOS_POLY(T, x, n, s, c) \
    const T n = ((x) * 0.63661977236758134308 + 6755399441055744.0) - 6755399441055744.0; \
    const T r_ = (((x) - n * 1.5707963109016418457) - n * 1.5893254712295856735e-08) - n * 6.123233932053594251e-17; \
    const T z_ = r_ * r_; \
    const T s = r_ + r_ * z_ * (((((1.58962301576546568060e-10 * z_ - 2.50507477628578072866e-8) * z_ \
                + 2.75573136213857245213e-6) * z_ - 1.98412698295895385996e-4) * z_ \
                + 8.33333333332211858878e-3) * z_ - 1.66666666666666307295e-1); \
    const T c = 1.0 - 0.5 * z_ + z_ * z_ * (((((-1.13585365213876817300e-11 * z_ + 2.08757008419747316778e-9) * z_ \
                - 2.75573141792967388112e-7) * z_ + 2.48015872888517045348e-5) * z_ \
                - 1.38888888888730564116e-3) * z_ + 4.16666666666665929218e-2)

static void @PREFIX@_sincos(double x, double *sn, double *cs)
{
    if (!(fabs(x) <= @PREFIX@_SINCOS_MAX)) { *sn = sin(x); *cs = cos(x); return; }
    {
        @PREFIX@_SINCOS_POLY(double, x, n, sp, cp);
        const long long q = (long long)n & 3;   /* two's complement: n mod 4 for n < 0 too */
        const double ss = (q & 1) ? cp : sp, cc = (q & 1) ? sp : cp;
        *sn = (q & 2) ? -ss : ss;
        *cs = ((q + 1) & 2) ? -cc : cc;
    }
}

/* The jets of the Saddle, Hover and the sinusoids, written once (a macro) for double
   (@PREFIX@_reference: T double, SINCOS @PREFIX@_sincos, ZERO 0.0) and for the batch kernel's
   vector type (@PREFIX@_reference_lanes: hv, @PREFIX@_sincos_lanes, hv_zero): the same
   operations in the same order, the same bits lane by lane. x - ZERO is x, the sign of a zero
   included (for the vector type: a broadcast). Sets known to 0 for the other kinds. */
#define @PREFIX@_TRIG_JETS(T, SINCOS, ZERO, known) \
    for (k = 0; k <= K; k++) { ref[4 * k] = ref[4 * k + 1] = ref[4 * k + 2] = ref[4 * k + 3] = ZERO; } \
    known = 1; \
    if (kind == @KIND_SADDLE@) { \
        /* d^k/dt^k A cos(w t + phi) = A w^k cos(w t + phi + k pi/2): one cos and one sin per \
           frequency, the phase shifts cycle through (c, -s, -c, s) */ \
        const double pi = 3.14159265358979323846; \
        const double w = 2.0 * pi / rp[0], r = rp[1], amp = rp[2], off = rp[3]; \
        /* one sine and one cosine: the double frequency by the double-angle formulas */ \
        T c1, s1; \
        SINCOS(w * t, &s1, &c1); \
        { \
        const T c2 = (c1 - s1) * (c1 + s1), s2 = 2.0 * s1 * c1; \
        const T cx[4] = {c1, -s1, -c1, s1}, cy[4] = {s1, c1, -s1, -c1}, cz[4] = {c2, -s2, -c2, s2}; \
        double wk = 1.0, w2k = 1.0; \
        for (k = 0; k <= K; k++) { \
            ref[4 * k + 0] = r * wk * cx[k & 3]; \
            ref[4 * k + 1] = r * wk * cy[k & 3]; \
            ref[4 * k + 2] = amp * w2k * cz[k & 3]; \
            wk *= w; w2k *= 2.0 * w; \
        } \
        ref[2] += off; \
        } \
    } else if (kind == @KIND_HOVER@) { \
        ref[0] = rp[0] - ZERO; ref[1] = rp[1] - ZERO; ref[2] = rp[2] - ZERO; ref[3] = rp[3] - ZERO; \
    } else if (kind == @KIND_SINUSOIDS@) { \
        /* per column: offset, n, then n times (amplitude, rate, phase); \
           d^k/dt^k A cos(w t + phi) = A w^k cos(w t + phi + k pi/2), the same phase cycle */ \
        int c, j, o = 0; \
        for (c = 0; c < 4; c++) { \
            const int n = (int)rp[o + 1]; \
            ref[c] = rp[o] - ZERO; \
            o += 2; \
            for (j = 0; j < n; j++, o += 3) { \
                const double amp = rp[o], w = rp[o + 1]; \
                const T arg = w * t + rp[o + 2]; \
                T cs, sn; \
                SINCOS(arg, &sn, &cs); \
                { \
                const T cyc[4] = {cs, -sn, -cs, sn}; \
                double awk = amp; \
                for (k = 0; k <= K; k++) { ref[4 * k + c] += awk * cyc[k & 3]; awk *= w; } \
                } \
            } \
        } \
    } else known = 0

static void @PREFIX@_reference(int kind, const double *rp, double t, int K, double *ref)
{
    int k, known;
    @PREFIX@_TRIG_JETS(double, @PREFIX@_sincos, 0.0, known);
    if (!known && kind == @KIND_PIECEWISE_POLYNOMIAL@) {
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

#ifdef @PREFIX@_LANES
/* @PREFIX@_sincos over the lanes: the quadrant by masks, libm lane by lane beyond
   @PREFIX@_SINCOS_MAX (as @PREFIX@_sincos) */
static void @PREFIX@_sincos_lanes(hv x, hv *sn, hv *cs)
{
    @PREFIX@_SINCOS_POLY(hv, x, n, sp, cp);
    const hvi q = __builtin_convertvector(n, hvi) & 3, odd = (q & 1) != 0;
    const hv ss = hv_sel(odd, cp, sp), cc = hv_sel(odd, sp, cp);
    int l;
    *sn = hv_sel((q & 2) != 0, -ss, ss);
    *cs = hv_sel(((q + 1) & 2) != 0, -cc, cc);
    for (l = 0; l < @PREFIX@_LANES; l++)
        if (!(fabs(x[l]) <= @PREFIX@_SINCOS_MAX)) {
            double a, b;
            @PREFIX@_sincos(x[l], &a, &b);
            (*sn)[l] = a; (*cs)[l] = b;
        }
}

/* The jets of LANES times at once for the batch kernel, ref[4 k + c] one vector over the lanes:
   the Saddle, the sinusoids and Hover (the same bits lane by lane as @PREFIX@_reference);
   returns 0, or -1 for the kinds it leaves to @PREFIX@_reference lane by lane (the piecewise
   polynomials: a segment search per lane). */
static int @PREFIX@_reference_lanes(int kind, const double *rp, hv t, int K, hv *ref)
{
    int k, known;
    @PREFIX@_TRIG_JETS(hv, @PREFIX@_sincos_lanes, hv_zero, known);
    return known ? 0 : -1;
}
#endif
