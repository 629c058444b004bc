/* The filter's decision in C: the same algorithm as safefilter/qp.py, step for step:
 * Goldfarb-Idnani for the projection (safefilter/gi.py), the primal active-set LP for
 * phase one (safefilter/lp.py), each answer reported only once its certificate (KKT,
 * Farkas, LP optimality) checks, SF_ERR_SOLVER otherwise. Linear algebra: the active
 * rows are orthonormalised by Gram-Schmidt applied twice, extended row by row as the
 * active set grows (NumPy's Householder QR in Python: the same steps, round-off apart).
 * Cost: O(rows * m) per step plus O(m^3), and a bounded number of steps.
 *
 * Compiled together with (1) a block of #defines written by safefilter/codegen.py and
 * (2) the CasADi-generated function SF_PROBLEM(x, O, mask) -> (phi, Lf, Lg, lower, A,
 * upper[, S][, u0][, clf]) for SF_K obstacle slots: SF_NS safety rows, first SF_P per-obstacle
 * indices of SF_K slots each (row p * SF_K + j: index p, slot j; used where mask[j] is
 * set), then SF_S rows of state indices (always used); row j decays at SF_DECAY_OF(j). Reentrant: nothing here is static and mutable;
 * every scratch array lives on the caller's stack and every call gets its own buffers,
 * so any number of threads may call one library at once.
 *
 * With SF_NC control Lyapunov functions (safefilter/clf.py) the QP's variables are the
 * SF_MU controls and SF_NC scaled relaxations, SF_M in all: the generated rows are over
 * all of them (the CLF rows among the input rows, the relaxations unbounded), u0 is a
 * cost's reference control (SF_COST; the caller's u_ref is then not read) and clf holds
 * each CLF's V and gamma(V); SF_METRIC is a cost's constant metric.
 *
 * Status codes: 0 passthrough, 1 projected, 2 infeasible; negative codes are errors
 * that the Python side turns into exceptions; SF_FAR asks it to solve the problem with
 * the exact (rational) method of safefilter/qp.py, for a u_ref so far outside the control
 * box that double rounding in the QP would show.
 */
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define SF_PASSTHROUGH 0
#define SF_PROJECTED 1
#define SF_INFEASIBLE 2
#define SF_ERR_NONFINITE (-1)
#define SF_ERR_UNDEFINED (-2)
#define SF_ERR_EMPTY (-3)
#define SF_ERR_SOLVER (-4)
#define SF_FAR (-5)
#define SF_FAR_FIELD 1e3 /* = safefilter.qp.FAR_FIELD */

#define SF_FEAS_TOL 1e-12
#define SF_INFEASIBLE_TOL 1e-12
#define SF_RELAX_TOL 1e-12
#define SF_KKT_TOL 1e-9       /* = safefilter.gi.KKT_TOL */
#define SF_DEPENDENT_TOL 1e-10 /* = safefilter.gi.DEPENDENT_TOL */
#define SF_CERT_TOL 1e-9      /* = safefilter.lp.CERT_TOL */
#define SF_STEP_TOL 1e-12     /* = safefilter.lp.STEP_TOL */
#define SF_UNIQUE_TOL 1e-9    /* = safefilter.lp.UNIQUE_TOL */
#define SF_PK (SF_P * SF_K)
#define SF_NS (SF_PK + SF_S)
#define SF_ROWS (SF_NS + 2 * SF_M + 2 * SF_R)
#define SF_L (SF_M + 1)

static const double sf_umin[SF_M] = SF_UMIN;
static const double sf_umax[SF_M] = SF_UMAX;
static const double sf_sscale[SF_NC + 1] = SF_SSCALE; /* s = sscale * delta, per CLF */
#if SF_METRIC
static const double sf_q[SF_M * SF_M] = SF_Q;
static const double sf_qchol[SF_M * SF_M] = SF_CHOL;
#endif
#define SF_OUT_U0 (6 + SF_ADAPTED)
#define SF_CONF_WIDTH (3 + SF_MU)               /* id, multiplier, b, A: a conflicting row */
#define SF_CONF_SIZE (1 + SF_L * SF_CONF_WIDTH) /* its count, then at most SF_L rows */
#define SF_OUT_CLF (SF_OUT_U0 + SF_COST)

/* What this library was built for; codegen.py refuses a library that reports otherwise. */
const char* sf_fingerprint(void) { return SF_FINGERPRINT; }

static double sf_dot(int n, const double* a, const double* b) {
  double s = 0.0;
  for (int i = 0; i < n; ++i) s += a[i] * b[i];
  return s;
}

static void sf_matvec(const double* q, const double* v, double* out) { /* q: SF_M x SF_M */
  for (int i = 0; i < SF_M; ++i) out[i] = sf_dot(SF_M, q + i * SF_M, v);
}

/* Rows a u <= b scaled to unit norm and flipped to n u >= rhs; 0 when a zero row is
 * violated (no u meets it). */
static int sf_normalize(int nrows, const double* a, const double* b, double n[][SF_M],
                        double* rhs, int* nk) {
  *nk = 0;
  for (int i = 0; i < nrows; ++i) {
    double nrm = sqrt(sf_dot(SF_M, a + i * SF_M, a + i * SF_M));
    if (!(nrm > 1e-300)) {
      if (b[i] < -SF_FEAS_TOL) return 0;
      continue;
    }
    double inv = -1.0 / nrm;
    for (int j = 0; j < SF_M; ++j) n[*nk][j] = a[i * SF_M + j] * inv;
    rhs[(*nk)++] = b[i] * inv;
  }
  return 1;
}

/* Orthonormalise the vectors v[0..q-1] (d numbers each) by Gram-Schmidt, every
 * projection done twice: the rows of q1 are orthonormal and v_j = sum_{i<=j} r[i][j] q1_i
 * (r upper triangular). Vector j depends on vectors 0..j only, so after a change at
 * position from, the rows before it are kept. */
static void sf_qr(int from, int q, int d, const double* const* v, double q1[][SF_L],
                  double r[][SF_L]) {
  for (int j = from; j < q; ++j) { /* vectors before from are done (they depend on no later one) */
    double x[SF_L];
    memcpy(x, v[j], sizeof(double) * d);
    for (int i = 0; i < j; ++i) r[i][j] = 0.0;
    for (int pass = 0; pass < 2; ++pass)
      for (int i = 0; i < j; ++i) {
        double c = sf_dot(d, q1[i], x);
        r[i][j] += c;
        for (int l = 0; l < d; ++l) x[l] -= c * q1[i][l];
      }
    double nrm = sqrt(sf_dot(d, x, x));
    r[j][j] = nrm;
    for (int l = 0; l < d; ++l) q1[j][l] = nrm > 0.0 ? x[l] / nrm : 0.0;
  }
}

/* x minus its components along the rows of q1, twice; coef gets q1 x. */
static void sf_reject(int q, int d, double q1[][SF_L], double* x, double* coef) {
  for (int i = 0; i < q; ++i) coef[i] = 0.0;
  for (int pass = 0; pass < 2; ++pass)
    for (int i = 0; i < q; ++i) {
      double c = sf_dot(d, q1[i], x);
      coef[i] += c;
      for (int l = 0; l < d; ++l) x[l] -= c * q1[i][l];
    }
}

/* Solve r y = b (r upper triangular, q x q) in place. */
static void sf_backsub(int q, double r[][SF_L], double* b) {
  for (int i = q - 1; i >= 0; --i) {
    double s = b[i];
    for (int j = i + 1; j < q; ++j) s -= r[i][j] * b[j];
    b[i] = s / r[i][i];
  }
}

/* Goldfarb-Idnani (safefilter/gi.py) on rows g_i w >= rhs_i, identity metric, from w.
 * Returns 1 at the optimum (w, its active rows and multipliers); 0 when row *p is a
 * nonnegative combination of the active rows (the Farkas vector is 1 on *p and -r on
 * the active rows); -1 when out of steps. */
static int sf_gi(int nk, double g[][SF_M], const double* rhs, double* w, int* act, double* lam,
                 int* na_out, int* p_out, double* r_out, int* steps) {
  int na = 0;
  int limit = 10 * (nk + SF_M) + 50, taken = 0;
  *na_out = 0;
  unsigned char on[SF_ROWS];
  double q1[SF_L][SF_L], rr[SF_L][SF_L];
  int valid = 0; /* rows of q1 that are current for act[0..] */
  memset(on, 0, (size_t)nk);
  while (taken < limit) {
    int p = -1;
    double smin = INFINITY;
    for (int j = 0; j < na; ++j) on[act[j]] = 1;
    for (int i = 0; i < nk; ++i) {
      if (on[i]) continue;
      double s = sf_dot(SF_M, g[i], w) - rhs[i];
      if (s < smin) { smin = s; p = i; }
    }
    for (int j = 0; j < na; ++j) on[act[j]] = 0;
    if (p < 0 || smin >= -SF_FEAS_TOL) { *na_out = na; *steps += taken; return 1; }
    double lam_p = 0.0;
    const double* gp = g[p];
    while (taken < limit) {
      double z[SF_L], r[SF_L];
      const double* cols[SF_L];
      ++taken;
      memcpy(z, gp, sizeof(double) * SF_M);
      if (na > 0) {
        for (int j = 0; j < na; ++j) cols[j] = g[act[j]];
        sf_qr(valid, na, SF_M, cols, q1, rr);
        valid = na;
        sf_reject(na, SF_M, q1, z, r);
        sf_backsub(na, rr, r);
      }
      double t1 = INFINITY, rmax = 1.0;
      int drop = -1;
      for (int j = 0; j < na; ++j) rmax = fmax(rmax, fabs(r[j]));
      for (int j = 0; j < na; ++j)
        if (r[j] > 1e-12 * rmax && lam[j] / r[j] < t1) { t1 = lam[j] / r[j]; drop = j; }
      double zz = sf_dot(SF_M, z, z), t2 = INFINITY;
      if (na < SF_M && zz > SF_DEPENDENT_TOL * sf_dot(SF_M, gp, gp))
        t2 = -(sf_dot(SF_M, gp, w) - rhs[p]) / zz;
      if (isinf(t1) && isinf(t2)) {
        *na_out = na;
        *p_out = p;
        for (int j = 0; j < na; ++j) r_out[j] = r[j];
        *steps += taken;
        return 0;
      }
      double t = t1 < t2 ? t1 : t2;
      if (!isinf(t2))
        for (int i = 0; i < SF_M; ++i) w[i] += t * z[i];
      for (int j = 0; j < na; ++j) lam[j] -= t * r[j];
      lam_p += t;
      if (t2 <= t1) {
        act[na] = p; lam[na] = lam_p; ++na;
        break;
      }
      for (int j = drop; j < na - 1; ++j) { act[j] = act[j + 1]; lam[j] = lam[j + 1]; }
      --na;
      if (valid > drop) valid = drop;
    }
  }
  *steps += taken;
  return -1;
}

/* The KKT certificate of safefilter/gi.py check_kkt: every row met, the active rows
 * tight, lam >= 0 and Q (u - uref) = sum_j lam_j n_j, each to SF_KKT_TOL (relative). */
static int sf_kkt(const double* q, const double* uref, int nk, double n[][SF_M],
                  const double* rhs, const double* u, const int* act, const double* lam, int na) {
  double size = 1.0;
  for (int i = 0; i < SF_M; ++i) size = fmax(size, 1.0 + fabs(u[i]));
  for (int i = 0; i < nk; ++i)
    if (sf_dot(SF_M, n[i], u) - rhs[i] < -SF_KKT_TOL * size) return 0;
  for (int j = 0; j < na; ++j)
    if (fabs(sf_dot(SF_M, n[act[j]], u) - rhs[act[j]]) > SF_KKT_TOL * size) return 0;
  double d[SF_M], grad[SF_M], res2 = 0.0, g2 = 0.0, lsum = 0.0;
  for (int i = 0; i < SF_M; ++i) d[i] = u[i] - uref[i];
  sf_matvec(q, d, grad);
  for (int j = 0; j < na; ++j) lsum += fabs(lam[j]);
  for (int i = 0; i < SF_M; ++i) {
    double r = grad[i];
    for (int j = 0; j < na; ++j) r -= n[act[j]][i] * lam[j];
    res2 += r * r;
    g2 += grad[i] * grad[i];
  }
  double scale = sqrt(g2) + lsum;
  for (int j = 0; j < na; ++j)
    if (lam[j] < -SF_KKT_TOL * scale) return 0;
  /* plus the rounding floor of Q (u - uref), as safefilter.gi.rounding_floor */
  double qrow = 0.0, umax = 0.0, rmax = 0.0;
  for (int i = 0; i < SF_M; ++i) {
    double row = 0.0;
    for (int j = 0; j < SF_M; ++j) row += fabs(q[i * SF_M + j]);
    qrow = fmax(qrow, row);
    umax = fmax(umax, fabs(u[i]));
    rmax = fmax(rmax, fabs(uref[i]));
  }
  double floor_ = 16.0 * DBL_EPSILON * qrow * (umax + rmax);
  return sqrt(res2) <= SF_KKT_TOL * scale + floor_ + 1e-300;
}

/* The Farkas certificate of safefilter/gi.py check_farkas, y = 1 on row p and
 * max(-r_j, 0) on the active rows; every feasible u lies in the control box. */
static int sf_farkas(double n[][SF_M], const double* rhs, int p, const int* act,
                     const double* r, int na) {
  double w[SF_M], yb = rhs[p], size = 1.0 + fabs(rhs[p]), reach = 0.0;
  memcpy(w, n[p], sizeof(double) * SF_M);
  for (int j = 0; j < na; ++j) {
    double y = fmax(-r[j], 0.0);
    for (int i = 0; i < SF_M; ++i) w[i] += y * n[act[j]][i];
    yb += y * rhs[act[j]];
    size += y * (1.0 + fabs(rhs[act[j]]));
  }
  for (int i = 0; i < SF_M; ++i) /* 0 where w_i is 0: an unbounded control it leaves out */
    if (w[i] != 0.0) reach += fabs(w[i]) * fmax(fabs(sf_umin[i]), fabs(sf_umax[i]));
  return yb - reach > SF_KKT_TOL * size;
}

/* minimize (u-uref)^T Q (u-uref) s.t. a u <= b, Q = L L^T (chol: L, row-major lower).
 * Returns 1 with u (KKT checked); 0 when the rows are inconsistent (*certified: the
 * Farkas vector checked); -1 when the steps run out or the KKT check fails. */
static int sf_qp(const double* q, const double* chol, const double* uref, int nrows,
                 const double* a, const double* b, double* u, int* certified, int* steps) {
  double n[SF_ROWS][SF_M];
  double rhs[SF_ROWS], w[SF_M], lam[SF_L], r[SF_L];
  int nk, act[SF_L], na = 0, p = -1;
  *certified = 1;
  if (!sf_normalize(nrows, a, b, n, rhs, &nk)) return 0;
#if SF_ADAPTED || SF_METRIC
  double g[SF_ROWS][SF_M];
  for (int i = 0; i < nk; ++i) /* g_i = L^{-1} n_i */
    for (int l = 0; l < SF_M; ++l) {
      double s = n[i][l];
      for (int j = 0; j < l; ++j) s -= chol[l * SF_M + j] * g[i][j];
      g[i][l] = s / chol[l * SF_M + l];
    }
  for (int l = 0; l < SF_M; ++l) { /* w = L^T uref */
    w[l] = 0.0;
    for (int j = l; j < SF_M; ++j) w[l] += chol[j * SF_M + l] * uref[j];
  }
#else
  double (*g)[SF_M] = n;
  (void)chol;
  memcpy(w, uref, sizeof(double) * SF_M);
#endif
  int rc = sf_gi(nk, g, rhs, w, act, lam, &na, &p, r, steps);
  if (rc < 0) return -1;
  if (rc == 0) {
    *certified = sf_farkas(n, rhs, p, act, r, na);
    return 0;
  }
#if SF_ADAPTED || SF_METRIC
  for (int l = SF_M - 1; l >= 0; --l) { /* u = L^{-T} w */
    double s = w[l];
    for (int j = l + 1; j < SF_M; ++j) s -= chol[j * SF_M + l] * u[j];
    u[l] = s / chol[l * SF_M + l];
  }
#else
  memcpy(u, w, sizeof(double) * SF_M);
#endif
  return sf_kkt(q, uref, nk, n, rhs, u, act, lam, na) ? 1 : -1;
}

/* The primal active-set LP of safefilter/lp.py: minimize t (the last of SF_L unknowns)
 * s.t. rows z <= rhs (unit norm) from the feasible z; Bland's rule. Returns 1 with z at
 * the optimum once its certificate checks; -1 otherwise (infeasible start, unbounded,
 * out of steps, certificate failed). */
static int sf_lp(int nr, double rows[][SF_L], const double* rhs, double* z, int* unique,
                 int* steps, int* work_out, double* lam_out, int* nw_out) {
  const int d = SF_L;
  double c[SF_L] = {0.0};
  c[d - 1] = 1.0;
  double scale = 1.0, zmax = 0.0, viol = -INFINITY;
  for (int i = 0; i < nr; ++i) scale = fmax(scale, 1.0 + fabs(rhs[i]));
  for (int l = 0; l < d; ++l) zmax = fmax(zmax, fabs(z[l]));
  scale += zmax;
  for (int i = 0; i < nr; ++i) viol = fmax(viol, sf_dot(d, rows[i], z) - rhs[i]);
  if (viol > SF_CERT_TOL * scale) return -1;
  int work[SF_L], nw = 0, limit = 20 * (nr + d) + 50;
  double room[SF_ROWS]; /* rhs - rows z, kept up to date along the steps */
  for (int i = 0; i < nr; ++i) room[i] = rhs[i] - sf_dot(d, rows[i], z);
  double q1[SF_L][SF_L], rr[SF_L][SF_L];
  int valid = 0; /* rows of q1 current for work[0..] */
  for (int step = 1; step <= limit; ++step) {
    double p[SF_L], coef[SF_L];
    const double* cols[SF_L];
    for (int j = 0; j < nw; ++j) cols[j] = rows[work[j]];
    sf_qr(valid, nw, d, cols, q1, rr);
    valid = nw;
    int moved = 0, enter = -1;
    if (nw < d) { /* downhill in c within the working rows' null space */
      for (int l = 0; l < d; ++l) p[l] = -c[l];
      sf_reject(nw, d, q1, p, coef);
      moved = sqrt(sf_dot(d, p, p)) > SF_STEP_TOL * 2.0; /* 1 + |c| */
    }
    if (!moved) { /* at a vertex of the working set: the multipliers A_W^T lam = -c */
      double lam[SF_L], lmax = 0.0;
      for (int j = 0; j < nw; ++j) lam[j] = -sf_dot(d, q1[j], c);
      sf_backsub(nw, rr, lam);
      for (int j = 0; j < nw; ++j) lmax = fmax(lmax, fabs(lam[j]));
      int drop = -1;
      for (int j = 0; j < nw; ++j)
        if (lam[j] < -SF_STEP_TOL * (1.0 + lmax) && (drop < 0 || work[j] < work[drop])) drop = j;
      if (drop < 0) { /* the certificate */
        double size = scale, station2 = 0.0, gap = z[d - 1], vmax = -INFINITY, lmin = 0.0;
        double lsum = 0.0, lpos = INFINITY;
        for (int j = 0; j < nw; ++j) {
          size += fabs(lam[j]);
          lsum += lam[j];
          lpos = fmin(lpos, lam[j]);
        }
        *unique = nw == d && lpos > SF_UNIQUE_TOL * (1.0 + lsum); /* lp.py LPResult.unique */
        for (int i = 0; i < nr; ++i) vmax = fmax(vmax, sf_dot(d, rows[i], z) - rhs[i]);
        for (int l = 0; l < d; ++l) {
          double s = c[l];
          for (int j = 0; j < nw; ++j) s += rows[work[j]][l] * lam[j];
          station2 += s * s;
        }
        for (int j = 0; j < nw; ++j) { gap += lam[j] * rhs[work[j]]; lmin = fmin(lmin, lam[j]); }
        *steps += step;
        if (vmax > SF_CERT_TOL * size || sqrt(station2) > SF_CERT_TOL * size ||
            fabs(gap) > SF_CERT_TOL * size || lmin < -SF_CERT_TOL * size)
          return -1;
        *nw_out = nw; /* the optimum's tight rows and multipliers: a basic dual solution */
        for (int j = 0; j < nw; ++j) { work_out[j] = work[j]; lam_out[j] = lam[j]; }
        return 1;
      }
      /* leave row drop, keep the others tight: A_W p = -e_drop, p = Q1^T y, R^T y = -e */
      double y[SF_L];
      for (int j = 0; j < nw; ++j) {
        double s = j == drop ? -1.0 : 0.0;
        for (int i = 0; i < j; ++i) s -= rr[i][j] * y[i];
        y[j] = s / rr[j][j];
      }
      for (int l = 0; l < d; ++l) {
        p[l] = 0.0;
        for (int j = 0; j < nw; ++j) p[l] += q1[j][l] * y[j];
      }
      for (int j = drop; j < nw - 1; ++j) work[j] = work[j + 1];
      --nw;
      if (valid > drop) valid = drop;
    }
    /* the ratio step: the first row that blocks p joins the working set */
    double pn = sqrt(sf_dot(d, p, p)), best = INFINITY, floor = SF_STEP_TOL * pn;
    double ratio[SF_ROWS];
    double ap[SF_ROWS];
    for (int i = 0; i < nr; ++i) ap[i] = sf_dot(d, rows[i], p);
    for (int i = 0; i < nr; ++i) { /* branch-free: which rows block is a coin toss */
      int blk = ap[i] > floor;
      double q = (room[i] > 0.0 ? room[i] : 0.0) / (blk ? ap[i] : 1.0);
      ratio[i] = blk ? q : INFINITY;
    }
    for (int j = 0; j < nw; ++j) ratio[work[j]] = INFINITY; /* the working rows stay */
    double b4[4] = {INFINITY, INFINITY, INFINITY, INFINITY}; /* four chains: min in parallel */
    int i4 = 0;
    for (; i4 + 3 < nr; i4 += 4)
      for (int l = 0; l < 4; ++l) b4[l] = ratio[i4 + l] < b4[l] ? ratio[i4 + l] : b4[l];
    for (; i4 < nr; ++i4) b4[0] = ratio[i4] < b4[0] ? ratio[i4] : b4[0];
    for (int l = 0; l < 4; ++l) best = b4[l] < best ? b4[l] : best;
    if (isinf(best)) { *steps += step; return -1; } /* unbounded */
    double tie = best + SF_STEP_TOL * (1.0 + best);
    for (int i = 0; i < nr && enter < 0; ++i)
      if (ratio[i] <= tie) enter = i;
    for (int l = 0; l < d; ++l) z[l] += best * p[l];
    for (int i = 0; i < nr; ++i) room[i] -= best * ap[i];
    work[nw++] = enter;
  }
  *steps += limit;
  return -1;
}

/* Phase one: t* = min over u in U of max_i (S_i u - s_i) by sf_lp, from the hard set's
 * point nearest the box centre (sf_qp). Returns 1 with t*, u* (*unique: the only control
 * attaining t*) and the conflict (qp.conflicting_rows: the optimum's tight rows with a
 * positive multiplier, over [safety rows, hard rows], and their Farkas multipliers, *nc
 * of them); 0 when the hard rows alone are inconsistent (Farkas-certified); -1 when a
 * certificate fails. */
static int sf_phase_one(int k, const double* sa, const double* sb, int nh, const double* ha,
                        const double* hb, double* tstar, double* uvert, int* unique,
                        int* steps, int* crow, double* cy, int* nc) {
  double rows[SF_ROWS][SF_L];
  double rhs[SF_ROWS], eye[SF_M * SF_M], centre[SF_M], u0[SF_M], z[SF_L], norm[SF_ROWS];
  int nr = k + nh, certified;
  for (int i = 0; i < SF_M * SF_M; ++i) eye[i] = (i % (SF_M + 1)) == 0;
  for (int i = 0; i < SF_M; ++i) /* the box centre; a finite side, or 0, if unbounded */
    centre[i] = isfinite(sf_umin[i]) && isfinite(sf_umax[i]) ? 0.5 * (sf_umin[i] + sf_umax[i])
                : isfinite(sf_umin[i]) ? sf_umin[i] : isfinite(sf_umax[i]) ? sf_umax[i] : 0.0;
  int rc = sf_qp(eye, eye, centre, nh, ha, hb, u0, &certified, steps);
  if (rc < 0 || (rc == 0 && !certified)) return -1;
  if (rc == 0) return 0;
  double t0 = -INFINITY;
  for (int i = 0; i < SF_M; ++i) u0[i] = fmin(fmax(u0[i], sf_umin[i]), sf_umax[i]);
  for (int i = 0; i < k; ++i) t0 = fmax(t0, sf_dot(SF_M, sa + i * SF_M, u0) - sb[i]);
  t0 += 1e-12 * (1.0 + fabs(t0));
  for (int i = 0; i < nr; ++i) {
    const double* src = i < k ? sa + i * SF_M : ha + (i - k) * SF_M;
    for (int j = 0; j < SF_M; ++j) rows[i][j] = src[j];
    rows[i][SF_M] = i < k ? -1.0 : 0.0;
    rhs[i] = i < k ? sb[i] : hb[i - k];
    double nrm = sqrt(sf_dot(SF_L, rows[i], rows[i]));
    norm[i] = nrm > 1e-300 ? nrm : 1.0;
    if (nrm > 1e-300) {
      double inv = 1.0 / nrm;
      for (int j = 0; j < SF_L; ++j) rows[i][j] *= inv;
      rhs[i] *= inv;
    }
  }
  memcpy(z, u0, sizeof(double) * SF_M);
  z[SF_M] = t0;
  int work[SF_L], nw = 0;
  double lam[SF_L], lsum = 0.0;
  if (sf_lp(nr, rows, rhs, z, unique, steps, work, lam, &nw) < 0) return -1;
  *tstar = z[SF_M];
  memcpy(uvert, z, sizeof(double) * SF_M);
  for (int j = 0; j < nw; ++j) lsum += lam[j];
  int order[SF_L], n = 0;
  for (int j = 0; j < nw; ++j)
    if (lam[j] > 1e-12 * lsum) order[n++] = j;
  for (int a = 1; a < n; ++a) /* by row, as qp.conflicting_rows sorts them */
    for (int b = a; b > 0 && work[order[b]] < work[order[b - 1]]; --b) {
      int t = order[b]; order[b] = order[b - 1]; order[b - 1] = t;
    }
  for (int j = 0; j < n; ++j) {
    crow[j] = work[order[j]];
    cy[j] = lam[order[j]] / norm[work[order[j]]];
  }
  *nc = n;
  return 1;
}

#if SF_ADAPTED
/* Q of the adapted metric from the scatter matrix s (column-major): Jacobi
 * eigenvalues w, normalised by the largest and floored at SF_MIN_EIG; identity if
 * the largest is not positive. */
static void sf_adapted_metric(const double* s, double* q) {
  double a[SF_M][SF_M], v[SF_M][SF_M];
  for (int i = 0; i < SF_M; ++i)
    for (int j = 0; j < SF_M; ++j) { a[i][j] = s[j * SF_M + i]; v[i][j] = i == j; }
  for (int sweep = 0; sweep < 50; ++sweep) {
    double off = 0.0, diag = 0.0;
    for (int i = 0; i < SF_M; ++i) {
      diag += a[i][i] * a[i][i];
      for (int j = i + 1; j < SF_M; ++j) off += a[i][j] * a[i][j];
    }
    if (off <= 1e-34 * diag || off == 0.0) break;
    for (int p = 0; p < SF_M; ++p)
      for (int q = p + 1; q < SF_M; ++q) {
        if (a[p][q] == 0.0) continue;
        double theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
        double t = (theta >= 0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1.0));
        double cs = 1.0 / sqrt(t * t + 1.0), sn = t * cs;
        for (int k = 0; k < SF_M; ++k) {
          double akp = a[k][p], akq = a[k][q];
          a[k][p] = cs * akp - sn * akq; a[k][q] = sn * akp + cs * akq;
        }
        for (int k = 0; k < SF_M; ++k) {
          double apk = a[p][k], aqk = a[q][k];
          a[p][k] = cs * apk - sn * aqk; a[q][k] = sn * apk + cs * aqk;
        }
        for (int k = 0; k < SF_M; ++k) {
          double vkp = v[k][p], vkq = v[k][q];
          v[k][p] = cs * vkp - sn * vkq; v[k][q] = sn * vkp + cs * vkq;
        }
      }
  }
  double wmax = -INFINITY;
  for (int i = 0; i < SF_M; ++i) wmax = fmax(wmax, a[i][i]);
  for (int i = 0; i < SF_M; ++i)
    for (int j = 0; j < SF_M; ++j) {
      double sum = 0.0;
      if (wmax > 0.0)
        for (int k = 0; k < SF_M; ++k) sum += v[i][k] * v[j][k] * fmax(a[k][k] / wmax, SF_MIN_EIG);
      q[i * SF_M + j] = wmax > 0.0 ? sum : (double)(i == j);
    }
}
#endif

static int sf_finite(int n, const double* v) {
  int bad = 0; /* branch-free: an all-ones exponent is inf or NaN */
  for (int i = 0; i < n; ++i) {
    uint64_t bits;
    memcpy(&bits, v + i, sizeof bits);
    bad |= (bits & 0x7ff0000000000000ULL) == 0x7ff0000000000000ULL;
  }
  return !bad;
}

/* u_ref farther from the box centre than SF_FAR_FIELD box widths (in some axis). */
static int sf_far(const double* uref) {
  double width = 0.0;
  for (int i = 0; i < SF_M; ++i) /* an unbounded box has no far field (as qp.is_far) */
    if (!isfinite(sf_umin[i]) || !isfinite(sf_umax[i])) return 0;
  for (int i = 0; i < SF_M; ++i)
    width = fmax(width, fmax(sf_umax[i] - sf_umin[i], fmax(fabs(sf_umax[i]), fabs(sf_umin[i]))));
  for (int i = 0; i < SF_M; ++i)
    if (fabs(uref[i] - 0.5 * (sf_umin[i] + sf_umax[i])) > SF_FAR_FIELD * width) return 1;
  return 0;
}

/* One problem. o: SF_K slots of SF_NO numbers; mask: 1 for a slot in use; uref: SF_MU
 * numbers (unread with SF_COST); u: SF_M (the controls, then the relaxations s); phi and
 * active: SF_NS rows; clf: V, gamma(V) and delta of each CLF; conf: where infeasible, the
 * conflicting rows (SF_CONF_WIDTH numbers each after their count conf[0]: the row's id
 * (a buffer row j < SF_NS, or SF_NS + its place among the hard rows), its Farkas
 * multiplier, its b and its A over the controls), else conf[0] = 0; *steps gets the
 * solver steps taken. */
static int sf_one(const double* x, const double* o, const double* mask, const double* uref_in,
                  double* u, double* slack, double* phi, unsigned char* active, int* bad,
                  int* steps, double* clf, double* conf) {
  double lf[SF_NS + 1], lg[SF_NS * SF_M + 1], lo[SF_R + 1], ain[SF_R * SF_M + 1], up[SF_R + 1];
  double s[SF_M * SF_M], uref[SF_M], clfv[2 * SF_NC + 1];
  double a[SF_ROWS * SF_M], b[SF_ROWS], relaxed[SF_ROWS];
  int rowid[SF_ROWS];
  casadi_int iw[SF_SZ_IW + 1];
  casadi_real w[SF_SZ_W + 1];
  *bad = -1;
  *slack = 0.0;
  *steps = 0;
  conf[0] = 0.0;
  if (!sf_finite(SF_N, x) || (!SF_COST && !sf_finite(SF_MU, uref_in))) return SF_ERR_NONFINITE;
  for (int j = 0; j < SF_K; ++j)
    if (mask[j] != 0.0 && !sf_finite(SF_NO, o + j * SF_NO)) { *bad = j; return SF_ERR_NONFINITE; }
  for (int i = 0; i < SF_M; ++i) uref[i] = !SF_COST && i < SF_MU ? uref_in[i] : 0.0;
  const casadi_real* arg[SF_SZ_ARG + 1] = {x, o, mask};
  casadi_real* res[SF_SZ_RES + 1] = {phi, lf, lg, lo, ain, up, s, s, s};
  res[SF_OUT_U0] = uref; /* with SF_COST: the reference control, written over the zeros */
  res[SF_OUT_CLF] = clfv;
  if (SF_PROBLEM(arg, res, iw, w, 0)) return SF_ERR_SOLVER;
  for (int i = 0; i < SF_NC; ++i) { clf[i] = clfv[i]; clf[SF_NC + i] = clfv[SF_NC + i]; }
  if (SF_COST && !sf_finite(SF_MU, uref)) return SF_ERR_UNDEFINED;
  int k = 0;
  for (int j = 0; j < SF_NS; ++j) {
    int on = j >= SF_PK || mask[j % SF_K] != 0.0;
    if (on && !(isfinite(phi[j]) && isfinite(lf[j]) && sf_finite(SF_M, lg + j * SF_M))) {
      *bad = j;
      return SF_ERR_UNDEFINED;
    }
    active[j] = on && (SF_SELECT_ALL || phi[j] >= 0.0);
    if (!active[j]) continue;
    for (int i = 0; i < SF_M; ++i) a[k * SF_M + i] = lg[j * SF_M + i];
    rowid[k] = j;
    b[k++] = -lf[j] - SF_DECAY_OF(j) * phi[j];
  }
  int nh = 0;
  double* ha = a + k * SF_M;
  double* hb = b + k;
  for (int i = 0; i < SF_M; ++i) { /* the box's finite sides (qp.Constraints.hard_A) */
    if (!isfinite(sf_umax[i])) continue;
    for (int l = 0; l < SF_M; ++l) ha[nh * SF_M + l] = i == l;
    hb[nh++] = sf_umax[i];
  }
  for (int i = 0; i < SF_M; ++i) {
    if (!isfinite(sf_umin[i])) continue;
    for (int l = 0; l < SF_M; ++l) ha[nh * SF_M + l] = -(double)(i == l);
    hb[nh++] = -sf_umin[i];
  }
  for (int pass = 0; pass < 2; ++pass)
    for (int i = 0; i < SF_R; ++i) {
      double bound = pass == 0 ? up[i] : -lo[i];
      if (!isfinite(bound)) continue;
      for (int l = 0; l < SF_M; ++l) ha[nh * SF_M + l] = (pass == 0 ? 1.0 : -1.0) * ain[l * SF_R + i];
      hb[nh++] = bound;
    }
  if (sf_far(uref)) return SF_FAR; /* phi and active are set; the exact method does the rest */
  int nrows = k + nh;
  int pass_ok = 1;
  for (int i = 0; i < nrows && pass_ok; ++i) pass_ok = sf_dot(SF_M, a + i * SF_M, uref) <= b[i];
  if (pass_ok) {
    memcpy(u, uref, sizeof(double) * SF_M);
    for (int i = 0; i < SF_NC; ++i) clf[2 * SF_NC + i] = 0.0;
    return SF_PASSTHROUGH;
  }
  double q[SF_M * SF_M], chol[SF_M * SF_M];
#if SF_ADAPTED
  sf_adapted_metric(s, q);
  for (int i = 0; i < SF_M; ++i) /* Cholesky: q = L L^T */
    for (int j = 0; j <= i; ++j) {
      double v = q[i * SF_M + j];
      for (int l = 0; l < j; ++l) v -= chol[i * SF_M + l] * chol[j * SF_M + l];
      chol[i * SF_M + j] = i == j ? sqrt(v) : v / chol[j * SF_M + j];
      if (i != j) chol[j * SF_M + i] = 0.0;
    }
#elif SF_METRIC
  memcpy(q, sf_q, sizeof q);
  memcpy(chol, sf_qchol, sizeof chol);
#else
  for (int i = 0; i < SF_M * SF_M; ++i) q[i] = chol[i] = (i % (SF_M + 1)) == 0;
#endif
  int status = SF_PROJECTED, certified;
  int rc = sf_qp(q, chol, uref, nrows, a, b, u, &certified, steps);
  if (rc < 0) return SF_ERR_SOLVER;
  if (rc == 0) {
    double tstar, uvert[SF_M];
    if (k == 0) return certified ? SF_ERR_EMPTY : SF_ERR_SOLVER;
    int unique = 0, crow[SF_L], nconf = 0;
    double cy[SF_L];
    int one = sf_phase_one(k, a, b, nh, ha, hb, &tstar, uvert, &unique, steps, crow, cy, &nconf);
    if (one < 0) return SF_ERR_SOLVER;
    if (one == 0) return SF_ERR_EMPTY;
    double ubig = 0.0, scale = 0.0;
    int bounded = 1;
    for (int i = 0; i < SF_M; ++i) {
      if (isfinite(sf_umin[i])) ubig = fmax(ubig, fabs(sf_umin[i])); else bounded = 0;
      if (isfinite(sf_umax[i])) ubig = fmax(ubig, fabs(sf_umax[i])); else bounded = 0;
    }
    if (!bounded) { /* as qp._row_scale: the controls in play, the phase-one vertex's */
      ubig = fmax(ubig, 1.0);
      for (int i = 0; i < SF_M; ++i) ubig = fmax(ubig, fabs(uvert[i]));
    }
    for (int i = 0; i < k; ++i) {
      double row = fabs(b[i]);
      for (int l = 0; l < SF_M; ++l) row += fabs(a[i * SF_M + l]) * ubig;
      scale = fmax(scale, row);
    }
    scale += 1.0 + fabs(tstar);
    double widen = 1.0;
    int found = unique && tstar >= 0.0; /* u* is the only control in the relaxed set */
    if (found) memcpy(u, uvert, sizeof(double) * SF_M);
    for (int attempt = 0; attempt < 3 && !found; ++attempt, widen *= 1e2) {
      for (int i = 0; i < nrows; ++i)
        relaxed[i] = i < k ? b[i] + fmax(tstar, 0.0) + widen * SF_RELAX_TOL * scale : b[i];
      int again = sf_qp(q, chol, uref, nrows, a, relaxed, u, &certified, steps);
      if (again < 0) return SF_ERR_SOLVER;
      found = again == 1;
    }
    if (!found) return SF_ERR_SOLVER; /* as qp.py: the vertex may not be the closest */
    if (tstar > SF_INFEASIBLE_TOL * scale) {
      status = SF_INFEASIBLE;
      *slack = tstar;
#if SF_CONFLICT
      conf[0] = nconf;
      for (int j = 0; j < nconf; ++j) {
        double* rec = conf + 1 + j * SF_CONF_WIDTH;
        int r = crow[j];
        rec[0] = r < k ? rowid[r] : SF_NS + (r - k);
        rec[1] = cy[j];
        rec[2] = b[r];
        for (int l = 0; l < SF_MU; ++l) rec[3 + l] = a[r * SF_M + l];
      }
#endif
    }
  }
  for (int i = 0; i < SF_M; ++i) u[i] = fmin(fmax(u[i], sf_umin[i]), sf_umax[i]);
  for (int i = 0; i < SF_NC; ++i) clf[2 * SF_NC + i] = u[SF_MU + i] / sf_sscale[i];
  return status;
}

/* One problem in the caller's buffers: ctx = {x, O, u_ref, u, slack, phi, active, bad,
 * steps, clf, conf} (every call passes its own, so filters loaded from one library never share
 * state); the first k obstacle slots are in use. */
int sf_call(void** ctx, int k) {
  double mask[SF_K];
  for (int j = 0; j < SF_K; ++j) mask[j] = j < k;
  return sf_one(ctx[0], ctx[1], mask, ctx[2], ctx[3], ctx[4], ctx[5], ctx[6], ctx[7], ctx[8],
                ctx[9], ctx[10]);
}

/* n problems, arrays stacked row by row; returns the first error's problem index or -1
 * (SF_FAR is not an error: the caller solves those problems exactly). */
int sf_batch(int n, const double* x, const double* o, const double* mask, const double* uref,
             double* u, double* slack, double* phi, unsigned char* active, int* status,
             int* bad, int* steps, double* clf, double* conf) {
  int first_error = -1;
  for (int i = 0; i < n; ++i) {
    status[i] = sf_one(x + i * SF_N, o + i * SF_K * SF_NO, mask + i * SF_K, uref + i * SF_MU,
                       u + i * SF_M, slack + i, phi + i * SF_NS, active + i * SF_NS, bad + i,
                       steps + i, clf + i * (3 * SF_NC + 1), conf + i * SF_CONF_SIZE);
    if (status[i] < 0 && status[i] != SF_FAR && first_error < 0) first_error = i;
  }
  return first_error;
}
