/* atan2 for the generated kernels (hierlin/codegen/c_kernel.py includes this file where the law
   uses atan2, e.g. the yaw angle): hl_atan2 for the one-state kernel and the C99 export, and,
   where HL_ATAN2_LANES is defined, hv_atan2 over the batch kernel's vector type.

   Cephes' atan, its reduction written on |y| and |x| so that one division gives the reduced
   argument r: |y| > tan(3 pi / 8) |x| -> pi/2 + atan(-|x| / |y|), |y| > 0.66 |x| -> pi/4 +
   atan((|y| - |x|) / (|y| + |x|)), else atan(|y| / |x|); atan(r) by Cephes' rational
   approximation P(z) / Q(z) in z = r^2 (peak relative error 1.9e-16) with the low bits of pi/2
   and pi/4 added back; then the sign of y / x, and +-pi for the left half-plane (the sign bits
   of x and y, so the zeros keep their signs as in C's atan2). NaN, Inf, magnitudes beyond
   1e300 and atan2(+-0, +-0) go to libm. libm's atan2 is eight scalar calls per batch block,
   about a quarter of the batch kernel's time; this one runs over the lanes with two
   divisions. The reduction case is chosen by a branch in hl_atan2 and by masks in hv_atan2
   over the same candidates, and everything else is one text (the macro below) for both types:
   the same operations in the same order, the same bits. */
#ifndef HL_ATAN2_SCALAR
#define HL_ATAN2_SCALAR
#define HL_ATAN2_T3P8 2.41421356237309504880
#define HL_ATAN2_MOREBITS 6.123233995736765886130e-17
#define HL_ATAN2_PIO2 1.57079632679489661923
#define HL_ATAN2_PIO4 0.78539816339744830962
#define HL_ATAN2_PI 3.14159265358979323846
#define HL_ATAN2_BIG 1.0e300   /* beyond it |x| + |y| could overflow: libm */
#define HL_ATAN2_RATIONAL(T, r, base, low, out) \
    const T z_ = (r) * (r); \
    const T p_ = (((-8.750608600031904122785e-1 * z_ - 1.615753718733365076637e1) * z_ \
                 - 7.500855792314704667340e1) * z_ - 1.228866684490136173410e2) * z_ - 6.485021904942025371773e1; \
    const T q_ = ((((z_ + 2.485846490142306297962e1) * z_ + 1.650270098316988542046e2) * z_ \
                 + 4.328810604912902668951e2) * z_ + 4.853903996359136964868e2) * z_ + 1.945506571482613964425e2; \
    const T out = (base) + (((r) * (z_ * p_ / q_) + (r)) + (low))

static double hl_atan2(double y, double x)
{
    const double ay = fabs(y), ax = fabs(x);
    if (!(ax <= HL_ATAN2_BIG && ay <= HL_ATAN2_BIG) || (x == 0.0 && y == 0.0)) return atan2(y, x);
    {
        double num, den, base, low;
        if (ay > HL_ATAN2_T3P8 * ax) { num = -ax; den = ay; base = HL_ATAN2_PIO2; low = HL_ATAN2_MOREBITS; }
        else if (ay > 0.66 * ax) { num = ay - ax; den = ay + ax; base = HL_ATAN2_PIO4; low = 0.5 * HL_ATAN2_MOREBITS; }
        else { num = ay; den = ax; base = 0.0; low = 0.0; }
        {
            const double r = num / den;
            HL_ATAN2_RATIONAL(double, r, base, low, at);
            const double s = (signbit(x) != 0) != (signbit(y) != 0) ? -at : at;   /* the sign of y / x */
            if (!signbit(x)) return s;
            return (signbit(y) ? -HL_ATAN2_PI : HL_ATAN2_PI) + s;
        }
    }
}
#endif

#if defined(HL_ATAN2_LANES) && !defined(HL_ATAN2_VECTOR)
#define HL_ATAN2_VECTOR
static inline hv hv_atan2(hv y, hv x)
{
    const hv ay = hv_abs(y), ax = hv_abs(x);
    const hvi big = ay > HL_ATAN2_T3P8 * ax, mid = ~big & (ay > 0.66 * ax);
    const hv num = hv_sel(big, -ax, hv_sel(mid, ay - ax, ay)), den = hv_sel(big, ay, hv_sel(mid, ay + ax, ax));
    const hv base = hv_sel(big, hv_zero + HL_ATAN2_PIO2, hv_sel(mid, hv_zero + HL_ATAN2_PIO4, hv_zero));
    const hv low = hv_sel(big, hv_zero + HL_ATAN2_MOREBITS, hv_sel(mid, hv_zero + 0.5 * HL_ATAN2_MOREBITS, hv_zero));
    const hv r = num / den;
    HL_ATAN2_RATIONAL(hv, r, base, low, at);
    const hv s = hv_sel(((hvi)x ^ (hvi)y) < 0, -at, at);
    const hv w = hv_sel((hvi)y < 0, hv_zero - HL_ATAN2_PI, hv_zero + HL_ATAN2_PI) + s;
    hv res = hv_sel((hvi)x < 0, w, s);
    int l;
    for (l = 0; l < HL_ATAN2_LANES; l++)
        if (!(ax[l] <= HL_ATAN2_BIG && ay[l] <= HL_ATAN2_BIG) || (x[l] == 0.0 && y[l] == 0.0))
            res[l] = atan2(y[l], x[l]);
    return res;
}
#endif
