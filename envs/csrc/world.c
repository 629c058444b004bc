/* The clustered dynamic world in C: the same arithmetic as envs/core.py, in the same
 * order, so both give identical numbers. Constants come as #defines from envs/native.py.
 * The arrays are advanced in place. */
#include <math.h>
#include <stdint.h>
#include <string.h>

/* The arrays of one world, in NativeWorld's order. Built on the stack from the caller's
 * context at every call and passed down, so nothing here is static and mutable: two
 * worlds (or two threads) never share state through this library. */
typedef struct {
  double *robot, *a, *b, *c, *t0, *pos, *vel, *two_a, *u;
  int64_t* t;
  uint64_t *key, *spawns;
  double *obs, *reward, *min_d, *sensed;
  unsigned char *collision, *success, *mask;
  int64_t* num;
} W;

static W w_bind(void** ctx) {
  W w;
  w.robot = ctx[0]; w.t = ctx[1]; w.a = ctx[2]; w.b = ctx[3]; w.c = ctx[4]; w.t0 = ctx[5];
  w.key = ctx[6]; w.spawns = ctx[7]; w.pos = ctx[8]; w.vel = ctx[9]; w.two_a = ctx[10];
  w.u = ctx[11]; w.obs = ctx[12]; w.reward = ctx[13]; w.collision = ctx[14];
  w.success = ctx[15]; w.min_d = ctx[16]; w.sensed = ctx[17]; w.mask = ctx[18]; w.num = ctx[19];
  return w;
}

/* What this library was built for; envs/native.py refuses a library that reports otherwise. */
const char* w_fingerprint(void) { return W_FINGERPRINT; }

static uint64_t mix(uint64_t z) {
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
  return z ^ (z >> 31);
}

static double pymod(double a, double b) { /* NumPy's (and Python's) float a % b */
  double m = fmod(a, b);
  if (m != 0.0) {
    if ((b < 0) != (m < 0)) m += b;
  } else {
    m = copysign(0.0, b);
  }
  return m;
}

static double wrap_dx(double dx) { return pymod(dx + 0.5 * W_WIDTH, W_WIDTH) - 0.5 * W_WIDTH; }

static void spawn(const W* w, int e, int j, double t0, double cx, double cy, double clearance) {
  const uint64_t M1 = 0x9E3779B97F4A7C15ULL;
  double u[8 + 2 * W_TRIES];
  int64_t ij = (int64_t)e * W_NOBS + j;
  uint64_t base = mix(w->key[e] * M1 + mix((uint64_t)j * M1 + w->spawns[ij]));
  for (int d = 0; d < 8 + 2 * W_TRIES; ++d)
    u[d] = (double)(mix(base + (uint64_t)(d + 1) * M1) >> 11) * (1.0 / 9007199254740992.0);
  w->spawns[ij] += 1;
  double a[2], b[2];
  for (int i = 0; i < 2; ++i) {
    b[i] = (u[2 + i] < 0.5 ? -1.0 : 1.0) * (W_B0 + (W_B1 - W_B0) * u[i]);
    a[i] = (u[6 + i] < 0.5 ? -1.0 : 1.0) * (W_A0 + (W_A1 - W_A0) * u[4 + i]);
  }
  int pick = -1, far = 0;
  double best = -1.0, px = 0, py = 0;
  for (int k = 0; k < W_TRIES; ++k) {
    double x = W_FX0 + (W_FX1 - W_FX0) * u[8 + 2 * k];
    double y = W_FY0 + (W_FY1 - W_FY0) * u[9 + 2 * k];
    double wx = wrap_dx(x - cx), wy = y - cy;
    double d = sqrt(wx * wx + wy * wy);
    if (d >= clearance) { pick = k; px = x; py = y; break; }
    if (d > best) { best = d; far = k; }
  }
  if (pick < 0) {
    px = W_FX0 + (W_FX1 - W_FX0) * u[8 + 2 * far];
    py = W_FY0 + (W_FY1 - W_FY0) * u[9 + 2 * far];
  }
  double* pa = w->a + 2 * ij;
  double* pb = w->b + 2 * ij;
  double* pc = w->c + 2 * ij;
  pa[0] = a[0]; pa[1] = a[1]; pb[0] = b[0]; pb[1] = b[1]; pc[0] = px; pc[1] = py;
  w->t0[ij] = t0;
  double s = (double)w->t[e] - t0;
  for (int i = 0; i < 2; ++i) {
    w->pos[2 * ij + i] = (a[i] * s + b[i]) * s + pc[i];
    w->vel[2 * ij + i] = 2.0 * a[i] * s + b[i];
    w->two_a[2 * ij + i] = 2.0 * a[i];
  }
}

static void outcome_one(const W* w, int e) {
  double* rob = w->robot + 4 * e;
  double dist[W_NOBS], rx[W_NOBS], ry[W_NOBS];
  int nearest = 0, count = 0;
  const double* p = w->pos + 2 * (int64_t)e * W_NOBS;
  for (int j = 0; j < W_NOBS; ++j) {
    double dx = rob[0] - p[2 * j];
    if (dx < -0.5 * W_WIDTH || dx >= 0.5 * W_WIDTH) dx = wrap_dx(dx);
    rx[j] = dx;
    ry[j] = rob[1] - p[2 * j + 1];
  }
  for (int j = 0; j < W_NOBS; ++j) dist[j] = sqrt(rx[j] * rx[j] + ry[j] * ry[j]);
  for (int j = 0; j < W_NOBS; ++j) {
    if (dist[j] < dist[nearest]) nearest = j;
    count += dist[j] < W_SENSE;
  }
  double* ob = w->obs + 6 * e;
  memcpy(ob, rob, 4 * sizeof(double));
  ob[4] = rx[nearest]; ob[5] = ry[nearest];
  double md = dist[nearest];
  w->min_d[e] = md;
  int coll = md < W_COLL;
  int succ = rob[1] >= W_GY0 && rob[1] <= W_GY1 && !coll;
  w->collision[e] = coll; w->success[e] = succ;
  w->reward[e] = coll ? W_RCOLL : (succ ? W_RGOAL : 0.0);
  w->num[e] = count;
  /* the cap nearest in range, by distance, ties by index (a stable sort) */
  int idx[W_CAP], k = 0;
  for (int j = 0; j < W_NOBS; ++j) {
    if (!(dist[j] < W_SENSE)) continue;
    int p = k < W_CAP ? k++ : W_CAP;
    while (p > 0 && dist[idx[p - 1]] > dist[j]) {
      if (p < W_CAP) idx[p] = idx[p - 1];
      --p;
    }
    if (p < W_CAP) idx[p] = j;
  }
  for (int q = 0; q < W_CAP; ++q) {
    double* sv = w->sensed + ((int64_t)e * W_CAP + q) * 4;
    w->mask[(int64_t)e * W_CAP + q] = q < k;
    if (q < k) {
      int64_t ij = (int64_t)e * W_NOBS + idx[q];
      sv[0] = rob[0] - rx[idx[q]]; sv[1] = rob[1] - ry[idx[q]];
      sv[2] = w->vel[2 * ij]; sv[3] = w->vel[2 * ij + 1];
    } else {
      sv[0] = sv[1] = sv[2] = sv[3] = 0.0;
    }
  }
}

void w_outcome(void** ctx, int count, const int64_t* envs) {
  W ws = w_bind(ctx);
  const W* w = &ws;
  for (int i = 0; i < count; ++i) outcome_one(w, (int)envs[i]);
}

/* New episodes in the given environments (their keys already set): every obstacle is
 * spawned as if it had been moving W_AGE steps, then those outside the field respawn. */
void w_reset(void** ctx, int count, const int64_t* envs) {
  W ws = w_bind(ctx);
  const W* w = &ws;
  for (int i = 0; i < count; ++i) {
    int e = (int)envs[i];
    double* rob = w->robot + 4 * e;
    w->t[e] = 0;
    rob[0] = W_SX; rob[1] = W_SY; rob[2] = 0.0; rob[3] = 0.0;
    for (int j = 0; j < W_NOBS; ++j) w->spawns[(int64_t)e * W_NOBS + j] = 0;
    for (int j = 0; j < W_NOBS; ++j) spawn(w, e, j, -(double)W_AGE, W_SX, W_SY, W_CLEAR0);
    const double* p = w->pos + 2 * (int64_t)e * W_NOBS;
    for (int j = 0; j < W_NOBS; ++j)
      if (p[2 * j] < W_FX0 || p[2 * j] > W_FX1 || p[2 * j + 1] < W_FY0 || p[2 * j + 1] > W_FY1)
        spawn(w, e, j, 0.0, rob[0], rob[1], W_CLEAR);
    outcome_one(w, e);
  }
}

void w_step(void** ctx, int n) {
  W ws = w_bind(ctx);
  const W* w = &ws;
  for (int e = 0; e < n; ++e) {
    double* rob = w->robot + 4 * e;
    for (int i = 0; i < 2; ++i) {
      double v = rob[2 + i] + fmax(fmin(w->u[2 * e + i], W_UMAX), -W_UMAX);
      v = fmin(v, W_VMAX);
      rob[2 + i] = fmax(v, -W_VMAX);
      rob[i] += rob[2 + i];
    }
    if (rob[0] < W_X0 || rob[0] >= W_X1) rob[0] = pymod(rob[0] - W_X0, W_WIDTH) + W_X0;
    rob[1] = fmax(rob[1], W_YMIN);
    w->t[e] += 1;
    double* restrict p = w->pos + 2 * (int64_t)e * W_NOBS;
    double* restrict v = w->vel + 2 * (int64_t)e * W_NOBS;
    const double* restrict a = w->a + 2 * (int64_t)e * W_NOBS;
    const double* restrict a2 = w->two_a + 2 * (int64_t)e * W_NOBS;
    for (int i = 0; i < 2 * W_NOBS; ++i) {
      p[i] += v[i];
      p[i] += a[i];
      v[i] += a2[i];
    }
    for (int j = 0; j < W_NOBS; ++j)
      if (p[2 * j] < W_FX0 || p[2 * j] > W_FX1 || p[2 * j + 1] < W_FY0 || p[2 * j + 1] > W_FY1)
        spawn(w, e, j, (double)w->t[e], rob[0], rob[1], W_CLEAR);
    outcome_one(w, e);
  }
}
