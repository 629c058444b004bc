/* Drivers of the generated per-box programs iv_box (bounds) and iv_pt (a point), with
 * IV_NIN inputs and IV_NOUT outputs: over many boxes, and one branch-and-bound step of
 * verify.certify (decide, test the centre, split), so that a batch crosses into C once.
 * With IV_MVT, iv_grad encloses the gradients of phi and of the margin, and the step
 * tightens both with the centred form before deciding and splits where phi changes most
 * (verify/bounds.py explains both).
 * The step's arithmetic is the NumPy version's, operation for operation. */

void iv_eval(int64_t nb, const double *lo, const double *hi, double *olo, double *ohi) {
    for (int64_t b = 0; b < nb; ++b)
        iv_box(lo + b * IV_NIN, hi + b * IV_NIN, olo + b * IV_NOUT, ohi + b * IV_NOUT);
}

void iv_point(int64_t nb, const double *x, double *out) {
    for (int64_t b = 0; b < nb; ++b) iv_pt(x + b * IV_NIN, out + b * IV_NOUT);
}

#if IV_MVT
/* The centred (mean-value) form of output k (0 phi, 1 margin) over the box [l, h] with
 * centre c: the value at c enclosed on the point box, plus the gradient's enclosure over
 * the box (g, from iv_grad: phi's n entries, then the margin's) times (z - c). A NaN or
 * infinite result (an unbounded gradient) is ignored by the caller. */
static void iv_centred(const double *l, const double *h, const double *c, const double *glo,
                       const double *ghi, const double *clo, const double *chi, int k,
                       double *lo, double *hi) {
    double sl = clo[k], sh = chi[k];
    for (int i = 0; i < IV_NIN; ++i) {
        double pl, ph;
        iv_mul(glo[k * IV_NIN + i], ghi[k * IV_NIN + i], dn(l[i] - c[i]), up(h[i] - c[i]),
               &pl, &ph);
        sl = dn(sl + pl);
        sh = up(sh + ph);
    }
    *lo = sl;
    *hi = sh;
}
#endif

/* Whether [l, h] has a double strictly inside: halving a side at the resolution of
 * doubles gives a child equal to its parent, which would be split again forever. */
static int splittable(double l, double h) {
    double mid = 0.5 * (l + h);
    return l < mid && mid < h;
}

/* A side's share of an output's bounds: the largest |gradient| over the box times the
 * side's width, over the width r of the output's bounds (0 where r is 0; NaN where the
 * gradient is unknown or the share is inf / inf). */
static double share(double gl, double gh, double w, double r) {
    if (gl != gl || gh != gh) return NAN;
    double g = fabs(gl) > fabs(gh) ? fabs(gl) : fabs(gh);
    return r > 0 ? g * w / r : 0.0;
}

static int iv_decided(const double *ohi) {
    int done = ohi[0] < 0 || (ohi[1] <= 0 && ohi[2] <= 0);
    for (int k = 3; k < IV_NOUT; ++k) done = done || ohi[k] < 0;
    return done;
}

/* One step over nb boxes. A box is done when it lies outside a side condition (an
 * output 3.. surely < 0), surely has phi < 0, or surely has margin <= 0 and a nonempty
 * control set; the done boxes' volume (over the free dimensions, in units of scale, the
 * region's sides) is added to *volume.
 * Each of the m undecided boxes j (returned) gets: its index, bounds, centre and the
 * values there, the lower bound of its margin, and the halves: left = [lo, left_hi],
 * right = [right_lo, hi], split at the middle of its widest side relative to scale (or,
 * with IV_MVT, of the side with the largest share of phi's and the margin's bounds; with
 * phi_only, the rule before those shares: where phi changes most). */
int64_t iv_step(int64_t nb, const double *lo, const double *hi, const double *scale,
                const double *free_dims, int64_t phi_only, double *volume, int64_t *index,
                double *rest_lo,
                double *rest_hi, double *centre, double *vals, double *margin_lo,
                double *left_hi, double *right_lo) {
    int64_t m = 0;
    double olo[IV_NOUT], ohi[IV_NOUT];
    for (int64_t b = 0; b < nb; ++b) {
        const double *l = lo + b * IV_NIN, *h = hi + b * IV_NIN;
        double *c = centre + m * IV_NIN;
        iv_box(l, h, olo, ohi);
        for (int i = 0; i < IV_NIN; ++i) c[i] = 0.5 * (l[i] + h[i]);
        int done = iv_decided(ohi);
        int smear_ok = 0;
        double smear[IV_NIN];
#if IV_MVT
        if (!done) {
            double clo[IV_NOUT], chi[IV_NOUT], glo[2 * IV_NIN], ghi[2 * IV_NIN];
            iv_grad(l, h, glo, ghi);
            iv_box(c, c, clo, chi);
            for (int k = 0; k < 2; ++k) {
                double mlo, mhi;
                iv_centred(l, h, c, glo, ghi, clo, chi, k, &mlo, &mhi);
                if (mhi < ohi[k]) ohi[k] = mhi; /* false for NaN: the natural bound stays */
                if (mlo > olo[k]) olo[k] = mlo;
            }
            done = iv_decided(ohi);
            /* split by what keeps the box open: each side's share of the width of phi's
             * bounds (where the box may straddle phi = 0) plus its share of the margin's */
            double r0 = ohi[0] - olo[0], r1 = ohi[1] - olo[1];
            int straddles = !(olo[0] >= 0);
            smear_ok = 1;
            double top = 0.0;
            for (int i = 0; i < IV_NIN; ++i) {
                double s0 = share(glo[i], ghi[i], h[i] - l[i], phi_only ? 1.0 : r0);
                double s1 = phi_only ? 0.0 : share(glo[IV_NIN + i], ghi[IV_NIN + i],
                                                   h[i] - l[i], r1);
                smear[i] = splittable(l[i], h[i]) ? (straddles || phi_only ? s0 : 0.0) + s1 : 0.0;
                if (s0 != s0 || s1 != s1 || !isfinite(smear[i])) smear_ok = 0;
                else if (smear[i] > top) top = smear[i];
            }
            if (!(top > 0)) smear_ok = 0;
        }
#endif
        if (done) {
            double v = 1.0;
            for (int i = 0; i < IV_NIN; ++i) v *= free_dims[i] != 0 ? (h[i] - l[i]) / scale[i] : 1.0;
            *volume += v;
            continue;
        }
        double *rl = rest_lo + m * IV_NIN, *rh = rest_hi + m * IV_NIN;
        double *lh = left_hi + m * IV_NIN, *rr = right_lo + m * IV_NIN;
        int dim = 0, sdim = 0;
        double widest = -INFINITY, most = -INFINITY;
        for (int i = 0; i < IV_NIN; ++i) {
            rl[i] = rr[i] = l[i];
            rh[i] = lh[i] = h[i];
            double w = splittable(l[i], h[i]) ? (h[i] - l[i]) / scale[i] : 0.0;
            if (w > widest) { widest = w; dim = i; }
            if (smear_ok && smear[i] > most) { most = smear[i]; sdim = i; }
        }
        if (smear_ok) dim = sdim;
        double mid = 0.5 * (l[dim] + h[dim]);
        lh[dim] = rr[dim] = mid;
        iv_pt(c, vals + m * IV_NOUT);
        index[m] = b;
        margin_lo[m] = olo[1];
        ++m;
    }
    return m;
}
