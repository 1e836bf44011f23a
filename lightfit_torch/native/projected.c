/* The variable-projection Levenberg-Marquardt of lightfit_torch/projected.py, fused.
 *
 * The same solver, problem by problem: at every trial point the ambient and radiances come
 * from the (1 + N)-unknown non-negative least-squares solve (unconstrained, then one active-set
 * exchange per channel), and Levenberg-Marquardt moves the 2N tangent angles with Kaufman's
 * Gauss-Newton matrix. The decision rule (accept, damping, stopping) is projected.decide's.
 * projected.py is the reference: tests/test_native.py checks this file against it.
 *
 * Why a second copy: the torch solver runs ~1500 small tensor operations per iteration, each a
 * pass over memory. Here every product an evaluation needs is an entry of one Gram matrix,
 * X X^T with the rows X = [C; G1; G2; L_R; L_G; L_B; 1] (3N + 4 of them, P long): one
 * register-tiled pass over a working set that stays in cache. The cost and the gradient come
 * from the same entries (||Phi x - L||^2 = x^T Phi^T Phi x - 2 x^T Phi^T L + L^T L), which
 * double precision affords: everything here is double.
 *
 * Layout: normals (P, 3), targets (T, P, 3), directions (count, N, 3), linear (count, 1 + N, 3)
 * (ambient row first), all row-major and contiguous. Angle unknowns are ordered as in
 * projected.evaluate: along t1 of every light, then along t2.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define DAMPING_DOWN 0.2
#define DAMPING_UP 5.0
#define DAMPING_MIN 1e-9
#define DAMPING_MAX 1e10
#define DAMPING_CONVERGED 1e-2

/* Vectors of the widest SIMD the compiler targets (GCC / Clang vector extensions). */
#if defined(__AVX512F__)
#define LANES 8
#else
#define LANES 4
#endif
typedef double vec __attribute__((vector_size(LANES * sizeof(double))));
typedef int64_t mask __attribute__((vector_size(LANES * sizeof(double))));
#define TILE 4 /* rows per register tile of the Gram product (gram_of_rows is written for 4) */

typedef struct {
    int n_lights, n_points, m, n;
    int padded, rows, stride;        /* P rounded up to LANES; rows of X (a multiple of TILE) */
    const double *nx, *ny, *nz;      /* (padded,) normals by component, zero past P */
    double *x;                       /* (rows, stride): C, G1, G2, L_R, L_G, L_B, 1, zeros */
    double *xx;                      /* (rows, rows) = X X^T */
    double ka, goal;
    int hold_ambient;
    double *t1, *t2;                 /* (N, 3) */
    double *gram, *inv0, *work, *rhs, *first; /* (m, m), (m, m), (m, m), (m, 3), (m, 3) */
    double *kla, *solved;            /* (m, n) */
} Problem;

typedef struct {
    double *directions;              /* (N, 3) */
    double *linear;                  /* (m, 3) */
    double *hessian;                 /* (n, n) */
    double *gradient;                /* (n,) */
    double cost;
} Point;

static inline vec load(const double *p) {
    vec v;
    memcpy(&v, p, sizeof(vec));
    return v;
}

static inline double lanes_sum(vec v) {
    double total = 0.0;
    for (int l = 0; l < LANES; l++) total += v[l];
    return total;
}

/* xx = X X^T (rows x rows, symmetric) by 4 x 4 register tiles over the upper triangle: each
 * step loads eight vectors for sixteen multiply-adds. */
static void gram_of_rows(const double *x, int rows, int stride, int vectors, double *xx) {
    for (int ib = 0; ib < rows; ib += TILE)
        for (int jb = ib; jb < rows; jb += TILE) {
            const double *a0 = x + (size_t)ib * stride, *a1 = a0 + stride, *a2 = a1 + stride,
                         *a3 = a2 + stride;
            const double *b0 = x + (size_t)jb * stride, *b1 = b0 + stride, *b2 = b1 + stride,
                         *b3 = b2 + stride;
            vec zero = {0};
            vec c00 = zero, c01 = zero, c02 = zero, c03 = zero, c10 = zero, c11 = zero,
                c12 = zero, c13 = zero, c20 = zero, c21 = zero, c22 = zero, c23 = zero,
                c30 = zero, c31 = zero, c32 = zero, c33 = zero;
            for (int v = 0; v < vectors * LANES; v += LANES) {
                vec u0 = load(a0 + v), u1 = load(a1 + v), u2 = load(a2 + v), u3 = load(a3 + v);
                vec w0 = load(b0 + v), w1 = load(b1 + v), w2 = load(b2 + v), w3 = load(b3 + v);
                c00 += u0 * w0; c01 += u0 * w1; c02 += u0 * w2; c03 += u0 * w3;
                c10 += u1 * w0; c11 += u1 * w1; c12 += u1 * w2; c13 += u1 * w3;
                c20 += u2 * w0; c21 += u2 * w1; c22 += u2 * w2; c23 += u2 * w3;
                c30 += u3 * w0; c31 += u3 * w1; c32 += u3 * w2; c33 += u3 * w3;
            }
            vec tile[TILE][TILE] = {{c00, c01, c02, c03}, {c10, c11, c12, c13},
                                    {c20, c21, c22, c23}, {c30, c31, c32, c33}};
            for (int r = 0; r < TILE; r++)
                for (int c = 0; c < TILE; c++) {
                    double total = lanes_sum(tile[r][c]);
                    xx[(ib + r) * rows + jb + c] = total;
                    xx[(jb + c) * rows + ib + r] = total;
                }
        }
}

/* Inverse of a symmetric positive definite (m, m) matrix in place by the sweep operator, as
 * projected._sweep_inverse; NaN everywhere (and 0 returned) when a pivot is not positive. */
static int sweep_inverse(double *a, int m, double *column) {
    int positive = 1;
    for (int k = 0; k < m; k++) {
        double pivot = a[k * m + k];
        if (!(pivot > 0.0)) positive = 0;
        for (int i = 0; i < m; i++) column[i] = a[i * m + k];
        for (int j = 0; j < m; j++) a[k * m + j] /= pivot; /* row k over the pivot */
        for (int i = 0; i < m; i++) {
            if (i == k) continue;
            for (int j = 0; j < m; j++) a[i * m + j] -= column[i] * a[k * m + j];
        }
        for (int j = 0; j < m; j++) a[j * m + k] = a[k * m + j];
        a[k * m + k] = -1.0 / pivot;
    }
    for (int i = 0; i < m * m; i++) a[i] = positive ? -a[i] : NAN;
    return positive;
}

/* Solve a x = b in place (b <- x) for a symmetric positive definite (n, n) matrix (destroyed)
 * by Cholesky; x is NaN when a pivot is not positive (what the sweep inverse of
 * projected.iterate gives, for a third of the work). */
static void cholesky_solve(double *a, int n, double *b) {
    for (int j = 0; j < n; j++) {
        double pivot = a[j * n + j];
        for (int k = 0; k < j; k++) pivot -= a[j * n + k] * a[j * n + k];
        if (!(pivot > 0.0)) {
            for (int i = 0; i < n; i++) b[i] = NAN;
            return;
        }
        double root = sqrt(pivot);
        a[j * n + j] = root;
        for (int i = j + 1; i < n; i++) {
            double total = a[i * n + j];
            for (int k = 0; k < j; k++) total -= a[i * n + k] * a[j * n + k];
            a[i * n + j] = total / root;
        }
    }
    for (int i = 0; i < n; i++) { /* L y = b */
        double total = b[i];
        for (int k = 0; k < i; k++) total -= a[i * n + k] * b[k];
        b[i] = total / a[i * n + i];
    }
    for (int i = n - 1; i >= 0; i--) { /* L^T x = y */
        double total = b[i];
        for (int k = i + 1; k < n; k++) total -= a[k * n + i] * b[k];
        b[i] = total / a[i * n + i];
    }
}

static void tangents(const double *d, double *t1, double *t2) {
    /* frames.tangent_basis: cross with whichever of Y or X is least aligned. */
    double hx = 0.0, hy = 1.0, hz = 0.0;
    if (!(fabs(d[1]) < 0.9)) { hx = 1.0; hy = 0.0; }
    double ax = hy * d[2] - hz * d[1], ay = hz * d[0] - hx * d[2], az = hx * d[1] - hy * d[0];
    double norm = sqrt(ax * ax + ay * ay + az * az);
    t1[0] = ax / norm; t1[1] = ay / norm; t1[2] = az / norm;
    t2[0] = d[1] * t1[2] - d[2] * t1[1];
    t2[1] = d[2] * t1[0] - d[0] * t1[2];
    t2[2] = d[0] * t1[1] - d[1] * t1[0];
}

/* projected._solve_linear for one problem: linear (m, 3) >= 0 and inv0 (m, m). */
static void solve_linear(Problem *q, double *linear) {
    int m = q->m;
    double *gram = q->gram, *inv0 = q->inv0, *work = q->work, *rhs = q->rhs, *first = q->first;
    double column[64 + 1];
    double *col = m <= 64 ? column : (double *)malloc(sizeof(double) * m);
    int hold = q->hold_ambient;
    for (int i = 0; i < m; i++)
        for (int j = 0; j < m; j++) {
            int fixed = hold && (i == 0 || j == 0);
            inv0[i * m + j] = fixed ? (i == j ? 1.0 : 0.0) : gram[i * m + j];
        }
    sweep_inverse(inv0, m, col);
    if (hold)
        for (int i = 0; i < m; i++) {
            inv0[i] *= 0.0; /* NaN stays NaN, as torch's product with the mask */
            if (i) inv0[i * m] *= 0.0;
        }
    for (int i = 0; i < m; i++)
        for (int c = 0; c < 3; c++) {
            double total = 0.0;
            for (int j = 0; j < m; j++) total += inv0[i * m + j] * rhs[j * 3 + c];
            first[i * 3 + c] = total;
        }
    for (int c = 0; c < 3; c++) {
        int free_[m], held = 0;
        for (int i = 0; i < m; i++) {
            free_[i] = first[i * 3 + c] >= 0.0 && !(hold && i == 0);
            held += !free_[i] && !(hold && i == 0);
        }
        if (!held) { /* nothing came out negative: the unconstrained solve stands */
            for (int i = 0; i < m; i++) linear[i * 3 + c] = first[i * 3 + c];
            continue;
        }
        for (int i = 0; i < m; i++)
            for (int j = 0; j < m; j++)
                work[i * m + j] = (free_[i] && free_[j]) ? gram[i * m + j] : (i == j ? 1.0 : 0.0);
        sweep_inverse(work, m, col);
        for (int i = 0; i < m; i++) {
            double total = 0.0;
            for (int j = 0; j < m; j++) {
                double w = work[i * m + j] * ((free_[i] && free_[j]) ? 1.0 : 0.0);
                total += w * rhs[j * 3 + c];
            }
            linear[i * 3 + c] = total < 0.0 ? 0.0 : total; /* NaN stays NaN */
        }
    }
    if (col != column) free(col);
}

/* projected.evaluate for one problem at at->directions: fills linear, cost, gradient, hessian. */
static void evaluate(Problem *q, Point *at) {
    const int N = q->n_lights, P = q->padded, m = q->m, n = q->n, R = q->rows;
    const double ka = q->ka;
    const double *nx = q->nx, *ny = q->ny, *nz = q->nz;
    double *x = q->x;
    const size_t stride = (size_t)q->stride;
    for (int k = 0; k < N; k++) {
        const double *d = at->directions + 3 * k;
        double *t1 = q->t1 + 3 * k, *t2 = q->t2 + 3 * k;
        tangents(d, t1, t2);
        double *restrict ck = x + k * stride, *restrict g1 = x + (N + k) * stride,
                         *restrict g2 = x + (2 * N + k) * stride;
        const double d0 = d[0], d1 = d[1], d2 = d[2], u0 = t1[0], u1 = t1[1], u2 = t1[2],
                     w0 = t2[0], w1 = t2[1], w2 = t2[2];
        const vec zero = {0};
        for (int p = 0; p < P; p += LANES) {
            vec ux = load(nx + p), uy = load(ny + p), uz = load(nz + p);
            vec c = ux * d0 + uy * d1 + uz * d2;
            mask lit = c > zero; /* all ones where lit: the products keep only lit points */
            vec masked[3] = {
                (vec)((mask)c & lit),
                (vec)((mask)(ux * u0 + uy * u1 + uz * u2) & lit),
                (vec)((mask)(ux * w0 + uy * w1 + uz * w2) & lit),
            };
            memcpy(ck + p, &masked[0], sizeof(vec));
            memcpy(g1 + p, &masked[1], sizeof(vec));
            memcpy(g2 + p, &masked[2], sizeof(vec));
        }
    }
    double *xx = q->xx;
    gram_of_rows(x, R, q->stride, P / LANES, xx);
#define XX(i, j) xx[(i) * R + (j)]
    const int L0 = 3 * N, ONE = 3 * N + 3; /* rows of the targets and of the ones */
    /* Phi^T Phi and Phi^T L, Phi = [ka 1, C]. */
    double *gram = q->gram, *rhs = q->rhs;
    gram[0] = ka * ka * XX(ONE, ONE);
    for (int k = 0; k < N; k++) {
        gram[1 + k] = gram[(1 + k) * m] = ka * XX(k, ONE);
        for (int j = 0; j < N; j++) gram[(1 + k) * m + 1 + j] = XX(k, j);
    }
    for (int c = 0; c < 3; c++) {
        rhs[c] = ka * XX(L0 + c, ONE);
        for (int k = 0; k < N; k++) rhs[(1 + k) * 3 + c] = XX(k, L0 + c);
    }
    double *linear = at->linear;
    solve_linear(q, linear);

    /* cost = 1/2 sum_c (x_c^T Phi^T Phi x_c - 2 x_c^T Phi^T L_c + L_c^T L_c). */
    double cost = 0.0;
    for (int c = 0; c < 3; c++) {
        double quadratic = 0.0, cross = 0.0;
        for (int i = 0; i < m; i++) {
            double xi = linear[i * 3 + c], row = 0.0;
            for (int j = 0; j < m; j++) row += gram[i * m + j] * linear[j * 3 + c];
            quadratic += xi * row;
            cross += xi * rhs[i * 3 + c];
        }
        cost += quadratic - 2.0 * cross + XX(L0 + c, L0 + c);
    }
    cost *= 0.5;
    at->cost = cost < 0.0 ? 0.0 : cost; /* rounding below an exact fit; NaN stays NaN */
    /* Angle gradient: G_i^T r_c = ka A_c G_i.1 + sum_j S_jc G_i.C_j - G_i.L_c, weighted by S. */
    for (int i = 0; i < n; i++) {
        const int gi = N + i;
        const double *s = linear + 3 * (1 + i % N);
        double total = 0.0;
        for (int c = 0; c < 3; c++) {
            double r = ka * linear[c] * XX(gi, ONE) - XX(gi, L0 + c);
            for (int j = 0; j < N; j++) r += linear[(1 + j) * 3 + c] * XX(gi, j);
            total += r * s[c];
        }
        at->gradient[i] = total;
    }
    /* Phi^T G (m, n), then Kaufman's matrix (G^T G - G^T Phi (Phi^T Phi)^-1 Phi^T G) o S S^T,
     * with the inverse of only the held ambient (every radiance free). */
    double *kla = q->kla, *solved = q->solved;
    for (int i = 0; i < n; i++) {
        kla[i] = ka * XX(N + i, ONE);
        for (int j = 0; j < N; j++) kla[(1 + j) * n + i] = XX(j, N + i);
    }
    for (int a = 0; a < m; a++)
        for (int i = 0; i < n; i++) {
            double total = 0.0;
            for (int b = 0; b < m; b++) total += q->inv0[a * m + b] * kla[b * n + i];
            solved[a * n + i] = total;
        }
    for (int i = 0; i < n; i++) {
        const double *si = linear + 3 * (1 + i % N);
        for (int j = 0; j <= i; j++) {
            const double *sj = linear + 3 * (1 + j % N);
            double projected = 0.0;
            for (int a = 0; a < m; a++) projected += kla[a * n + i] * solved[a * n + j];
            double h = (XX(N + i, N + j) - projected)
                       * (si[0] * sj[0] + si[1] * sj[1] + si[2] * sj[2]);
            at->hessian[i * n + j] = h;
            at->hessian[j * n + i] = h;
        }
    }
#undef XX
}

/* projected.rotate for one problem: exponential map by tangent steps (2, N). */
static void rotate(Problem *q, const double *directions, const double *step, double *moved) {
    const int N = q->n_lights;
    for (int k = 0; k < N; k++) {
        const double *d = directions + 3 * k;
        double t1[3], t2[3], tangent[3], out[3];
        tangents(d, t1, t2);
        for (int i = 0; i < 3; i++) tangent[i] = step[k] * t1[i] + step[N + k] * t2[i];
        double angle = sqrt(tangent[0] * tangent[0] + tangent[1] * tangent[1] + tangent[2] * tangent[2]);
        if (angle > 1e-12) {
            double c = cos(angle), s = sin(angle) / angle;
            for (int i = 0; i < 3; i++) out[i] = c * d[i] + s * tangent[i];
        } else {
            for (int i = 0; i < 3; i++) out[i] = d[i] + tangent[i];
        }
        double norm = sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2]);
        for (int i = 0; i < 3; i++) moved[3 * k + i] = out[i] / norm;
    }
}

/* Working memory of one call: the problem, its scratch rows and two points (here, trial). */
typedef struct {
    double *memory;
    Problem q;
    Point here, trial;
    double *system, *scale, *step, *column;
    int64_t loaded;
    const double *targets;
} Workspace;

static int open_workspace(Workspace *w, int N, int P, const double *normals,
                          const double *targets, double ka, int hold_ambient) {
    const int m = 1 + N, n = 2 * N;
    const int padded = (P + LANES - 1) / LANES * LANES;
    const int rows = (3 * N + 4 + TILE - 1) / TILE * TILE;
    size_t doubles = 3 * (size_t)padded + (size_t)rows * padded + (size_t)rows * rows + 6 * N
                     + 3 * (size_t)m * m + 6 * (size_t)m + 2 * (size_t)m * n
                     + 2 * (3 * N + 3 * m + n * n + n) + (size_t)n * n + 3 * n;
    w->memory = (double *)calloc(doubles, sizeof(double)); /* loads are unaligned (memcpy) */
    if (!w->memory) return -1;
    double *cursor = w->memory;
#define TAKE(size) (cursor += (size), cursor - (size))
    Problem *q = &w->q;
    q->n_lights = N; q->n_points = P; q->m = m; q->n = n; q->ka = ka;
    q->hold_ambient = hold_ambient;
    q->padded = padded; q->rows = rows; q->stride = padded;
    q->x = TAKE((size_t)rows * padded);
    double *nx = TAKE(padded), *ny = TAKE(padded), *nz = TAKE(padded);
    for (int p = 0; p < P; p++) {
        nx[p] = normals[3 * p]; ny[p] = normals[3 * p + 1]; nz[p] = normals[3 * p + 2];
        q->x[(size_t)(3 * N + 3) * padded + p] = 1.0; /* the ones row; zero past P */
    }
    q->nx = nx; q->ny = ny; q->nz = nz;
    q->xx = TAKE((size_t)rows * rows);
    q->t1 = TAKE(3 * N); q->t2 = TAKE(3 * N);
    q->gram = TAKE(m * m); q->inv0 = TAKE(m * m); q->work = TAKE(m * m);
    q->rhs = TAKE(3 * m); q->first = TAKE(3 * m);
    q->kla = TAKE(m * n); q->solved = TAKE(m * n);
    Point *points[2] = {&w->here, &w->trial};
    for (int i = 0; i < 2; i++) {
        points[i]->directions = TAKE(3 * N); points[i]->linear = TAKE(3 * m);
        points[i]->hessian = TAKE(n * n); points[i]->gradient = TAKE(n);
    }
    w->system = TAKE(n * n); w->scale = TAKE(n); w->step = TAKE(n); w->column = TAKE(n);
#undef TAKE
    w->loaded = -1;
    w->targets = targets;
    return 0;
}

/* Make target row `row` (P, 3) the current problem's: its rows of X and exact-fit goal. */
static void load_target(Workspace *w, int64_t row, double tolerance) {
    if (row == w->loaded) return;
    Problem *q = &w->q;
    const int P = q->n_points, N = q->n_lights;
    const double *t = w->targets + (size_t)row * P * 3;
    double squares = 0.0;
    for (int c = 0; c < 3; c++) {
        double *l = q->x + (size_t)(3 * N + c) * q->stride;
        for (int p = 0; p < P; p++) {
            l[p] = t[3 * p + c];
            squares += l[p] * l[p];
        }
    }
    q->goal = 0.5 * tolerance * tolerance * squares;
    w->loaded = row;
}

/* Solve a batch of problems: evaluate at the start directions, then Levenberg-Marquardt until
 * each has converged or run `until` iterations in all (its `iterations` count included).
 *
 * normals (P, 3); targets (T, P, 3); which (count,): the target row of each problem;
 * directions (count, N, 3) in (start) and out; linear (count, 1 + N, 3), cost (count,) and
 * converged (count,) out; damping (count,) and iterations (count,) in and out.
 * Returns 0, or -1 when memory runs out. */
int lf_solve(int64_t count, int32_t n_lights, int32_t n_points, const double *normals,
             const double *targets, const int64_t *which, double ka, int32_t hold_ambient,
             int32_t until, double tolerance, double *directions, double *linear, double *cost,
             double *damping, int64_t *iterations, uint8_t *converged) {
    const int N = n_lights, m = 1 + N, n = 2 * N;
    Workspace w;
    if (open_workspace(&w, N, n_points, normals, targets, ka, hold_ambient)) return -1;
    Problem *q = &w.q;
    Point here = w.here, trial = w.trial;
    double *system = w.system, *scale = w.scale, *step = w.step, *column = w.column;

    for (int64_t b = 0; b < count; b++) {
        load_target(&w, which[b], tolerance);
        memcpy(here.directions, directions + (size_t)b * 3 * N, sizeof(double) * 3 * N);
        evaluate(q, &here);
        double lambda = damping[b];
        int64_t done = iterations[b];
        int is_converged = 0;
        while (!is_converged && done < until) {
            /* The damped, Jacobi-scaled system (projected.iterate / jacobi_scale). */
            double largest = -INFINITY;
            for (int i = 0; i < n; i++) largest = fmax(largest, here.hessian[i * n + i]);
            double floor_ = largest * 1e-12 + 2.2250738585072014e-308;
            for (int i = 0; i < n; i++) {
                double diag = here.hessian[i * n + i];
                scale[i] = 1.0 / sqrt(diag > floor_ ? diag : floor_);
            }
            for (int i = 0; i < n; i++)
                for (int j = 0; j < n; j++)
                    system[i * n + j] = here.hessian[i * n + j] * scale[i] * scale[j]
                                        + (i == j ? lambda : 0.0);
            for (int i = 0; i < n; i++) column[i] = scale[i] * here.gradient[i];
            cholesky_solve(system, n, column);
            int finite = 1;
            for (int i = 0; i < n; i++) {
                step[i] = -scale[i] * column[i];
                if (!isfinite(step[i])) finite = 0;
            }
            if (finite) {
                rotate(q, here.directions, step, trial.directions);
                evaluate(q, &trial);
                finite = isfinite(trial.cost);
            }
            /* projected.decide */
            int accept = finite && trial.cost < here.cost;
            double predicted = 0.0;
            if (finite) {
                for (int i = 0; i < n; i++) {
                    double h_step = 0.0;
                    for (int j = 0; j < n; j++) h_step += here.hessian[i * n + j] * step[j];
                    predicted -= step[i] * (here.gradient[i] + 0.5 * h_step);
                }
            }
            int negligible = finite && predicted <= tolerance * here.cost;
            int small_gain = finite && (here.cost - trial.cost) <= tolerance * here.cost
                             && lambda <= DAMPING_CONVERGED;
            double new_lambda = accept ? fmax(lambda * DAMPING_DOWN, DAMPING_MIN)
                                       : fmin(lambda * DAMPING_UP, DAMPING_MAX);
            if (accept) {
                Point swap = here;
                here = trial;
                trial = swap;
            }
            lambda = new_lambda;
            done += 1;
            is_converged = (accept && small_gain) || (!accept && negligible)
                           || here.cost <= q->goal || lambda >= DAMPING_MAX;
        }
        memcpy(directions + (size_t)b * 3 * N, here.directions, sizeof(double) * 3 * N);
        memcpy(linear + (size_t)b * 3 * m, here.linear, sizeof(double) * 3 * m);
        cost[b] = here.cost;
        damping[b] = lambda;
        iterations[b] = done;
        converged[b] = (uint8_t)is_converged;
    }
    free(w.memory);
    return 0;
}


/* One evaluation per problem (for tests): linear (count, 1 + N, 3), cost (count,), gradient
 * (count, 2N) and hessian (count, 2N, 2N) at directions (count, N, 3); layout as lf_solve. */
int lf_evaluate(int64_t count, int32_t n_lights, int32_t n_points, const double *normals,
                const double *targets, const int64_t *which, double ka, int32_t hold_ambient,
                const double *directions, double *linear, double *cost, double *gradient,
                double *hessian) {
    const int N = n_lights, m = 1 + N, n = 2 * N;
    Workspace w;
    if (open_workspace(&w, N, n_points, normals, targets, ka, hold_ambient)) return -1;
    for (int64_t b = 0; b < count; b++) {
        load_target(&w, which[b], 0.0);
        memcpy(w.here.directions, directions + (size_t)b * 3 * N, sizeof(double) * 3 * N);
        evaluate(&w.q, &w.here);
        memcpy(linear + (size_t)b * 3 * m, w.here.linear, sizeof(double) * 3 * m);
        cost[b] = w.here.cost;
        memcpy(gradient + (size_t)b * n, w.here.gradient, sizeof(double) * n);
        memcpy(hessian + (size_t)b * n * n, w.here.hessian, sizeof(double) * n * n);
    }
    free(w.memory);
    return 0;
}

/* The greedy steps of fit.start_directions: every further light of each start, from tables of
 * the start dictionary (Q lobes on the P screening normals) instead of the targets.
 *
 * count starts; panorama (count,): the target of each; chosen (count, N) holds each start's
 * first lobe in column 0 and receives the others. Tables: lobe_gram (Q, Q) lobes^T lobes,
 * lobe_sums (Q,), lobe_scores (Q, Q) and ambient_scores (Q,) (scores of each column against the
 * centred, normalised basis); per panorama: target_lobes (B, Q) lobes^T lum, target_sums (B,)
 * and target_scores (B, Q). The refit of [ambient, chosen lobes] to the luminance is
 * fit._nonnegative_least_squares (ridge 1e-6 times the mean diagonal, clipped at zero).
 * Returns 0, or -1 when memory runs out. */
int lf_greedy(int64_t count, int32_t n_lights, int32_t n_lobes, int32_t n_points, double ka,
              int32_t with_ambient, const int64_t *panorama, const double *lobe_gram,
              const double *lobe_sums, const double *lobe_scores, const double *ambient_scores,
              const double *target_lobes, const double *target_sums,
              const double *target_scores, int64_t *chosen) {
    const int N = n_lights, Q = n_lobes, a = with_ambient ? 1 : 0, most = a + N;
    double *memory = (double *)malloc(sizeof(double) * ((size_t)Q + 3 * (size_t)most * most + 2 * most));
    if (!memory) return -1;
    double *scores = memory, *gram = scores + Q, *work = gram + most * most,
           *column = work + most * most, *rhs = column + most * most, *coeff = rhs + most;
    for (int64_t s = 0; s < count; s++) {
        const int64_t b = panorama[s];
        int64_t *lights = chosen + (size_t)s * N;
        for (int k = 1; k < N; k++) {
            /* Ridge least squares on the columns [ka 1, lobes of lights 0..k-1]. */
            const int size = a + k;
            for (int i = 0; i < size; i++) {
                int64_t ci = i < a ? -1 : lights[i - a];
                rhs[i] = ci < 0 ? ka * target_sums[b] : target_lobes[(size_t)b * Q + ci];
                for (int j = 0; j < size; j++) {
                    int64_t cj = j < a ? -1 : lights[j - a];
                    double g;
                    if (ci < 0 && cj < 0) g = ka * ka * n_points;
                    else if (ci < 0) g = ka * lobe_sums[cj];
                    else if (cj < 0) g = ka * lobe_sums[ci];
                    else g = lobe_gram[(size_t)ci * Q + cj];
                    gram[i * size + j] = g;
                }
            }
            double ridge = 0.0;
            for (int i = 0; i < size; i++) ridge += gram[i * size + i];
            ridge = 1e-6 * fmax(ridge / size, 1e-30);
            for (int i = 0; i < size; i++) gram[i * size + i] += ridge;
            memcpy(work, gram, sizeof(double) * size * size);
            sweep_inverse(work, size, column);
            for (int i = 0; i < size; i++) {
                double total = 0.0;
                for (int j = 0; j < size; j++) total += work[i * size + j] * rhs[j];
                coeff[i] = total < 0.0 ? 0.0 : total;
            }
            /* Scores against what the refit leaves unexplained; the best unchosen lobe wins. */
            const double *base = target_scores + (size_t)b * Q;
            for (int q = 0; q < Q; q++) scores[q] = base[q];
            if (a)
                for (int q = 0; q < Q; q++) scores[q] -= coeff[0] * ambient_scores[q];
            for (int j = 0; j < k; j++) {
                const double *row = lobe_scores + (size_t)lights[j] * Q, c = coeff[a + j];
                for (int q = 0; q < Q; q++) scores[q] -= c * row[q];
            }
            for (int j = 0; j < k; j++) scores[lights[j]] = -INFINITY;
            int best = 0;
            for (int q = 1; q < Q; q++)
                if (scores[q] > scores[best]) best = q;
            lights[k] = best;
        }
    }
    free(memory);
    return 0;
}
