/* Sound interval operations, the C twin of verify/interval_ops.py.
 *
 * Each operation computes its result in round-to-nearest and then moves every bound
 * outward by whole ulps (dn/up are nextafter towards -inf/+inf), exactly as the NumPy
 * version does: where the operations are correctly rounded the two give the same bits;
 * the C library's transcendental functions and NumPy's own differ by an ulp here and
 * there, inside the widening, so both enclose every value. The generated program (verify/
 * interval_c.py) appends one function that runs an SX function's instruction list on
 * each box. Built with -ffp-contract=off: no operation is fused with another, so each
 * rounded result is the one the widening accounts for.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define IV_PI 3.14159265358979323846

static inline double dn(double x) {
    /* nextafter(x, -inf), exactly: inf -> DBL_MAX, nan and -inf stay. The sign step is
     * arithmetic, not a branch: a data-dependent branch here costs more than the rest. */
    if (x != x || x == -INFINITY) return x;
    if (x == 0.0) x = -0.0; /* one below either zero is the negative subnormal */
    int64_t i;
    memcpy(&i, &x, sizeof i);
    i += -1 - 2 * (i >> 63); /* the bits' magnitude: -1 for x > 0, +1 for x < 0 */
    memcpy(&x, &i, sizeof i);
    return x;
}

static inline double up(double x) { return -dn(-x); }

static inline double dnk(double x, int k) { while (k-- > 0) x = dn(x); return x; }
static inline double upk(double x, int k) { while (k-- > 0) x = up(x); return x; }

/* The rule of verify.interval_ops: bounds are over the extended reals, and wherever an
 * operation may give NaN on its operands' intervals (sqrt below 0, 0 * inf, inf - inf,
 * sin of inf, ...) the result is unknown, NaN bounds, which every operation passes on: a
 * finite range never stands for a value that may be NaN (the filter's fmin(NaN, 1) is 1). */
static inline int nan4(double a, double b, double c, double d) {
    return a != a || b != b || c != c || d != d;
}
#define IV_UNKNOWN(lo, hi) do { *(lo) = NAN; *(hi) = NAN; return; } while (0)
#define IV_UNDEFINED(lo, hi) IV_UNKNOWN(lo, hi) /* may be NaN: unknown */
/* both bounds NaN where either is (verify.interval._settled), after every operation */
static inline void iv_settle(double *l, double *h) {
    if (*l != *l || *h != *h) *l = *h = NAN;
}
static inline int holds0(double a, double b) { return a <= 0.0 && b >= 0.0; }
static inline int infinite(double a, double b) { return isinf(a) || isinf(b); }
/* NumPy's minimum and maximum: NaN in, NaN out (an unknown bound stays unknown) */
static inline double mn(double a, double b) { return (a != a || b != b) ? a + b : (a < b ? a : b); }
static inline double mx(double a, double b) { return (a != a || b != b) ? a + b : (a > b ? a : b); }

static inline void iv_mul(double a, double b, double c, double d, double *lo, double *hi) {
    if (nan4(a, b, c, d)) IV_UNKNOWN(lo, hi);
    if ((holds0(a, b) && infinite(c, d)) || (holds0(c, d) && infinite(a, b)))
        IV_UNDEFINED(lo, hi); /* 0 * inf */
    double p0 = a * c, p1 = a * d, p2 = b * c, p3 = b * d;
    *lo = dn(mn(mn(p0, p1), mn(p2, p3)));
    *hi = up(mx(mx(p0, p1), mx(p2, p3)));
}

static inline void iv_div(double a, double b, double c, double d, double *lo, double *hi) {
    if (nan4(a, b, c, d)) IV_UNKNOWN(lo, hi);
    if (infinite(a, b) && infinite(c, d)) IV_UNDEFINED(lo, hi); /* inf / inf */
    if (holds0(c, d)) { /* x / 0: +-inf, or NaN where x may be 0 */
        if (holds0(a, b)) IV_UNDEFINED(lo, hi);
        *lo = -INFINITY;
        *hi = INFINITY;
        return;
    }
    double q0 = a / c, q1 = a / d, q2 = b / c, q3 = b / d;
    *lo = dn(mn(mn(q0, q1), mn(q2, q3)));
    *hi = up(mx(mx(q0, q1), mx(q2, q3)));
}

static inline void iv_sq(double a, double b, double *lo, double *hi) {
    if (nan4(a, b, 0.0, 0.0)) IV_UNKNOWN(lo, hi);
    double aa = a * a, bb = b * b;
    *lo = mx(dn(a >= 0 ? aa : (b <= 0 ? bb : 0.0)), 0.0); /* a square is >= 0 */
    *hi = up(a >= 0 ? bb : (b <= 0 ? aa : mx(aa, bb)));
}

#define IV_TULPS 4 /* sin, cos, exp, log, pow: accurate to a few ulps, not correctly rounded */

#define IV_TRIG_EXACT_BELOW 1048576.0 /* = verify.interval_ops.TRIG_EXACT_BELOW, 2^20 */

/* the smallest and the largest |x| over [a, b] */
static inline double iv_abs_lo(double a, double b) {
    return (a <= 0 && b >= 0) ? 0.0 : mn(fabs(a), fabs(b));
}
static inline double iv_abs_hi(double a, double b) { return mx(fabs(a), fabs(b)); }

/* the first and last k with phase + k pi in [a, b], with a margin (verify.interval_ops._multiples) */
static inline void iv_multiples(double a, double b, double phase, double *k_lo, double *k_hi) {
    *k_lo = ceil((a - phase) / IV_PI - 1e-9);
    *k_hi = floor((b - phase) / IV_PI + 1e-9);
}

/* a 0/1 result: 1 where surely true, 0 where surely false, else [0, 1] */
static inline void iv_indicator(int sure, int never, double *lo, double *hi) {
    *lo = sure ? 1.0 : 0.0;
    *hi = never ? 0.0 : 1.0;
}

static inline void iv_trig(double a, double b, int is_sin, double *lo, double *hi) {
    if (nan4(a, b, 0.0, 0.0) || infinite(a, b)) IV_UNKNOWN(lo, hi); /* sin(inf) is NaN */
    double fa = is_sin ? sin(a) : cos(a), fb = is_sin ? sin(b) : cos(b);
    double phase = is_sin ? IV_PI / 2 : 0.0;
    double l = dnk(mn(fa, fb), IV_TULPS), h = upk(mx(fa, fb), IV_TULPS);
    double k_lo, k_hi;
    iv_multiples(a, b, phase, &k_lo, &k_hi);
    int has = k_hi >= k_lo;
    int even = fmod(k_lo, 2.0) == 0.0, odd = fabs(fmod(k_lo, 2.0)) == 1.0;
    int maxima = has && (even || k_hi > k_lo), minima = has && (odd || k_hi > k_lo);
    int wide = (b - a) >= 2 * IV_PI || mx(fabs(a), fabs(b)) > IV_TRIG_EXACT_BELOW;
    *hi = (maxima || wide) ? 1.0 : mn(h, 1.0);
    *lo = (minima || wide) ? -1.0 : mx(l, -1.0);
}

static inline void iv_pow(double a, double b, double n, double *lo, double *hi) {
    if (nan4(a, b, 0.0, 0.0)) IV_UNKNOWN(lo, hi);
    if (!isfinite(n)) IV_UNDEFINED(lo, hi); /* x^nan is NaN; x^inf jumps between 0, 1, inf */
    if (n == 0) { *lo = 1.0; *hi = 1.0; return; }
    if (n < 0) {
        double pl, ph;
        iv_pow(a, b, -n, &pl, &ph);
        iv_div(1.0, 1.0, pl, ph, lo, hi);
        return;
    }
    if (n == round(n) && fmod(n, 2.0) == 0.0) { /* even: a function of |x| */
        *lo = mx(dnk(pow(iv_abs_lo(a, b), n), IV_TULPS), 0.0);
        *hi = upk(pow(iv_abs_hi(a, b), n), IV_TULPS);
        return;
    }
    if (n == round(n)) { *lo = dnk(pow(a, n), IV_TULPS); *hi = upk(pow(b, n), IV_TULPS); return; }
    if (a < 0) IV_UNDEFINED(lo, hi); /* a fractional power: defined for x >= 0 only */
    *lo = dnk(pow(a, n), IV_TULPS);
    *hi = upk(pow(mx(b, 0.0), n), IV_TULPS);
}

static inline void iv_cmp(double a, double b, double c, double d, int strict, double *lo,
                          double *hi) {
    if (nan4(a, b, c, d)) IV_UNKNOWN(lo, hi);
    int sure = strict ? (b < c) : (b <= c), never = strict ? (a >= d) : (a > d);
    iv_indicator(sure, never, lo, hi);
}

static inline void iv_if_else_zero(double a, double b, double c, double d, double *lo,
                                   double *hi) {
    if (nan4(a, b, c, d)) IV_UNKNOWN(lo, hi);
    int sure = (a > 0) || (b < 0), never = (a == 0) && (b == 0);
    *lo = never ? 0.0 : (sure ? c : mn(c, 0.0));
    *hi = never ? 0.0 : (sure ? d : mx(d, 0.0));
}

static inline void iv_sqrt(double a, double b, double *lo, double *hi) {
    if (nan4(a, b, 0.0, 0.0)) IV_UNKNOWN(lo, hi);
    if (a < 0) IV_UNDEFINED(lo, hi); /* NaN below 0 */
    *lo = mx(dnk(sqrt(a), 2), 0.0);
    *hi = upk(sqrt(mx(b, 0.0)), 2);
}

static inline void iv_log(double a, double b, double *lo, double *hi) {
    if (nan4(a, b, 0.0, 0.0)) IV_UNKNOWN(lo, hi);
    if (a <= 0) IV_UNDEFINED(lo, hi); /* -inf at 0, NaN below */
    *lo = dnk(log(a), IV_TULPS);
    *hi = upk(log(mx(b, 0.0)), IV_TULPS);
}

static inline void iv_fabs(double a, double b, double *lo, double *hi) {
    if (nan4(a, b, 0.0, 0.0)) IV_UNKNOWN(lo, hi);
    *lo = a >= 0 ? a : (b <= 0 ? -b : 0.0);
    *hi = mx(fabs(a), fabs(b));
}

static inline void iv_add(double a, double b, double c, double d, double *lo, double *hi) {
    if (nan4(a, b, c, d)) IV_UNKNOWN(lo, hi);
    if ((b == INFINITY && c == -INFINITY) || (a == -INFINITY && d == INFINITY))
        IV_UNDEFINED(lo, hi); /* inf - inf */
    double l = dn(a + c); /* a sum of nonnegatives stays >= 0 */
    *lo = (a >= 0 && c >= 0) ? mx(l, 0.0) : l;
    *hi = up(b + d);
}

static inline void iv_sub(double a, double b, double c, double d, double *lo, double *hi) {
    if (nan4(a, b, c, d)) IV_UNKNOWN(lo, hi);
    if ((b == INFINITY && d == INFINITY) || (a == -INFINITY && c == -INFINITY))
        IV_UNDEFINED(lo, hi); /* inf - inf */
    *lo = dn(a - d);
    *hi = up(b - c);
}

static inline double sgn(double x) { return x > 0 ? 1.0 : (x < 0 ? -1.0 : x); }

/* tanh, atan, asin, sinh, expm1, log1p, asinh, acosh, atanh, erf (increasing) and acos
 * (decreasing), as verify.interval_ops._monotone, with its domains (_OUTSIDE): asin and acos
 * are NaN outside [-1, 1], log1p at and below -1 is -inf or NaN, acosh is NaN below 1,
 * atanh is +-inf at +-1 and NaN beyond: unknown there. */
static inline void iv_monotone(double a, double b, int op, double *lo, double *hi) {
    if (nan4(a, b, 0.0, 0.0)) IV_UNKNOWN(lo, hi);
    if ((op == 2 || op == 3) && (a < -1.0 || b > 1.0)) IV_UNDEFINED(lo, hi);
    if (op == 6 && a <= -1.0) IV_UNDEFINED(lo, hi);
    if (op == 8 && a < 1.0) IV_UNDEFINED(lo, hi);
    if (op == 9 && (a <= -1.0 || b >= 1.0)) IV_UNDEFINED(lo, hi);
    switch (op) {
    case 0: *lo = mx(dnk(tanh(a), IV_TULPS), -1.0); *hi = mn(upk(tanh(b), IV_TULPS), 1.0); break;
    case 1: *lo = dnk(atan(a), IV_TULPS); *hi = upk(atan(b), IV_TULPS); break;
    case 2: *lo = dnk(asin(a), IV_TULPS); *hi = upk(asin(b), IV_TULPS); break;
    case 3: *lo = mx(dnk(acos(b), IV_TULPS), 0.0); *hi = upk(acos(a), IV_TULPS); break;
    case 4: *lo = dnk(sinh(a), IV_TULPS); *hi = upk(sinh(b), IV_TULPS); break;
    case 5: *lo = mx(dnk(expm1(a), IV_TULPS), -1.0); *hi = upk(expm1(b), IV_TULPS); break;
    case 6: *lo = dnk(log1p(a), IV_TULPS); *hi = upk(log1p(b), IV_TULPS); break;
    case 7: *lo = dnk(asinh(a), IV_TULPS); *hi = upk(asinh(b), IV_TULPS); break;
    case 8: *lo = mx(dnk(acosh(a), IV_TULPS), 0.0); *hi = upk(acosh(b), IV_TULPS); break;
    case 9: *lo = dnk(atanh(a), IV_TULPS); *hi = upk(atanh(b), IV_TULPS); break;
    default: *lo = mx(dnk(erf(a), IV_TULPS), -1.0); *hi = mn(upk(erf(b), IV_TULPS), 1.0); break;
    }
}

/* floor (or ceil): exact and increasing */
static inline void iv_round(double a, double b, int is_floor, double *lo, double *hi) {
    if (nan4(a, b, 0.0, 0.0)) IV_UNKNOWN(lo, hi);
    *lo = is_floor ? floor(a) : ceil(a);
    *hi = is_floor ? floor(b) : ceil(b);
}

/* copysign(x, y), exact: only y surely > 0 or < 0 fixes the sign (a 0 bound may be -0.0) */
static inline void iv_copysign(double a, double b, double c, double d, double *lo, double *hi) {
    if (nan4(a, b, c, d)) IV_UNKNOWN(lo, hi);
    *lo = c > 0 ? iv_abs_lo(a, b) : -iv_abs_hi(a, b);
    *hi = d < 0 ? -iv_abs_lo(a, b) : iv_abs_hi(a, b);
}

#define IV_BRANCH_BELOW 1099511627776.0 /* = verify.interval_ops.BRANCH_BELOW, 2^40 */

/* fmod(x, y) or, nearest, remainder(x, y), as verify.interval_ops._fmod: exact, at most |x|,
 * below |y| (fmod, x's sign) or |y| / 2 (remainder); x itself where |x| is below that for
 * every y; exactly [r(a), r(b)] for a constant y and a box on one branch; unknown
 * where y may be 0 or x infinite (NaN). */
static inline void iv_fmod(double a, double b, double c, double d, int nearest, double *lo,
                           double *hi) {
    if (nan4(a, b, c, d)) IV_UNKNOWN(lo, hi);
    double x_hi = iv_abs_hi(a, b), y_lo = iv_abs_lo(c, d), y_hi = iv_abs_hi(c, d);
    if (y_lo == 0 || isinf(x_hi)) IV_UNDEFINED(lo, hi);
    if (nearest ? 2.0 * x_hi <= y_lo : x_hi < y_lo) { *lo = a; *hi = b; return; }
    if (c == d && x_hi < IV_BRANCH_BELOW * y_lo) { /* a constant period: one branch? */
        double ra = nearest ? remainder(a, c) : fmod(a, c), rb = nearest ? remainder(b, c) : fmod(b, c);
        if (fabs((b - a) - (rb - ra)) < 0.5 * y_lo) { *lo = ra; *hi = rb; return; }
    }
    if (nearest) {
        double size = mn(up(0.5 * y_hi), x_hi);
        *lo = -size;
        *hi = size;
        return;
    }
    *lo = a >= 0 ? 0.0 : mx(a, -y_hi);
    *hi = b <= 0 ? 0.0 : mn(b, y_hi);
}

/* pow(x, y) with y a variable, as verify.interval_ops._pow: exp(y log x) for x > 0 */
static inline void iv_vpow(double a, double b, double c, double d, double *lo, double *hi) {
    if (nan4(a, b, c, d)) IV_UNKNOWN(lo, hi);
    if (a <= 0) IV_UNDEFINED(lo, hi); /* NaN for a fractional y below 0, inf at 0 for y < 0 */
    double l, h;
    iv_mul(dnk(log(a), IV_TULPS), upk(log(b), IV_TULPS), c, d, &l, &h);
    *lo = mx(dnk(exp(l), IV_TULPS), 0.0);
    *hi = upk(exp(h), IV_TULPS);
}

static inline void iv_cosh(double a, double b, double *lo, double *hi) {
    if (nan4(a, b, 0.0, 0.0)) IV_UNKNOWN(lo, hi);
    *lo = mx(dnk(cosh(iv_abs_lo(a, b)), IV_TULPS), 1.0);
    *hi = upk(cosh(iv_abs_hi(a, b)), IV_TULPS);
}

static inline void iv_hypot(double a, double b, double c, double d, double *lo, double *hi) {
    if (nan4(a, b, c, d)) IV_UNKNOWN(lo, hi);
    *lo = mx(dnk(hypot(iv_abs_lo(a, b), iv_abs_lo(c, d)), IV_TULPS), 0.0);
    *hi = upk(hypot(iv_abs_hi(a, b), iv_abs_hi(c, d)), IV_TULPS);
}

static inline void iv_tan(double a, double b, double *lo, double *hi) {
    if (nan4(a, b, 0.0, 0.0) || infinite(a, b)) IV_UNKNOWN(lo, hi); /* tan(inf) is NaN */
    double k_lo, k_hi;
    iv_multiples(a, b, IV_PI / 2, &k_lo, &k_hi);
    if (k_hi >= k_lo || mx(fabs(a), fabs(b)) > IV_TRIG_EXACT_BELOW) { /* a pole */
        *lo = -INFINITY;
        *hi = INFINITY;
        return;
    }
    *lo = dnk(tan(a), IV_TULPS);
    *hi = upk(tan(b), IV_TULPS);
}

/* atan2(y, x), y in [a, b], x in [c, d]: [-pi, pi] where the box holds the origin or crosses
 * the cut (x <= 0, y = 0), else the extremes of the four corners. */
static inline void iv_atan2(double a, double b, double c, double d, double *lo, double *hi) {
    if (nan4(a, b, c, d)) IV_UNKNOWN(lo, hi);
    if (c <= 0 && a <= 0 && b >= 0) {
        *lo = dnk(-IV_PI, IV_TULPS);
        *hi = upk(IV_PI, IV_TULPS);
        return;
    }
    double p0 = atan2(a, c), p1 = atan2(a, d), p2 = atan2(b, c), p3 = atan2(b, d);
    *lo = dnk(mn(mn(p0, p1), mn(p2, p3)), IV_TULPS);
    *hi = upk(mx(mx(p0, p1), mx(p2, p3)), IV_TULPS);
}

/* C's truth of a value in [a, b]: surely nonzero, surely 0 */
static inline int iv_sure(double a, double b) { return a > 0 || b < 0; }
static inline int iv_never(double a, double b) { return a == 0 && b == 0; }

static inline void iv_not(double a, double b, double *lo, double *hi) {
    if (nan4(a, b, 0.0, 0.0)) IV_UNKNOWN(lo, hi);
    iv_indicator(iv_never(a, b), iv_sure(a, b), lo, hi);
}

static inline void iv_logic(double a, double b, double c, double d, int is_and, double *lo,
                            double *hi) {
    if (nan4(a, b, c, d)) IV_UNKNOWN(lo, hi);
    int sx = iv_sure(a, b), nx = iv_never(a, b), sy = iv_sure(c, d), ny = iv_never(c, d);
    int sure = is_and ? (sx && sy) : (sx || sy), never = is_and ? (nx || ny) : (nx && ny);
    iv_indicator(sure, never, lo, hi);
}

static inline void iv_eq(double a, double b, double c, double d, int is_eq, double *lo,
                         double *hi) {
    if (nan4(a, b, c, d)) IV_UNKNOWN(lo, hi);
    int same = a == b && c == d && a == c, apart = b < c || d < a;
    int sure = is_eq ? same : apart, never = is_eq ? apart : same;
    iv_indicator(sure, never, lo, hi);
}

/* c != 0 ? a : b, the two halves of an if_else joined (verify.interval._join): a where c
 * is surely nonzero, b where surely 0, else their hull; NaN if any bound is NaN. */
static inline void iv_join(double c_lo, double c_hi, double a_lo, double a_hi, double b_lo,
                           double b_hi, double *lo, double *hi) {
    if (nan4(c_lo, c_hi, a_lo, a_hi) || nan4(b_lo, b_hi, 0.0, 0.0)) IV_UNKNOWN(lo, hi);
    int sure = iv_sure(c_lo, c_hi), never = iv_never(c_lo, c_hi);
    *lo = sure ? a_lo : (never ? b_lo : mn(a_lo, b_lo));
    *hi = sure ? a_hi : (never ? b_hi : mx(a_hi, b_hi));
}

/* all four stashed bounds finite: the operands of a hand-written pair of halves' comparison
 * are numbers at every point, so the two comparisons are each other's negation */
static inline int iv_finite4(const double *s) {
    return isfinite(s[0]) && isfinite(s[1]) && isfinite(s[2]) && isfinite(s[3]);
}
