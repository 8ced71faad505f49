/* The per-instance control of the Gauss-Newton loop (gauss_newton._solve_stage) for the
 * compiled kernel: the damped step, the SQUAREM jump and the candidate motion (propose), then
 * acceptance, the extrapolation history, the damping and the stopping tests (update).
 *
 * Eager torch spends ~1 ms of small-tensor ops per step on this (B <= a few dozen instances);
 * here it is a few microseconds. Same mathematics as gauss_newton.py, geometry.se3_exp and
 * _squarem_jump; the 6 x 6 Cholesky and the exponential run in double. State arrays are in the
 * solver's precision (float32, or float64 with -DDRISF_DOUBLE), flags one byte each.
 *
 * Compiled into one library with fused_energies.c by drisf_ros/core/fused.py (-ffast-math: the
 * finiteness tests read the exponent bits, which that flag cannot assume away).
 */

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#ifdef DRISF_DOUBLE
typedef double real;
typedef uint64_t real_bits;
#define REAL_TINY DBL_MIN
#define EXPONENT_SHIFT 52
#define EXPONENT_MASK 0x7ffu
#else
typedef float real;
typedef uint32_t real_bits;
#define REAL_TINY FLT_MIN
#define EXPONENT_SHIFT 23
#define EXPONENT_MASK 0xffu
#endif

/* Not an infinity or NaN: the exponent bits are not all set. */
static int finite_real(real x) {
    real_bits bits;
    memcpy(&bits, &x, sizeof bits);
    return ((bits >> EXPONENT_SHIFT) & EXPONENT_MASK) != EXPONENT_MASK;
}

/* geometry.SMALL_ANGLE: below it the exponential's coefficients come from their series. */
#define SMALL_ANGLE 1e-4

typedef struct {
    int64_t n;
    double epsilon, max_extrapolation, damping0, rejected_damping, max_damping, plateau;
    int64_t extrapolate, fixed_iterations;
    real *motion;     /* (n, 4, 4) current motions */
    real *energy;     /* (n,) */
    real *hess;       /* (n, 6, 6) */
    real *grad;       /* (n, 6) */
    real *damping;    /* (n,) */
    real *older;      /* (n, 6) the last two accepted plain steps */
    real *newer;      /* (n, 6) */
    int64_t *in_a_row;
    int64_t *iterations;
    uint8_t *running;
    uint8_t *solve_failed;
    real *candidate;  /* (n, 4, 4) this step's candidates (out of propose) */
    real *delta;      /* (n, 6) this step's tangent steps (out of propose) */
    uint8_t *good;    /* Cholesky succeeded (out of propose) */
    uint8_t *jump;    /* the step is a SQUAREM jump (out of propose) */
    uint8_t *accept;  /* out of update */
} GNState;

/* In-place Cholesky of a 6 x 6 symmetric positive definite matrix (lower triangle); 0 where it
 * is not (a pivot <= 0 or not finite). */
static int cholesky6(double a[36]) {
    for (int j = 0; j < 6; ++j) {
        double d = a[j * 6 + j];
        for (int k = 0; k < j; ++k) d -= a[j * 6 + k] * a[j * 6 + k];
        if (!(d > 0.0) || !finite_real((real)d)) return 0;
        d = sqrt(d);
        a[j * 6 + j] = d;
        for (int i = j + 1; i < 6; ++i) {
            double s = a[i * 6 + j];
            for (int k = 0; k < j; ++k) s -= a[i * 6 + k] * a[j * 6 + k];
            a[i * 6 + j] = s / d;
        }
    }
    return 1;
}

/* x = -(L L^T)^-1 g */
static void cholesky_solve6(const double l[36], const double g[6], double x[6]) {
    double y[6];
    for (int i = 0; i < 6; ++i) {
        double s = g[i];
        for (int k = 0; k < i; ++k) s -= l[i * 6 + k] * y[k];
        y[i] = s / l[i * 6 + i];
    }
    for (int i = 5; i >= 0; --i) {
        double s = y[i];
        for (int k = i + 1; k < 6; ++k) s -= l[k * 6 + i] * x[k];
        x[i] = s / l[i * 6 + i];
    }
    for (int i = 0; i < 6; ++i) x[i] = -x[i];
}

/* (4 x 4) exp(xi) for xi = [tau, phi] (geometry.se3_exp) */
static void se3_exp(const double xi[6], double out[16]) {
    const double px = xi[3], py = xi[4], pz = xi[5];
    const double t2 = px * px + py * py + pz * pz;
    double a, b, c;
    if (t2 < SMALL_ANGLE * SMALL_ANGLE) {
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0;
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0;
        c = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0;
    } else {
        const double t = sqrt(t2), s = sin(t);
        a = s / t;
        b = (1.0 - cos(t)) / t2;
        c = (t - s) / (t2 * t);
    }
    const double k[9] = {0.0, -pz, py, pz, 0.0, -px, -py, px, 0.0};
    double k2[9];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) k2[i * 3 + j] = k[i * 3] * k[j] + k[i * 3 + 1] * k[3 + j] + k[i * 3 + 2] * k[6 + j];
    double v[9];
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
            const double eye = i == j ? 1.0 : 0.0;
            out[i * 4 + j] = eye + a * k[i * 3 + j] + b * k2[i * 3 + j];
            v[i * 3 + j] = eye + b * k[i * 3 + j] + c * k2[i * 3 + j];
        }
    for (int i = 0; i < 3; ++i) out[i * 4 + 3] = v[i * 3] * xi[0] + v[i * 3 + 1] * xi[1] + v[i * 3 + 2] * xi[2];
    out[12] = out[13] = out[14] = 0.0;
    out[15] = 1.0;
}

/* The step of every instance: damped Gauss-Newton (Levenberg-Marquardt on the diagonal), or the
 * SQUAREM jump where the last two plain steps were accepted in a row and the jump is worth it;
 * zero for instances not running or whose system is not positive definite. */
void drisf_gn_propose(GNState *s) {
    for (int64_t b = 0; b < s->n; ++b) {
        const real *h = s->hess + b * 36, *g = s->grad + b * 6;
        double a[36], gd[6], step[6] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0};
        const double lam = (double)s->damping[b];
        for (int i = 0; i < 36; ++i) a[i] = (double)h[i];
        for (int i = 0; i < 6; ++i) {
            a[i * 6 + i] += lam * (double)h[i * 6 + i] + s->epsilon;
            gd[i] = (double)g[i];
        }
        const int good = cholesky6(a);
        const int running = s->running[b] != 0;
        if (good && running) cholesky_solve6(a, gd, step);
        int jump = 0;
        if (s->extrapolate) {
            const real *r = s->older + b * 6, *w = s->newer + b * 6;
            double vv = 0.0, rr = 0.0, ww = 0.0, rw = 0.0;
            for (int i = 0; i < 6; ++i) {
                const double vi = (double)w[i] - (double)r[i];
                vv += vi * vi;
                rr += (double)r[i] * r[i];
                ww += (double)w[i] * w[i];
                rw += (double)r[i] * w[i];
            }
            const double n_old = sqrt(rr + REAL_TINY), n_new = sqrt(ww + REAL_TINY), n_v = sqrt(vv + REAL_TINY);
            const double ratio = n_old / n_v;
            const double al = -fmin(fmax(ratio, 1.0), s->max_extrapolation);
            const int worth = ratio > 2.0 && n_new < n_old && rw > 0.9 * n_old * n_new;
            jump = running && good && s->in_a_row[b] >= 2 && worth;
            if (jump)
                for (int i = 0; i < 6; ++i)
                    step[i] = (-2.0 * al - 2.0) * (double)r[i] + (al * al - 1.0) * ((double)w[i] - (double)r[i]);
        }
        if (running && !good) s->solve_failed[b] = 1;
        s->good[b] = (uint8_t)good;
        s->jump[b] = (uint8_t)jump;
        double e[16];
        se3_exp(step, e);
        const real *m = s->motion + b * 16;
        real *out = s->candidate + b * 16;
        for (int i = 0; i < 4; ++i)
            for (int j = 0; j < 4; ++j)
                out[i * 4 + j] = (real)(e[i * 4] * m[j] + e[i * 4 + 1] * m[4 + j] + e[i * 4 + 2] * m[8 + j] + e[i * 4 + 3] * m[12 + j]);
        for (int i = 0; i < 6; ++i) s->delta[b * 6 + i] = (real)step[i];
    }
}

/* Accept the candidates that lower the energy (any finite one with fixed_iterations), keep the
 * extrapolation history and the damping, and stop the instances that reached a plateau or whose
 * damping ran out. e_new (n,), h_new (n, 6, 6), g_new (n, 6): the sums at the candidates. */
void drisf_gn_update(GNState *s, const real *e_new, const real *h_new, const real *g_new) {
    for (int64_t b = 0; b < s->n; ++b) {
        const int running = s->running[b] != 0, good = s->good[b] != 0, jump = s->jump[b] != 0;
        int finite = finite_real(e_new[b]);
        for (int i = 0; i < 16 && finite; ++i) finite = finite_real(s->candidate[b * 16 + i]);
        const real energy = s->energy[b];
        int accept = running && good && finite && e_new[b] <= energy;
        if (s->fixed_iterations) accept = accept || (running && good && finite);
        const real rel = (energy - e_new[b]) / fmax(fabs((double)energy), 1e-30);
        s->iterations[b] += running;
        if (accept) {
            memcpy(s->motion + b * 16, s->candidate + b * 16, 16 * sizeof(real));
            s->energy[b] = e_new[b];
            memcpy(s->hess + b * 36, h_new + b * 36, 36 * sizeof(real));
            memcpy(s->grad + b * 6, g_new + b * 6, 6 * sizeof(real));
        }
        if (s->extrapolate) {
            if (accept && !jump) {
                memcpy(s->older + b * 6, s->newer + b * 6, 6 * sizeof(real));
                memcpy(s->newer + b * 6, s->delta + b * 6, 6 * sizeof(real));
                s->in_a_row[b] += 1;
            } else {
                s->in_a_row[b] = 0;
            }
        }
        /* A rejected jump leaves the damping alone: the next step is the plain one. */
        const real damping = s->damping[b];
        if (!jump) {
            if (accept) {
                const real shrunk = damping / (real)10;
                s->damping[b] = shrunk < (real)s->rejected_damping ? (real)s->damping0 : shrunk;
            } else {
                const real grown = damping * (real)10;
                s->damping[b] = grown > (real)s->rejected_damping ? grown : (real)s->rejected_damping;
            }
        }
        if (!s->fixed_iterations) {
            const int plateau = accept && !jump && rel < (real)s->plateau;
            const int stuck = !accept && s->damping[b] > (real)s->max_damping;
            s->running[b] = (uint8_t)(running && good && !plateau && !stuck);
        }
        s->accept[b] = (uint8_t)accept;
    }
}
