/* RANSAC's per-point passes (drisf_ros/core/ransac.py) in one loop each (CPU, float32).
 *
 * Hypothesis scoring evaluates every hypothesis on a point subset, and each refinement step
 * evaluates every restart's motion on all points; in eager torch both materialise (restart x
 * hypothesis x point) residual tensors of tens of megabytes. Here each point's residual, error
 * and contributions are formed in registers. Same mathematics as ransac.py: with r = R X0c + t -
 * X1c (instance-centred coordinates), the normalised error is e = a |r|^2 + b (r . ray)^2; a
 * point is an inlier when e < 1 and costs min(e, 1) (MSAC).
 *
 * Compiled into one library with fused_energies.c by drisf_ros/core/fused.py.
 */

#include <math.h>
#include <omp.h>
#include <stdint.h>

/* e of one point for motion m = [R | t] (row-major 3 x 4) */
#define POINT_ERROR(m, x0, y0, z0, x1, y1, z1, ea, eb, rx_, ry_, rz_, e) \
    const float rx_ = (m)[0] * (x0) + (m)[1] * (y0) + (m)[2] * (z0) + (m)[3] - (x1); \
    const float ry_ = (m)[4] * (x0) + (m)[5] * (y0) + (m)[6] * (z0) + (m)[7] - (y1); \
    const float rz_ = (m)[8] * (x0) + (m)[9] * (y0) + (m)[10] * (z0) + (m)[11] - (z1); \
    const float along_##e = rx_ * ray0[i] + ry_ * ray1[i] + rz_ * ray2[i]; \
    const float e = (ea) * (rx_ * rx_ + ry_ * ry_ + rz_ * rz_) + (eb) * along_##e * along_##e

/* score[g, h] = mean over the m subset points of min(e, 1), for g < n_groups (restart x instance)
 * and h < n_hyp. hyp (G, H, 12); points (G, 7, m) rows [X0c; 1; X1c]; a, b (G, m); ray (G, 3, m). */
int drisf_ransac_score(int64_t n_groups, int64_t n_hyp, int64_t m, const float *hyp, const float *points,
                       const float *a, const float *b, const float *ray, float *score, int n_threads) {
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t g = 0; g < n_groups; ++g) {
        const float *P = points + g * 7 * m;
        const float *X0 = P, *Y0 = P + m, *Z0 = P + 2 * m, *X1 = P + 4 * m, *Y1 = P + 5 * m, *Z1 = P + 6 * m;
        const float *ga = a + g * m, *gb = b + g * m;
        const float *ray0 = ray + g * 3 * m, *ray1 = ray0 + m, *ray2 = ray0 + 2 * m;
        for (int64_t h = 0; h < n_hyp; ++h) {
            const float *mo = hyp + (g * n_hyp + h) * 12;
            float total = 0.0f;
#pragma omp simd reduction(+ : total)
            for (int64_t i = 0; i < m; ++i) {
                POINT_ERROR(mo, X0[i], Y0[i], Z0[i], X1[i], Y1[i], Z1[i], ga[i], gb[i], rx, ry, rz, e);
                total += e < 1.0f ? e : 1.0f;
            }
            score[g * n_hyp + h] = m > 0 ? total / (float)m : 1.0f;
        }
    }
    return 0;
}

/* One refinement pass: for chunk k and restart j, with motion (K, R, 12), over the chunk's C
 * points (points (K, 7, C), a, b, mask, precision (K, C), ray (K, 3, C)):
 * out (K, R, 18) = [sum mask min(e, 1), inlier count, 16 moments sum w left_i right_j] with
 * left = [X0c; 1], right = [1; X1c], w = inlier * precision (for the weighted Kabsch refit).
 * With inliers != NULL (and R = 1) also writes each point's inlier flag (K, C). */
int drisf_ransac_refine(int64_t n_chunks, int64_t n_restarts, int64_t C, const float *motion, const float *points,
                        const float *a, const float *b, const float *ray, const float *mask, const float *precision,
                        float *out, uint8_t *inliers, int n_threads) {
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t k = 0; k < n_chunks; ++k) {
        const float *P = points + k * 7 * C;
        const float *X0 = P, *Y0 = P + C, *Z0 = P + 2 * C, *X1 = P + 4 * C, *Y1 = P + 5 * C, *Z1 = P + 6 * C;
        const float *ka = a + k * C, *kb = b + k * C, *km = mask + k * C, *kp = precision + k * C;
        const float *ray0 = ray + k * 3 * C, *ray1 = ray0 + C, *ray2 = ray0 + 2 * C;
        for (int64_t j = 0; j < n_restarts; ++j) {
            const float *mo = motion + (k * n_restarts + j) * 12;
            float cost = 0, count = 0;
            float m00 = 0, m01 = 0, m02 = 0, m03 = 0, m10 = 0, m11 = 0, m12 = 0, m13 = 0;
            float m20 = 0, m21 = 0, m22 = 0, m23 = 0, m30 = 0, m31 = 0, m32 = 0, m33 = 0;
#pragma omp simd reduction(+ : cost, count, m00, m01, m02, m03, m10, m11, m12, m13, m20, m21, m22, m23, m30, m31, m32, m33)
            for (int64_t i = 0; i < C; ++i) {
                POINT_ERROR(mo, X0[i], Y0[i], Z0[i], X1[i], Y1[i], Z1[i], ka[i], kb[i], rx, ry, rz, e);
                const float in = (e < 1.0f) ? km[i] : 0.0f;
                cost += (e < 1.0f ? e : 1.0f) * km[i];
                count += in;
                const float w = in * kp[i];
                const float w0 = w * X0[i], w1 = w * Y0[i], w2 = w * Z0[i];
                m00 += w0; m01 += w0 * X1[i]; m02 += w0 * Y1[i]; m03 += w0 * Z1[i];
                m10 += w1; m11 += w1 * X1[i]; m12 += w1 * Y1[i]; m13 += w1 * Z1[i];
                m20 += w2; m21 += w2 * X1[i]; m22 += w2 * Y1[i]; m23 += w2 * Z1[i];
                m30 += w; m31 += w * X1[i]; m32 += w * Y1[i]; m33 += w * Z1[i];
                if (inliers != 0) inliers[k * C + i] = in > 0.0f;
            }
            float *o = out + (k * n_restarts + j) * 18;
            o[0] = cost; o[1] = count;
            o[2] = m00; o[3] = m01; o[4] = m02; o[5] = m03; o[6] = m10; o[7] = m11; o[8] = m12; o[9] = m13;
            o[10] = m20; o[11] = m21; o[12] = m22; o[13] = m23; o[14] = m30; o[15] = m31; o[16] = m32; o[17] = m33;
        }
    }
    return 0;
}

/* The minimal fits, in strict IEEE arithmetic (no -ffast-math, no contracted multiply-adds):
 * under -ffast-math gcc rearranges the scalar code and its lane version below differently, and
 * the scalar code is the lane version's reference (test_fused.py compares their bits). */
#pragma GCC push_options
#pragma GCC optimize("no-fast-math")
#pragma GCC optimize("fp-contract=off")
/* Symmetric 4 x 4 eigenvector of the largest eigenvalue by cyclic Jacobi rotations. */
static void largest_eigenvector4(double A[4][4], double v_out[4]) {
    double V[4][4] = {{1, 0, 0, 0}, {0, 1, 0, 0}, {0, 0, 1, 0}, {0, 0, 0, 1}};
    for (int sweep = 0; sweep < 30; ++sweep) {
        double off = 0, diag = 0;
        for (int p = 0; p < 4; ++p) {
            diag += A[p][p] * A[p][p];
            for (int q = p + 1; q < 4; ++q) off += A[p][q] * A[p][q];
        }
        if (off <= 1e-30 * diag || off == 0) break;
        for (int p = 0; p < 3; ++p) {
            for (int q = p + 1; q < 4; ++q) {
                if (A[p][q] == 0) continue;
                const double theta = (A[q][q] - A[p][p]) / (2 * A[p][q]);
                const double t = (theta >= 0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1));
                const double c = 1 / sqrt(t * t + 1), s = t * c;
                for (int k = 0; k < 4; ++k) { /* A <- A J */
                    const double akp = A[k][p], akq = A[k][q];
                    A[k][p] = c * akp - s * akq;
                    A[k][q] = s * akp + c * akq;
                }
                for (int k = 0; k < 4; ++k) { /* A <- J^T A */
                    const double apk = A[p][k], aqk = A[q][k];
                    A[p][k] = c * apk - s * aqk;
                    A[q][k] = s * apk + c * aqk;
                }
                for (int k = 0; k < 4; ++k) { /* V <- V J */
                    const double vkp = V[k][p], vkq = V[k][q];
                    V[k][p] = c * vkp - s * vkq;
                    V[k][q] = s * vkp + c * vkq;
                }
            }
        }
    }
    int best = 0;
    for (int p = 1; p < 4; ++p)
        if (A[p][p] > A[best][best]) best = p;
    for (int k = 0; k < 4; ++k) v_out[k] = V[k][best];
}

/* Least-squares rigid fits dst ~ R src + t of n point triples (float64): Horn's closed form
 * (the rotation is the unit quaternion maximising q^T N q, N built from the cross-covariance),
 * which is the proper rotation Kabsch's SVD with its reflection fix gives, without a LAPACK call
 * per triple. src, dst (n, 3, 3) point-major; R (n, 9) row-major; t (n, 3). One fit at a time:
 * the reference for drisf_rigid_fit3_lanes, which fused.rigid_fit3 calls. */
int drisf_rigid_fit3(int64_t n, const double *src, const double *dst, double *R, double *t, int n_threads) {
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t i = 0; i < n; ++i) {
        const double *s = src + 9 * i, *d = dst + 9 * i;
        double cs[3], cd[3], S[3][3] = {{0}};
        for (int a = 0; a < 3; ++a) {
            cs[a] = (s[a] + s[3 + a] + s[6 + a]) / 3;
            cd[a] = (d[a] + d[3 + a] + d[6 + a]) / 3;
        }
        for (int p = 0; p < 3; ++p)
            for (int a = 0; a < 3; ++a)
                for (int b = 0; b < 3; ++b) S[a][b] += (s[3 * p + a] - cs[a]) * (d[3 * p + b] - cd[b]);
        const double sxx = S[0][0], sxy = S[0][1], sxz = S[0][2], syx = S[1][0], syy = S[1][1], syz = S[1][2],
                     szx = S[2][0], szy = S[2][1], szz = S[2][2];
        double N[4][4] = {
            {sxx + syy + szz, syz - szy, szx - sxz, sxy - syx},
            {syz - szy, sxx - syy - szz, sxy + syx, szx + sxz},
            {szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy},
            {sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz},
        };
        double q[4];
        largest_eigenvector4(N, q);
        const double w = q[0], x = q[1], y = q[2], z = q[3];
        double *r = R + 9 * i;
        r[0] = w * w + x * x - y * y - z * z; r[1] = 2 * (x * y - w * z); r[2] = 2 * (x * z + w * y);
        r[3] = 2 * (x * y + w * z); r[4] = w * w - x * x + y * y - z * z; r[5] = 2 * (y * z - w * x);
        r[6] = 2 * (x * z - w * y); r[7] = 2 * (y * z + w * x); r[8] = w * w - x * x - y * y + z * z;
        for (int a = 0; a < 3; ++a) t[3 * i + a] = cd[a] - (r[3 * a] * cs[0] + r[3 * a + 1] * cs[1] + r[3 * a + 2] * cs[2]);
    }
    return 0;
}

/* drisf_rigid_fit3 on FIT_LANES fits at once: every statement of the scalar code above, in the
 * same order, on one lane per fit (gcc vectorises each lane loop). The Jacobi sweeps run until
 * every lane has converged; a lane that has (or whose pivot is 0, where the scalar code skips
 * the rotation) keeps its values, so each lane's arithmetic is the scalar code's exactly. */
#define FIT_LANES 8

static void largest_eigenvector4_lanes(double A[4][4][FIT_LANES], double v_out[4][FIT_LANES]) {
    double V[4][4][FIT_LANES];
    int64_t active[FIT_LANES];
    for (int p = 0; p < 4; ++p)
        for (int q = 0; q < 4; ++q)
            for (int l = 0; l < FIT_LANES; ++l) V[p][q][l] = p == q ? 1.0 : 0.0;
    for (int l = 0; l < FIT_LANES; ++l) active[l] = 1;
    for (int sweep = 0; sweep < 30; ++sweep) {
        int64_t any = 0;
#pragma omp simd reduction(| : any)
        for (int l = 0; l < FIT_LANES; ++l) {
            double off = 0, diag = 0;
            for (int p = 0; p < 4; ++p) {
                diag += A[p][p][l] * A[p][p][l];
                for (int q = p + 1; q < 4; ++q) off += A[p][q][l] * A[p][q][l];
            }
            active[l] = active[l] && !(off <= 1e-30 * diag || off == 0);
            any |= active[l];
        }
        if (!any) break;
        for (int p = 0; p < 3; ++p) {
            for (int q = p + 1; q < 4; ++q) {
#pragma omp simd
                for (int l = 0; l < FIT_LANES; ++l) {
                    const int rotate = active[l] && A[p][q][l] != 0;
                    const double theta = (A[q][q][l] - A[p][p][l]) / (2 * A[p][q][l]);
                    const double t = (theta >= 0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1));
                    const double c = 1 / sqrt(t * t + 1), s = t * c;
                    for (int k = 0; k < 4; ++k) { /* A <- A J */
                        const double akp = A[k][p][l], akq = A[k][q][l];
                        const double np = c * akp - s * akq, nq = s * akp + c * akq;
                        A[k][p][l] = rotate ? np : akp;
                        A[k][q][l] = rotate ? nq : akq;
                    }
                    for (int k = 0; k < 4; ++k) { /* A <- J^T A */
                        const double apk = A[p][k][l], aqk = A[q][k][l];
                        const double np = c * apk - s * aqk, nq = s * apk + c * aqk;
                        A[p][k][l] = rotate ? np : apk;
                        A[q][k][l] = rotate ? nq : aqk;
                    }
                    for (int k = 0; k < 4; ++k) { /* V <- V J */
                        const double vkp = V[k][p][l], vkq = V[k][q][l];
                        const double np = c * vkp - s * vkq, nq = s * vkp + c * vkq;
                        V[k][p][l] = rotate ? np : vkp;
                        V[k][q][l] = rotate ? nq : vkq;
                    }
                }
            }
        }
    }
    for (int l = 0; l < FIT_LANES; ++l) {
        int best = 0;
        for (int p = 1; p < 4; ++p)
            if (A[p][p][l] > A[best][best][l]) best = p;
        for (int k = 0; k < 4; ++k) v_out[k][l] = V[k][best][l];
    }
}

/* Horn's rotation (drisf_rigid_fit3's) of FIT_LANES cross-covariances S[a][b] = sum (s_a - cs_a)
 * (d_b - cd_b) -> R (FIT_LANES, 9) row-major. */
static void horn_rotation_lanes(double S[3][3][FIT_LANES], double *R) {
    double N[4][4][FIT_LANES], q[4][FIT_LANES];
#pragma omp simd
    for (int l = 0; l < FIT_LANES; ++l) {
        const double sxx = S[0][0][l], sxy = S[0][1][l], sxz = S[0][2][l], syx = S[1][0][l], syy = S[1][1][l],
                     syz = S[1][2][l], szx = S[2][0][l], szy = S[2][1][l], szz = S[2][2][l];
        N[0][0][l] = sxx + syy + szz; N[0][1][l] = syz - szy; N[0][2][l] = szx - sxz; N[0][3][l] = sxy - syx;
        N[1][0][l] = syz - szy; N[1][1][l] = sxx - syy - szz; N[1][2][l] = sxy + syx; N[1][3][l] = szx + sxz;
        N[2][0][l] = szx - sxz; N[2][1][l] = sxy + syx; N[2][2][l] = -sxx + syy - szz; N[2][3][l] = syz + szy;
        N[3][0][l] = sxy - syx; N[3][1][l] = szx + sxz; N[3][2][l] = syz + szy; N[3][3][l] = -sxx - syy + szz;
    }
    largest_eigenvector4_lanes(N, q);
#pragma omp simd
    for (int l = 0; l < FIT_LANES; ++l) {
        const double w = q[0][l], x = q[1][l], y = q[2][l], z = q[3][l];
        double *r = R + 9 * l;
        r[0] = w * w + x * x - y * y - z * z; r[1] = 2 * (x * y - w * z); r[2] = 2 * (x * z + w * y);
        r[3] = 2 * (x * y + w * z); r[4] = w * w - x * x + y * y - z * z; r[5] = 2 * (y * z - w * x);
        r[6] = 2 * (x * z - w * y); r[7] = 2 * (y * z + w * x); r[8] = w * w - x * x - y * y + z * z;
    }
}

/* FIT_LANES fits: src, dst (FIT_LANES, 3, 3) point-major, R (FIT_LANES, 9), t (FIT_LANES, 3). */
static void rigid_fit3_lanes(const double *src, const double *dst, double *R, double *t) {
    double cs[3][FIT_LANES], cd[3][FIT_LANES], S[3][3][FIT_LANES];
#pragma omp simd
    for (int l = 0; l < FIT_LANES; ++l) {
        const double *s = src + 9 * l, *d = dst + 9 * l;
        for (int a = 0; a < 3; ++a) {
            cs[a][l] = (s[a] + s[3 + a] + s[6 + a]) / 3;
            cd[a][l] = (d[a] + d[3 + a] + d[6 + a]) / 3;
        }
        for (int a = 0; a < 3; ++a)
            for (int b = 0; b < 3; ++b) S[a][b][l] = 0;
        for (int p = 0; p < 3; ++p)
            for (int a = 0; a < 3; ++a)
                for (int b = 0; b < 3; ++b) S[a][b][l] += (s[3 * p + a] - cs[a][l]) * (d[3 * p + b] - cd[b][l]);
    }
    horn_rotation_lanes(S, R);
#pragma omp simd
    for (int l = 0; l < FIT_LANES; ++l) {
        const double *r = R + 9 * l;
        for (int a = 0; a < 3; ++a)
            t[3 * l + a] = cd[a][l] - (r[3 * a] * cs[0][l] + r[3 * a + 1] * cs[1][l] + r[3 * a + 2] * cs[2][l]);
    }
}

/* drisf_rigid_fit3's fits, FIT_LANES at a time (~4x faster on one core); the last few through a
 * padded block. */
int drisf_rigid_fit3_lanes(int64_t n, const double *src, const double *dst, double *R, double *t, int n_threads) {
    const int64_t blocks = (n + FIT_LANES - 1) / FIT_LANES;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t b = 0; b < blocks; ++b) {
        const int64_t first = b * FIT_LANES, here = n - first < FIT_LANES ? n - first : FIT_LANES;
        if (here == FIT_LANES) {
            rigid_fit3_lanes(src + 9 * first, dst + 9 * first, R + 9 * first, t + 3 * first);
            continue;
        }
        double s[9 * FIT_LANES], d[9 * FIT_LANES], r[9 * FIT_LANES], tt[3 * FIT_LANES];
        for (int64_t l = 0; l < FIT_LANES; ++l)
            for (int k = 0; k < 9; ++k) {
                const int64_t from = first + (l < here ? l : here - 1);
                s[9 * l + k] = src[9 * from + k];
                d[9 * l + k] = dst[9 * from + k];
            }
        rigid_fit3_lanes(s, d, r, tt);
        for (int64_t l = 0; l < here; ++l) {
            for (int k = 0; k < 9; ++k) R[9 * (first + l) + k] = r[9 * l + k];
            for (int k = 0; k < 3; ++k) t[3 * (first + l) + k] = tt[3 * l + k];
        }
    }
    return 0;
}

/* The rotations of n cross-covariances cov (n, 3, 3) (ransac's weighted refits) -> R (n, 9), by
 * Horn's closed form on FIT_LANES at a time; the last few through a padded block. */
int drisf_rotation_from_covariance(int64_t n, const double *cov, double *R, int n_threads) {
    const int64_t blocks = (n + FIT_LANES - 1) / FIT_LANES;
#pragma omp parallel for num_threads(n_threads) schedule(static)
    for (int64_t b = 0; b < blocks; ++b) {
        const int64_t first = b * FIT_LANES, here = n - first < FIT_LANES ? n - first : FIT_LANES;
        double S[3][3][FIT_LANES], r[9 * FIT_LANES];
        for (int64_t l = 0; l < FIT_LANES; ++l) {
            const double *c = cov + 9 * (first + (l < here ? l : here - 1));
            for (int a = 0; a < 3; ++a)
                for (int k = 0; k < 3; ++k) S[a][k][l] = c[3 * a + k];
        }
        horn_rotation_lanes(S, r);
        for (int64_t l = 0; l < here; ++l)
            for (int k = 0; k < 9; ++k) R[9 * (first + l) + k] = r[9 * l + k];
    }
    return 0;
}
#pragma GCC pop_options
