/* The predictive filter's search in C: the same plans and search as
 * safefilter/predictive.py, with the horizon as a loop that stops at a plan's first
 * failing step (the Python side evaluates the whole plan: the same verdicts).
 *
 * Compiled together with (1) a block of #defines written by safefilter/predictive_codegen.py
 * and (2) CasADi-generated functions: pf_rows(x, o) -> (phi, base, lg) of one obstacle's
 * rows (PF_P of them; base = L_f phi + decay phi) and its distance, pf_srows(x) -> the
 * same for the PF_S state rows, pf_xstep(x, u) -> the robot's next state, pf_ostep(O) ->
 * the obstacles' (every slot), pf_bounds(x) -> (lo, hi) of the control box, and
 * pf_law_<j>(x, O, mask) -> backup j's control (before clipping). Reentrant: every
 * scratch array is on the caller's stack.
 *
 * A plan from u0 with backup j: x_1 = step(x, u0); at each x_k, k = 1..PF_H, every sensed
 * obstacle is at least PF_KEEP + growth(k) away (where PF_KEEP >= 0) and some control
 * among backup j's and the grid's meets every row the one-step filter imposes; at
 * x_PF_H with PF_CLEAR, no obstacle row is constrained; between, the backup's control.
 * Margins: per slot (distance), then one for the rows; the plan holds where all are >= 0.
 *
 * pf_first: plans from the one-step answer u1, backup by backup; returns the first backup
 * whose plan holds, else -1 (margins: backup 0's whole plan). pf_second: the plans from
 * candidate c (PF_M entries each; it continues with backup c % PF_B) in order; returns
 * the first candidate that holds or -1. The batch forms run the same for N problems.
 */
#include <math.h>
#include <string.h>

#define PF_BIG 1e30
#define PF_OBS (PF_K * PF_NO)

typedef int (*pf_fn)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int);
static pf_fn const pf_laws_list[PF_B] = {PF_LAW_LIST};
static const double pf_grid[PF_G * PF_M] = PF_GRID;

const char *pf_fingerprint(void) { return PF_FINGERPRINT; }

/* one call of a generated function: up to 3 inputs and 4 outputs */
static void pf_call4(pf_fn f, const double *a0, const double *a1, const double *a2,
                     double *r0, double *r1, double *r2, double *r3) {
  const casadi_real *arg[PF_SZ_ARG];
  casadi_real *res[PF_SZ_RES];
  casadi_int iw[PF_SZ_IW + 1];
  casadi_real w[PF_SZ_W + 1];
  arg[0] = a0;
  arg[1] = a1;
  arg[2] = a2;
  res[0] = r0;
  res[1] = r1;
  res[2] = r2;
  res[3] = r3;
  f(arg, res, iw, w, 0);
}
#define pf_call(f, a0, a1, a2, r0, r1, r2) pf_call4(f, a0, a1, a2, r0, r1, r2, 0)

static void pf_clamp(const double *lo, const double *hi, double *u) {
  for (int i = 0; i < PF_M; ++i) u[i] = u[i] < lo[i] ? lo[i] : (u[i] > hi[i] ? hi[i] : u[i]);
}

static void pf_clip(const double *x, double *u) {
  double lo[PF_M], hi[PF_M];
  pf_call(pf_bounds, x, 0, 0, lo, hi, 0);
  pf_clamp(lo, hi, u);
}

/* the margins at state x_k under backup control ub: distances into mg[0..K), rows into
 * the return value */
static double pf_here(int k, const double *x, const double *o, const double *mask,
                      const double *ub, const double *lo, const double *hi, double *mg) {
  double phi[PF_K * PF_P + PF_S + 1], base[PF_K * PF_P + PF_S + 1];
  double lg[(PF_K * PF_P + PF_S + 1) * PF_M];
  int n = 0;
  double top = -PF_BIG;
#if PF_KEEP_ON
  const double grow = 0.5 * PF_ACCEL * (k * PF_DT) * (k * PF_DT);
#endif
  for (int j = 0; j < PF_K; ++j) {
    if (mask[j] == 0.0) continue;
    double d;
    pf_call4(pf_rows, x, o + j * PF_NO, 0, phi + n, base + n, lg + n * PF_M, &d);
#if PF_KEEP_ON
    d = d - PF_KEEP - grow;
    if (d < mg[j]) mg[j] = d;
#endif
    for (int p = 0; p < PF_P; ++p) {
      if (phi[n + p] > top) top = phi[n + p];
    }
    n += PF_P;
  }
#if PF_S
  pf_call(pf_srows, x, 0, 0, phi + n, base + n, lg + n * PF_M);
  int first_state = n;
  n += PF_S;
#else
  int first_state = n;
#endif
  /* keep the constrained rows only */
  int c = 0;
  for (int r = 0; r < n; ++r) {
    if (!(PF_SELECT_ALL || phi[r] >= 0.0)) continue;
    base[c] = base[r];
    for (int i = 0; i < PF_M; ++i) lg[c * PF_M + i] = lg[r * PF_M + i];
    ++c;
  }
  (void)first_state;
  double best = -PF_BIG;
  for (int w = 0; w <= PF_G; ++w) {
    double u[PF_M];
    for (int i = 0; i < PF_M; ++i) {
      double v = w == 0 ? ub[i] : pf_grid[(w - 1) * PF_M + i];
      u[i] = v < lo[i] ? lo[i] : (v > hi[i] ? hi[i] : v);
    }
    double worst = PF_BIG;
    for (int r = 0; r < c && worst > best; ++r) {
      double s = base[r];
      for (int i = 0; i < PF_M; ++i) s += lg[r * PF_M + i] * u[i];
      if (-s < worst) worst = -s;
    }
    if (worst > best) best = worst;
    if (best >= PF_BIG) break;
  }
#if PF_CLEAR
  if (k == PF_H && -top < best) best = -top;
#endif
  return best;
}

/* backup j's plan from u0: its smallest margin (early: stop at the first negative one) */
static double pf_eval(int j, const double *x, const double *o, const double *mask,
                      const double *u0, double *mg, int early) {
  double xs[PF_N], xn[PF_N], os[PF_OBS], on[PF_OBS], ub[PF_M], lo[PF_M], hi[PF_M];
  for (int i = 0; i <= PF_K; ++i) mg[i] = PF_BIG;
  pf_call(pf_xstep, x, u0, 0, xs, 0, 0);
  pf_call(pf_ostep, o, 0, 0, os, 0, 0);
  for (int k = 1; k <= PF_H; ++k) {
    pf_call(pf_laws_list[j], xs, os, mask, ub, 0, 0);
    pf_call(pf_bounds, xs, 0, 0, lo, hi, 0);
    pf_clamp(lo, hi, ub);
    double rows = pf_here(k, xs, os, mask, ub, lo, hi, mg);
    if (rows < mg[PF_K]) mg[PF_K] = rows;
    if (early) {
      for (int i = 0; i <= PF_K; ++i)
        if (mg[i] < 0.0) return mg[i];
    }
    if (k == PF_H) break;
    pf_call(pf_xstep, xs, ub, 0, xn, 0, 0);
    memcpy(xs, xn, sizeof xs);
    pf_call(pf_ostep, os, 0, 0, on, 0, 0);
    memcpy(os, on, sizeof os);
  }
  double low = mg[0];
  for (int i = 1; i <= PF_K; ++i) low = mg[i] < low ? mg[i] : low;
  return low;
}

int pf_first(const double *x, const double *o, const double *mask, const double *u1,
             double *margins) {
  for (int j = 0; j < PF_B; ++j) {
    if (pf_eval(j, x, o, mask, u1, margins, 1) >= 0.0) return j;
  }
  pf_eval(0, x, o, mask, u1, margins, 0);
  return -1;
}

int pf_second(const double *x, const double *o, const double *mask, const double *cands,
              int n_cands, double *margins) {
  double mg[PF_K + 1];
  for (int c = 0; c < n_cands; ++c) {
    if (pf_eval(c % PF_B, x, o, mask, cands + c * PF_M, mg, 1) >= 0.0) {
      memcpy(margins, mg, sizeof mg);
      return c;
    }
  }
  return -1;
}

/* each backup's first control, clipped: u is PF_B x PF_M */
void pf_laws(const double *x, const double *o, const double *mask, double *u) {
  for (int j = 0; j < PF_B; ++j) {
    pf_call(pf_laws_list[j], x, o, mask, u + j * PF_M, 0, 0);
    pf_clip(x, u + j * PF_M);
  }
}

void pf_first_batch(int n, const double *x, const double *o, const double *mask,
                    const double *u1, int *found, double *margins) {
  for (int i = 0; i < n; ++i)
    found[i] = pf_first(x + i * PF_N, o + i * PF_OBS, mask + i * PF_K, u1 + i * PF_M,
                        margins + i * (PF_K + 1));
}

void pf_laws_batch(int n, const int *which, const double *x, const double *o,
                   const double *mask, double *u) {
  for (int r = 0; r < n; ++r) {
    int i = which[r];
    pf_laws(x + i * PF_N, o + i * PF_OBS, mask + i * PF_K, u + r * PF_M * PF_B);
  }
}

void pf_second_batch(int n, const int *which, const double *x, const double *o,
                     const double *mask, const double *cands, int n_cands, int *found,
                     double *margins) {
  for (int r = 0; r < n; ++r) {
    int i = which[r];
    found[r] = pf_second(x + i * PF_N, o + i * PF_OBS, mask + i * PF_K,
                         cands + r * n_cands * PF_M, n_cands, margins + r * (PF_K + 1));
  }
}

/* The single call: k obstacles as rows (k <= PF_K; the rest of the slots empty). out:
 * [smallest margin, binding slot (-1: none), then the PF_K + 1 margins]. Returns the backup
 * whose plan from u1 holds, else -1. */
int pf_single(const double *x, const double *rows, int k, const double *u1, double *out) {
  double o[PF_OBS], mask[PF_K];
  memset(o, 0, sizeof o);
  memcpy(o, rows, (size_t)k * PF_NO * sizeof(double));
  for (int j = 0; j < PF_K; ++j) mask[j] = j < k ? 1.0 : 0.0;
  double *mg = out + 2;
  int found = pf_first(x, o, mask, u1, mg);
  double low = mg[0], bind = -1.0, least = PF_BIG;
  for (int i = 1; i <= PF_K; ++i) low = mg[i] < low ? mg[i] : low;
  for (int j = 0; j < k; ++j) {
    if (mg[j] < least) {
      least = mg[j];
      bind = j;
    }
  }
  out[0] = low;
  out[1] = bind;
  return found;
}
