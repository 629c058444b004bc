/* The filter's decision in C: the same algorithm as safefilter/qp.py, step for step.
 *
 * Compiled together with (1) a block of #defines written by safefilter/codegen.py and
 * (2) the CasADi-generated function SF_PROBLEM(x, O, mask) -> (phi, Lf, Lg, lower, A,
 * upper[, S]) for SF_K obstacle slots. Reentrant: nothing here is static and mutable;
 * every scratch array lives on the caller's stack and every call gets its own buffers,
 * so any number of threads may call one library at once.
 *
 * Status codes: 0 passthrough, 1 projected, 2 infeasible; negative codes are errors
 * that the Python side turns into exceptions; SF_FAR asks it to solve the problem with
 * the exact (rational) method of safefilter/qp.py, for a u_ref so far outside the control
 * box that double rounding in the QP would show.
 */
#include <math.h>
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
#define SF_KKT_TOL 1e-9
#define SF_ROWS (SF_K + 2 * SF_M + 2 * SF_R)
#define SF_L (SF_M + 1)

static const double sf_umin[SF_M] = SF_UMIN;
static const double sf_umax[SF_M] = SF_UMAX;

/* What this library was built for; codegen.py refuses a library that reports otherwise. */
const char* sf_fingerprint(void) { return SF_FINGERPRINT; }

/* Solve a x = b (n x n, row-major, overwritten) by Gaussian elimination with partial
 * pivoting; returns |det a|, 0 when singular. */
static double sf_gauss(int n, double* a, double* b) {
  double det = 1.0;
  for (int c = 0; c < n; ++c) {
    int piv = c;
    for (int r = c + 1; r < n; ++r)
      if (fabs(a[r * n + c]) > fabs(a[piv * n + c])) piv = r;
    if (a[piv * n + c] == 0.0) return 0.0;
    if (piv != c) {
      for (int j = 0; j < n; ++j) {
        double t = a[c * n + j]; a[c * n + j] = a[piv * n + j]; a[piv * n + j] = t;
      }
      double t = b[c]; b[c] = b[piv]; b[piv] = t;
    }
    det *= fabs(a[c * n + c]);
    for (int r = c + 1; r < n; ++r) {
      double f = a[r * n + c] / a[c * n + c];
      for (int j = c; j < n; ++j) a[r * n + j] -= f * a[c * n + j];
      b[r] -= f * b[c];
    }
  }
  for (int c = n - 1; c >= 0; --c) {
    double s = b[c];
    for (int j = c + 1; j < n; ++j) s -= a[c * n + j] * b[j];
    b[c] = s / a[c * n + c];
  }
  return det;
}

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
    for (int j = 0; j < SF_M; ++j) n[*nk][j] = -a[i * SF_M + j] / nrm;
    rhs[(*nk)++] = -b[i] / nrm;
  }
  return 1;
}

/* Goldfarb-Idnani on normalised rows. Returns 1 with u, the active set and its
 * multipliers; 0 for a certificate of inconsistency; -1 when out of steps. */
static int sf_gi(const double* qinv, const double* uref, int nk, double n[][SF_M],
                 const double* rhs, double* u, int* act, double* lam, int* na_out) {
  memcpy(u, uref, sizeof(double) * SF_M);
  int na = 0;
  int max_iter = 10 * (nk + SF_M) + 50;
  for (int it = 0; it < max_iter; ++it) {
    int p = -1;
    double smin = INFINITY;
    for (int i = 0; i < nk; ++i) {
      int is_act = 0;
      for (int j = 0; j < na; ++j) is_act |= act[j] == i;
      if (is_act) continue;
      double s = sf_dot(SF_M, n[i], u) - rhs[i];
      if (s < smin) { smin = s; p = i; }
    }
    if (p < 0 || smin >= -SF_FEAS_TOL) { *na_out = na; return 1; }
    double lam_p = 0.0;
    const double* np_ = n[p];
    for (;;) {
      double qn[SF_M], z[SF_M], r[SF_L];
      sf_matvec(qinv, np_, qn);
      if (na > 0) {
        double mat[SF_L * SF_L], qna[SF_L][SF_M], v[SF_M];
        for (int j = 0; j < na; ++j) sf_matvec(qinv, n[act[j]], qna[j]);
        for (int j = 0; j < na; ++j) {
          for (int l = 0; l < na; ++l) mat[j * na + l] = sf_dot(SF_M, n[act[j]], qna[l]);
          r[j] = sf_dot(SF_M, n[act[j]], qn);
        }
        if (sf_gauss(na, mat, r) == 0.0) return -1;
        for (int i = 0; i < SF_M; ++i) {
          v[i] = np_[i];
          for (int j = 0; j < na; ++j) v[i] -= n[act[j]][i] * r[j];
        }
        sf_matvec(qinv, v, z);
      } else {
        memcpy(z, qn, sizeof(double) * SF_M);
      }
      double t1 = INFINITY, rmax = 1.0;
      int drop = -1;
      for (int j = 0; j < na; ++j) rmax = fmax(rmax, fabs(r[j]));
      for (int j = 0; j < na; ++j)
        if (r[j] > 1e-12 * rmax && lam[j] / r[j] < t1) { t1 = lam[j] / r[j]; drop = j; }
      double zn = sf_dot(SF_M, z, np_);
      double t2 = INFINITY;
      if (na < SF_L && zn > 1e-10 * sf_dot(SF_M, np_, qn))
        t2 = -(sf_dot(SF_M, np_, u) - rhs[p]) / zn;
      if (isinf(t1) && isinf(t2)) return 0;
      double t = t1 < t2 ? t1 : t2;
      if (!isinf(t2))
        for (int i = 0; i < SF_M; ++i) u[i] += t * z[i];
      for (int j = 0; j < na; ++j) lam[j] -= t * r[j];
      lam_p += t;
      if (t2 <= t1) {
        act[na] = p; lam[na] = lam_p; ++na;
        break;
      }
      for (int j = drop; j < na - 1; ++j) { act[j] = act[j + 1]; lam[j] = lam[j + 1]; }
      --na;
    }
  }
  return -1;
}

/* The active rows hold (sf_gi stops only once the others do), lam >= 0 and
 * Q (u - uref) = sum_j lam_j n_j, relative to |Q (u - uref)|. */
static int sf_kkt(const double* q, const double* uref, double n[][SF_M], const double* rhs,
                  const double* u, const int* act, const double* lam, int na) {
  for (int j = 0; j < na; ++j)
    if (sf_dot(SF_M, n[act[j]], u) - rhs[act[j]] < -SF_KKT_TOL) return 0;
  double d[SF_M], grad[SF_M], res2 = 0.0, g2 = 0.0;
  for (int i = 0; i < SF_M; ++i) d[i] = u[i] - uref[i];
  sf_matvec(q, d, grad);
  for (int i = 0; i < SF_M; ++i) {
    double r = grad[i];
    for (int j = 0; j < na; ++j) r -= n[act[j]][i] * lam[j];
    res2 += r * r;
    g2 += grad[i] * grad[i];
  }
  double scale = sqrt(g2);
  for (int j = 0; j < na; ++j)
    if (lam[j] < -SF_KKT_TOL * scale) return 0;
  return sqrt(res2) <= SF_KKT_TOL * scale + 1e-18;
}

/* The exact fallback: the least-cost feasible minimiser over every active set of up to
 * SF_M rows, in the order of Python's itertools.combinations. 1 with u, 0 if none. */
static int sf_enum(const double* q, const double* qinv, const double* uref, int nk,
                   double n[][SF_M], const double* rhs, double* u) {
  double best = INFINITY;
  int found = 0;
  for (int size = 0; size <= (nk < SF_M ? nk : SF_M); ++size) {
    int c[SF_M];
    for (int j = 0; j < size; ++j) c[j] = j;
    for (;;) {
      double cand[SF_M];
      int ok = 1;
      memcpy(cand, uref, sizeof(double) * SF_M);
      if (size > 0) {
        double mat[SF_M * SF_M], mu[SF_M], qn[SF_M][SF_M];
        for (int j = 0; j < size; ++j) sf_matvec(qinv, n[c[j]], qn[j]);
        for (int j = 0; j < size; ++j) {
          for (int l = 0; l < size; ++l) mat[j * size + l] = sf_dot(SF_M, n[c[j]], qn[l]);
          mu[j] = rhs[c[j]] - sf_dot(SF_M, n[c[j]], uref);
        }
        if (sf_gauss(size, mat, mu) <= 1e-12) ok = 0;
        if (ok)
          for (int i = 0; i < SF_M; ++i)
            for (int j = 0; j < size; ++j) cand[i] += qn[j][i] * mu[j];
      }
      for (int i = 0; i < nk && ok; ++i) ok = sf_dot(SF_M, n[i], cand) - rhs[i] >= -1e-10;
      if (ok) {
        double d[SF_M], qd[SF_M];
        for (int i = 0; i < SF_M; ++i) d[i] = cand[i] - uref[i];
        sf_matvec(q, d, qd);
        double cost = sf_dot(SF_M, d, qd);
        if (cost < best) { best = cost; memcpy(u, cand, sizeof(double) * SF_M); found = 1; }
      }
      int j = size - 1; /* next combination */
      while (j >= 0 && c[j] == nk - size + j) --j;
      if (j < 0) break;
      ++c[j];
      for (int l = j + 1; l < size; ++l) c[l] = c[l - 1] + 1;
    }
  }
  return found;
}

/* minimize (u-uref)^T Q (u-uref) s.t. a u <= b: active set, checked, else enumerated.
 * Returns 1 with u; 0 when the active-set method certifies the rows inconsistent. */
static int sf_qp(const double* q, const double* qinv, const double* uref, int nrows,
                 const double* a, const double* b, double* u) {
  double n[SF_ROWS][SF_M];
  double rhs[SF_ROWS];
  int nk, act[SF_L], na = 0;
  double lam[SF_L];
  if (!sf_normalize(nrows, a, b, n, rhs, &nk)) return 0;
  int rc = sf_gi(qinv, uref, nk, n, rhs, u, act, lam, &na);
  if (rc == 0) return 0;
  if (rc == 1 && sf_kkt(q, uref, n, rhs, u, act, lam, na)) return 1;
  return sf_enum(q, qinv, uref, nk, n, rhs, u);
}

/* sf_enum on raw rows (the fallback when the active-set method claims inconsistency of
 * rows that phase one found consistent). */
static int sf_qp_enum(const double* q, const double* qinv, const double* uref, int nrows,
                      const double* a, const double* b, double* u) {
  double n[SF_ROWS][SF_M];
  double rhs[SF_ROWS];
  int nk;
  if (!sf_normalize(nrows, a, b, n, rhs, &nk)) return 0;
  return sf_enum(q, qinv, uref, nk, n, rhs, u);
}

/* Phase one: t* = min over u in U of max_i (S_i u - s_i), by enumerating the vertices of
 * the LP in (u, t). Returns 1 with t*, u*; 0 when the hard rows alone are infeasible. */
static int sf_phase_one(int k, const double* sa, const double* sb, int nh, const double* ha,
                        const double* hb, double* tstar, double* uvert) {
  double rows[SF_ROWS][SF_L];
  double rhs[SF_ROWS];
  int nr = k + nh;
  for (int i = 0; i < nr; ++i) {
    const double* src = i < k ? sa + i * SF_M : ha + (i - k) * SF_M;
    for (int j = 0; j < SF_M; ++j) rows[i][j] = src[j];
    rows[i][SF_M] = i < k ? -1.0 : 0.0;
    rhs[i] = i < k ? sb[i] : hb[i - k];
    double nrm = sqrt(sf_dot(SF_L, rows[i], rows[i]));
    if (nrm > 1e-300) {
      for (int j = 0; j < SF_L; ++j) rows[i][j] /= nrm;
      rhs[i] /= nrm;
    }
  }
  int c[SF_L];
  for (int j = 0; j < SF_L; ++j) c[j] = j;
  int found = 0;
  double best = INFINITY;
  if (nr < SF_L) return 0;
  while (c[0] < k) {
    double mat[SF_L * SF_L], z[SF_L];
    for (int j = 0; j < SF_L; ++j) {
      memcpy(mat + j * SF_L, rows[c[j]], sizeof(double) * SF_L);
      z[j] = rhs[c[j]];
    }
    if (sf_gauss(SF_L, mat, z) > 1e-12) {
      int ok = 1;
      for (int i = 0; i < nr && ok; ++i) ok = sf_dot(SF_L, rows[i], z) <= rhs[i] + 1e-10;
      if (ok && z[SF_M] < best) {
        best = z[SF_M];
        memcpy(uvert, z, sizeof(double) * SF_M);
        found = 1;
      }
    }
    int j = SF_L - 1; /* next combination in lexicographic order */
    while (j >= 0 && c[j] == nr - SF_L + j) --j;
    if (j < 0) break;
    ++c[j];
    for (int l = j + 1; l < SF_L; ++l) c[l] = c[l - 1] + 1;
  }
  *tstar = best;
  return found;
}

#if SF_ADAPTED
/* Q and Q^{-1} of the adapted metric from the scatter matrix s (column-major): Jacobi
 * eigenvalues w, normalised by the largest and floored at SF_MIN_EIG; identity if
 * the largest is not positive. */
static void sf_adapted_metric(const double* s, double* q, double* qinv) {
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
      double sum = 0.0, sum_inv = 0.0;
      if (wmax > 0.0)
        for (int k = 0; k < SF_M; ++k) {
          double w = fmax(a[k][k] / wmax, SF_MIN_EIG);
          sum += v[i][k] * v[j][k] * w;
          sum_inv += v[i][k] * v[j][k] / w;
        }
      q[i * SF_M + j] = wmax > 0.0 ? sum : (double)(i == j);
      qinv[i * SF_M + j] = wmax > 0.0 ? sum_inv : (double)(i == j);
    }
}
#endif

static int sf_finite(int n, const double* v) {
  for (int i = 0; i < n; ++i)
    if (!isfinite(v[i])) return 0;
  return 1;
}

/* u_ref farther from the box centre than SF_FAR_FIELD box widths (in some axis). */
static int sf_far(const double* uref) {
  double width = 0.0;
  for (int i = 0; i < SF_M; ++i)
    width = fmax(width, fmax(sf_umax[i] - sf_umin[i], fmax(fabs(sf_umax[i]), fabs(sf_umin[i]))));
  for (int i = 0; i < SF_M; ++i)
    if (fabs(uref[i] - 0.5 * (sf_umin[i] + sf_umax[i])) > SF_FAR_FIELD * width) return 1;
  return 0;
}

/* One problem. o: SF_K slots of SF_NO numbers; mask: 1 for a slot in use. */
static int sf_one(const double* x, const double* o, const double* mask, const double* uref,
                  double* u, double* slack, double* phi, unsigned char* active, int* bad) {
  double lf[SF_K], lg[SF_K * SF_M], lo[SF_R + 1], ain[SF_R * SF_M + 1], up[SF_R + 1];
  double s[SF_M * SF_M];
  double a[SF_ROWS * SF_M], b[SF_ROWS], relaxed[SF_ROWS];
  casadi_int iw[SF_SZ_IW + 1];
  casadi_real w[SF_SZ_W + 1];
  *bad = -1;
  *slack = 0.0;
  if (!sf_finite(SF_N, x) || !sf_finite(SF_M, uref)) return SF_ERR_NONFINITE;
  for (int j = 0; j < SF_K; ++j)
    if (mask[j] != 0.0 && !sf_finite(SF_NO, o + j * SF_NO)) { *bad = j; return SF_ERR_NONFINITE; }
  const casadi_real* arg[SF_SZ_ARG + 1] = {x, o, mask};
  casadi_real* res[SF_SZ_RES + 1] = {phi, lf, lg, lo, ain, up, s};
  if (SF_PROBLEM(arg, res, iw, w, 0)) return SF_ERR_SOLVER;
  int k = 0;
  for (int j = 0; j < SF_K; ++j) {
    int on = mask[j] != 0.0;
    if (on && !(isfinite(phi[j]) && isfinite(lf[j]) && sf_finite(SF_M, lg + j * SF_M))) {
      *bad = j;
      return SF_ERR_UNDEFINED;
    }
    active[j] = on && (SF_SELECT_ALL || phi[j] >= 0.0);
    if (!active[j]) continue;
    for (int i = 0; i < SF_M; ++i) a[k * SF_M + i] = lg[j * SF_M + i];
    b[k++] = -lf[j] - SF_DECAY * phi[j];
  }
  int nh = 0;
  double* ha = a + k * SF_M;
  double* hb = b + k;
  for (int i = 0; i < SF_M; ++i) {
    for (int l = 0; l < SF_M; ++l) ha[nh * SF_M + l] = i == l;
    hb[nh++] = sf_umax[i];
  }
  for (int i = 0; i < SF_M; ++i) {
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
    return SF_PASSTHROUGH;
  }
  double q[SF_M * SF_M], qinv[SF_M * SF_M];
#if SF_ADAPTED
  sf_adapted_metric(s, q, qinv);
#else
  for (int i = 0; i < SF_M * SF_M; ++i) q[i] = qinv[i] = (i % (SF_M + 1)) == 0;
#endif
  int status = SF_PROJECTED;
  if (!sf_qp(q, qinv, uref, nrows, a, b, u)) {
    double tstar, uvert[SF_M];
    if (k == 0 || !sf_phase_one(k, a, b, nh, ha, hb, &tstar, uvert)) return SF_ERR_EMPTY;
    double ubig = 0.0, scale = 0.0;
    for (int i = 0; i < SF_M; ++i) ubig = fmax(ubig, fmax(fabs(sf_umin[i]), fabs(sf_umax[i])));
    for (int i = 0; i < k; ++i) {
      double row = fabs(b[i]);
      for (int l = 0; l < SF_M; ++l) row += fabs(a[i * SF_M + l]) * ubig;
      scale = fmax(scale, row);
    }
    scale += 1.0 + fabs(tstar);
    double widen = 1.0;
    int found = 0;
    for (int attempt = 0; attempt < 3 && !found; ++attempt, widen *= 1e2) {
      for (int i = 0; i < nrows; ++i)
        relaxed[i] = i < k ? b[i] + fmax(tstar, 0.0) + widen * SF_RELAX_TOL * scale : b[i];
      found = sf_qp(q, qinv, uref, nrows, a, relaxed, u) ||
              sf_qp_enum(q, qinv, uref, nrows, a, relaxed, u);
    }
    if (!found) memcpy(u, uvert, sizeof(double) * SF_M);
    if (tstar > SF_INFEASIBLE_TOL * scale) {
      status = SF_INFEASIBLE;
      *slack = tstar;
    }
  }
  for (int i = 0; i < SF_M; ++i) u[i] = fmin(fmax(u[i], sf_umin[i]), sf_umax[i]);
  return status;
}

/* One problem in the caller's buffers: ctx = {x, O, u_ref, u, slack, phi, active, bad}
 * (every call passes its own, so filters loaded from one library never share state);
 * the first k obstacle slots are in use. */
int sf_call(void** ctx, int k) {
  double mask[SF_K];
  for (int j = 0; j < SF_K; ++j) mask[j] = j < k;
  return sf_one(ctx[0], ctx[1], mask, ctx[2], ctx[3], ctx[4], ctx[5], ctx[6], ctx[7]);
}

/* n problems, arrays stacked row by row; returns the first error's problem index or -1
 * (SF_FAR is not an error: the caller solves those problems exactly). */
int sf_batch(int n, const double* x, const double* o, const double* mask, const double* uref,
             double* u, double* slack, double* phi, unsigned char* active, int* status,
             int* bad) {
  int first_error = -1;
  for (int i = 0; i < n; ++i) {
    status[i] = sf_one(x + i * SF_N, o + i * SF_K * SF_NO, mask + i * SF_K, uref + i * SF_M,
                       u + i * SF_M, slack + i, phi + i * SF_K, active + i * SF_K, bad + i);
    if (status[i] < 0 && status[i] != SF_FAR && first_error < 0) first_error = i;
  }
  return first_error;
}
