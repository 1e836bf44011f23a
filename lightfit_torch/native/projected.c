/* The driver's Levenberg-Marquardt step (lightfit_torch/solver/driver.py) on the
 * variable-projection problem of lightfit_torch/solver/varpro.py, for the default
 * (clamped-cosine) model, fused.
 *
 * The same solver, problem by problem: at every trial point the ambient and radiances come
 * from the (1 + N)-unknown non-negative least-squares solve (unconstrained, then one active-set
 * exchange per channel), and Levenberg-Marquardt moves the 2N tangent angles with Kaufman's
 * Gauss-Newton matrix. The decision rule (accept, damping, stopping) is driver.decide's.
 * The torch backend is the reference: tests/test_native.py checks this file against it.
 *
 * Why a second copy: the torch solver runs ~1500 small tensor operations per iteration, each a
 * pass over memory. Here every product an evaluation needs is an entry of the Gram matrix of the
 * rows X = [C; G1; G2; L_R; L_G; L_B; 1] (3N + 4 of them, P long), made by register-tiled passes
 * over a working set that stays in cache. The cost comes from the same entries,
 * ||Phi x - L||^2 = x^T Phi^T Phi x - 2 x^T Phi^T L + L^T L, so the rows [C; L; 1] that it and
 * the linear solve need are multiplied in double precision. The products with the tangent rows
 * G only make the gradient and the Gauss-Newton matrix, which choose a step and predict its
 * gain but never judge a trial (the cost decides whether a step is kept): those are
 * multiplied in single precision, twice the lanes per instruction (relative error ~1e-6, as
 * in the float32 torch solver), and with AVX the rows G are made in it too. All else is
 * double.
 *
 * Layout: normals (P, 3), targets (T, P, 3), directions (count, N, 3), linear (count, 1 + N, 3)
 * (ambient row first), all row-major and contiguous. Angle unknowns are ordered as in
 * varpro.Projected: along t1 of every light, then along t2.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* Inlined into every light count's copy of evaluate (see evaluate's dispatch). */
#define INLINE static inline __attribute__((always_inline))

/* Statuses of the entry points (native/kernels.py maps them to exceptions). */
#define LF_OK 0
#define LF_NO_MEMORY -1     /* an allocation failed */
#define LF_BAD_ARGUMENT -2  /* a count, size, index or constant out of range */
#define LF_WORKSPACE -3     /* the workspace layout outgrew its allocation (a bug here) */

/* The most lights, lightfit_torch.limits.MAX_LIGHTS, passed by native/build.py rather than
 * copied here: the per-light scratch of an evaluation lives on the stack (variable-length arrays
 * of up to (2N)^2 doubles, 32 KiB at 32), and a thread's stack is not unbounded. */
#ifndef LF_MAX_LIGHTS
#error "LF_MAX_LIGHTS is undefined: build with -DLF_MAX_LIGHTS=<lightfit_torch.limits.MAX_LIGHTS>"
#endif

/* The driver's constants (lightfit_torch.solver.driver.Constants, in its field order:
 * damping_start, down, up, min, max, converged), passed by the caller on every call rather than
 * copied here, so that one definition serves every backend. The start damping is the caller's:
 * it comes in with each problem's damping. */
typedef struct {
    double down, up, min, max, converged;
} Damping;

/* Vectors of the widest SIMD the compiler targets (GCC / Clang vector extensions). */
/* Whether the compiler has __builtin_shufflevector (Clang; GCC from 12). */
#if defined(__clang__) || (defined(__GNUC__) && __GNUC__ >= 12)
#define HAVE_SHUFFLE 1
#else
#define HAVE_SHUFFLE 0
#endif
#if defined(__AVX512F__)
#define LANES 8
#else
#define LANES 4
#endif
typedef double vec __attribute__((vector_size(LANES * sizeof(double))));
typedef int64_t mask __attribute__((vector_size(LANES * sizeof(double))));
typedef float vecf __attribute__((vector_size(LANES * sizeof(double)))); /* 2 LANES floats */
#define LANES_F (2 * LANES)
typedef float halff __attribute__((vector_size(LANES * sizeof(float)))); /* LANES floats */
typedef int32_t maskf __attribute__((vector_size(LANES * sizeof(double)))); /* per float */
#define TILE 4 /* rows per register tile of the Gram product (DEFINE_TILE is written for 4) */

typedef struct {
    int n_lights, n_points;
    int padded;                      /* P rounded up to LANES_F */
    const double *nx, *ny, *nz;      /* (padded,) normals by component, zero past P */
    const float *fx, *fy, *fz;       /* the same in single precision (the tangent rows) */
    /* X in two parts. Double: [L_R, L_G, L_B, 1, C, zeros] (d_rows), for Phi^T Phi, Phi^T L
     * and the cost. Float: [G1, G2, zeros, C, zeros, L_R, L_G, L_B, 1] (f_rows), whose products
     * with G only make the gradient and the Gauss-Newton matrix (they choose steps; the cost
     * judges them). */
    int d_rows, f_rows, g_rows, c_rows; /* g_rows, c_rows: 2N and N rounded up to TILE */
    double *xd;                      /* (d_rows, padded) */
    float *xf;                       /* (f_rows, padded) */
    double *dd, *ff;                 /* (d_rows, d_rows) and (g_rows, f_rows) products */
    double ka, goal;
    int hold_ambient;
    double *t1, *t2;                 /* (N, 3) */
    double *gram, *factor, *work, *lower; /* (m, m) each */
    double *rhs, *first;             /* (m, 3) each */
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

/* GCC 12 left the eight loaded vectors of a tile step in memory and loaded each again for
 * every multiply-add it fed (32 loads for 16 multiply-adds, the loop bound by its loads); an
 * empty asm that takes them in registers keeps them there. It changes no arithmetic. (Only
 * where a vector is one register: with AVX; the baseline build splits it in two.) */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__AVX__)
#define KEEP_IN_REGISTERS(a, b, c, d, e, f, g, h)                                              \
    __asm__("" : "+v"(a), "+v"(b), "+v"(c), "+v"(d), "+v"(e), "+v"(f), "+v"(g), "+v"(h))
#else
#define KEEP_IN_REGISTERS(a, b, c, d, e, f, g, h) ((void)0)
#endif

/* The 4 x 4 tile out[r][c] = x_(ib + r) . x_(jb + c) of the rows of x (stride apart), in
 * register accumulators: each step loads eight vectors for sixteen multiply-adds. Written once
 * for double and once for float rows (their lanes summed by reduce_double, reduce_float). */
#define DEFINE_TILE(name, type, load_fn, lanes)                                                 \
    static void name(const type *x, size_t stride, int length, int ib, int jb, double *out) {  \
        const type *a0 = x + ib * stride, *a1 = a0 + stride, *a2 = a1 + stride,                \
                   *a3 = a2 + stride;                                                          \
        const type *b0 = x + jb * stride, *b1 = b0 + stride, *b2 = b1 + stride,                \
                   *b3 = b2 + stride;                                                          \
        vec##type##_t zero = {0};                                                              \
        vec##type##_t c00 = zero, c01 = zero, c02 = zero, c03 = zero, c10 = zero, c11 = zero,  \
                      c12 = zero, c13 = zero, c20 = zero, c21 = zero, c22 = zero, c23 = zero,  \
                      c30 = zero, c31 = zero, c32 = zero, c33 = zero;                          \
        for (int v = 0; v < length; v += lanes) {                                              \
            vec##type##_t u0 = load_fn(a0 + v), u1 = load_fn(a1 + v), u2 = load_fn(a2 + v),    \
                          u3 = load_fn(a3 + v);                                                \
            vec##type##_t w0 = load_fn(b0 + v), w1 = load_fn(b1 + v), w2 = load_fn(b2 + v),    \
                          w3 = load_fn(b3 + v);                                                \
            KEEP_IN_REGISTERS(u0, u1, u2, u3, w0, w1, w2, w3);                                 \
            c00 += u0 * w0; c01 += u0 * w1; c02 += u0 * w2; c03 += u0 * w3;                    \
            c10 += u1 * w0; c11 += u1 * w1; c12 += u1 * w2; c13 += u1 * w3;                    \
            c20 += u2 * w0; c21 += u2 * w1; c22 += u2 * w2; c23 += u2 * w3;                    \
            c30 += u3 * w0; c31 += u3 * w1; c32 += u3 * w2; c33 += u3 * w3;                    \
        }                                                                                      \
        vec##type##_t tile[16] = {c00, c01, c02, c03, c10, c11, c12, c13,                      \
                                  c20, c21, c22, c23, c30, c31, c32, c33};                     \
        reduce_##type(tile, out);                                                              \
    }
typedef vec vecdouble_t;
typedef vecf vecfloat_t;

/* out[t] = the sum of the lanes of tile[t] (a tile's sixteen accumulators), by a transposing
 * butterfly: each level adds the halves of two vectors' lane groups into one vector, so some
 * fifteen adds and thirty shuffles make all sixteen sums (lane by lane they took about 200
 * instructions for a float tile, with its conversions: most of a tile's time on the
 * screening's 120 points). A float tile is summed in float, as its products were accumulated
 * (they only choose steps). Without __builtin_shufflevector (GCC before 12) the lanes are
 * summed in turn. */
#if HAVE_SHUFFLE
#define SHUFFLE __builtin_shufflevector
/* Sixteen vectors of 8 lanes: after three levels, lane i of the h-th of two vectors holds the
 * sum of entry 8 h + bitreverse3(i); a last shuffle puts them in order. */
#define DEFINE_REDUCE_8(name, type)                                                            \
    static inline void name(const type *c, double *out) {                                      \
        type d[8], e[4];                                                                       \
        for (int k = 0; k < 8; k++)                                                            \
            d[k] = SHUFFLE(c[2 * k], c[2 * k + 1], 0, 1, 2, 3, 8, 9, 10, 11)                   \
                   + SHUFFLE(c[2 * k], c[2 * k + 1], 4, 5, 6, 7, 12, 13, 14, 15);              \
        for (int k = 0; k < 4; k++)                                                            \
            e[k] = SHUFFLE(d[2 * k], d[2 * k + 1], 0, 1, 8, 9, 4, 5, 12, 13)                   \
                   + SHUFFLE(d[2 * k], d[2 * k + 1], 2, 3, 10, 11, 6, 7, 14, 15);              \
        for (int h = 0; h < 2; h++) {                                                          \
            type g = SHUFFLE(e[2 * h], e[2 * h + 1], 0, 8, 2, 10, 4, 12, 6, 14)                \
                     + SHUFFLE(e[2 * h], e[2 * h + 1], 1, 9, 3, 11, 5, 13, 7, 15);             \
            g = SHUFFLE(g, g, 0, 4, 2, 6, 1, 5, 3, 7);                                         \
            for (int t = 0; t < 8; t++) out[8 * h + t] = g[t];                                 \
        }                                                                                      \
    }
#if LANES == 8
DEFINE_REDUCE_8(reduce_double, vec)
/* Sixteen vectors of 16 lanes: after four levels lane i holds entry bitreverse4(i). */
static inline void reduce_float(const vecf *c, double *out) {
    vecf d[8], e[4], f[2];
    for (int k = 0; k < 8; k++)
        d[k] = SHUFFLE(c[2 * k], c[2 * k + 1], 0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21,
                       22, 23)
               + SHUFFLE(c[2 * k], c[2 * k + 1], 8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27,
                         28, 29, 30, 31);
    for (int k = 0; k < 4; k++)
        e[k] = SHUFFLE(d[2 * k], d[2 * k + 1], 0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24,
                       25, 26, 27)
               + SHUFFLE(d[2 * k], d[2 * k + 1], 4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28,
                         29, 30, 31);
    for (int k = 0; k < 2; k++)
        f[k] = SHUFFLE(e[2 * k], e[2 * k + 1], 0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12,
                       13, 28, 29)
               + SHUFFLE(e[2 * k], e[2 * k + 1], 2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14,
                         15, 30, 31);
    vecf g = SHUFFLE(f[0], f[1], 0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30)
             + SHUFFLE(f[0], f[1], 1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31);
    g = SHUFFLE(g, g, 0, 8, 4, 12, 2, 10, 6, 14, 1, 9, 5, 13, 3, 11, 7, 15);
    for (int t = 0; t < 16; t++) out[t] = g[t];
}
#else
DEFINE_REDUCE_8(reduce_float, vecf)
/* Sixteen vectors of 4 lanes: after two levels lane i of the h-th of four holds entry
 * 4 h + bitreverse2(i). */
static inline void reduce_double(const vec *c, double *out) {
    vec d[8];
    for (int k = 0; k < 8; k++)
        d[k] = SHUFFLE(c[2 * k], c[2 * k + 1], 0, 1, 4, 5)
               + SHUFFLE(c[2 * k], c[2 * k + 1], 2, 3, 6, 7);
    for (int h = 0; h < 4; h++) {
        vec g = SHUFFLE(d[2 * h], d[2 * h + 1], 0, 4, 2, 6)
                + SHUFFLE(d[2 * h], d[2 * h + 1], 1, 5, 3, 7);
        g = SHUFFLE(g, g, 0, 2, 1, 3);
        for (int t = 0; t < 4; t++) out[4 * h + t] = g[t];
    }
}
#endif
#undef SHUFFLE
#else
#define DEFINE_REDUCE_IN_TURN(name, type, lanes)                                               \
    static inline void name(const type *tile, double *out) {                                   \
        for (int t = 0; t < 16; t++) {                                                         \
            double total = 0.0;                                                                \
            for (int l = 0; l < lanes; l++) total += tile[t][l];                               \
            out[t] = total;                                                                    \
        }                                                                                      \
    }
DEFINE_REDUCE_IN_TURN(reduce_double, vec, LANES)
DEFINE_REDUCE_IN_TURN(reduce_float, vecf, LANES_F)
#endif

static inline vecf loadf(const float *p) {
    vecf v;
    memcpy(&v, p, sizeof(vecf));
    return v;
}

/* Whether evaluate_slopes makes the tangent rows in single precision (see there). */
#if defined(__AVX__) && HAVE_SHUFFLE
#define FLOAT_TANGENTS 1
#else
#define FLOAT_TANGENTS 0
#endif

#if FLOAT_TANGENTS
/* The float vector of two halves, low lanes first, in registers (evaluate_slopes). */
static inline vecf joined(halff low, halff high) {
#if LANES == 8
    return __builtin_shufflevector(low, high, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14,
                                   15);
#else
    return __builtin_shufflevector(low, high, 0, 1, 2, 3, 4, 5, 6, 7);
#endif
}
#endif

DEFINE_TILE(tile_double, double, load, LANES)
DEFINE_TILE(tile_float, float, loadf, LANES_F)

/* The tiles (ib, jb) of rows x rows into the symmetric (n_out, n_out) `out`; ib and jb tile
 * indices (rows / TILE). */
static void put_tile(const double *tile, int ib, int jb, double *out, int n_out) {
    for (int r = 0; r < TILE; r++)
        for (int c = 0; c < TILE; c++) {
            out[(ib * TILE + r) * n_out + jb * TILE + c] = tile[r * TILE + c];
            out[(jb * TILE + c) * n_out + ib * TILE + r] = tile[r * TILE + c];
        }
}

/* Inverse of a symmetric positive definite (m, m) matrix in place by the sweep operator;
 * NaN everywhere (and 0 returned) when a pivot is not positive. */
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

/* Solve a x = b in place (b <- x) for a symmetric positive definite (n, n) matrix (destroyed);
 * x is NaN when a pivot is not positive (what the sweep inverse of driver.step gives, for a
 * third of the work). Gaussian elimination without exchanges, whose pivots are the squares of
 * Cholesky's (the same test, and as stable on such a matrix), on whole rows: the entries left
 * of a pivot are exact zeros, so every row operation is the same fixed-length vector operation
 * (n is a constant in each light count's copy), and the back substitution goes by columns,
 * one multiply-add a step on its critical path. */
INLINE void solve_positive(double *a, const int n, double *b) {
    double pivot_row[n], inverse[n]; /* locals, which nothing else can alias */
    for (int j = 0; j < n; j++) {
        memcpy(pivot_row, a + j * n, sizeof(double) * n);
        const double pivot = pivot_row[j];
        if (!(pivot > 0.0)) {
            for (int i = 0; i < n; i++) b[i] = NAN;
            return;
        }
        inverse[j] = 1.0 / pivot;
        const double bj = b[j];
        for (int i = j + 1; i < n; i++) {
            double *ai = a + i * n;
            const double f = ai[j] * inverse[j];
            for (int k = 0; k < n; k++) ai[k] -= f * pivot_row[k];
            ai[j] = 0.0; /* exactly, not the rounding of ai[j] - f * pivot */
            b[i] -= f * bj;
        }
    }
    for (int i = n - 1; i >= 0; i--) {
        const double x = b[i] * inverse[i];
        b[i] = x;
        for (int k = 0; k < i; k++) b[k] -= a[k * n + i] * x;
    }
}

INLINE void tangents(const double *d, double *t1, double *t2) {
    /* frames.tangent_basis: cross with whichever of Y or X is least aligned. */
    double hx = 0.0, hy = 1.0, hz = 0.0;
    if (!(fabs(d[1]) < 0.9)) { hx = 1.0; hy = 0.0; }
    double ax = hy * d[2] - hz * d[1], ay = hz * d[0] - hx * d[2], az = hx * d[1] - hy * d[0];
    double norm = sqrt(ax * ax + ay * ay + az * az);
    const double inverse = 1.0 / norm;
    t1[0] = ax * inverse; t1[1] = ay * inverse; t1[2] = az * inverse;
    t2[0] = d[1] * t1[2] - d[2] * t1[1];
    t2[1] = d[2] * t1[0] - d[0] * t1[2];
    t2[2] = d[0] * t1[1] - d[1] * t1[0];
}

/* Lower Cholesky factor l (size, size) of the trailing block of the (m, m) matrix a that starts
 * at row and column `offset`; 0 when a pivot is not positive. */
INLINE int cholesky_block(const double *a, int m, int offset, double *l) {
    const int size = m - offset;
    for (int j = 0; j < size; j++) {
        double pivot = a[(offset + j) * m + offset + j];
        for (int k = 0; k < j; k++) pivot -= l[j * size + k] * l[j * size + k];
        if (!(pivot > 0.0)) return 0;
        double root = sqrt(pivot), inverse = 1.0 / root;
        l[j * size + j] = root;
        for (int i = j + 1; i < size; i++) {
            double total = a[(offset + i) * m + offset + j];
            for (int k = 0; k < j; k++) total -= l[i * size + k] * l[j * size + k];
            l[i * size + j] = total * inverse;
        }
    }
    return 1;
}

/* y <- L^-1 y for `count` right-hand sides, columns of y (size, count) with leading dim ld. */
INLINE void forward(const double *l, int size, double *y, int count, int ld) {
    for (int i = 0; i < size; i++) {
        double *restrict yi = y + (size_t)i * ld;
        for (int k = 0; k < i; k++) {
            const double lik = l[i * size + k], *restrict yk = y + (size_t)k * ld;
            for (int c = 0; c < count; c++) yi[c] -= lik * yk[c];
        }
        const double inverse = 1.0 / l[i * size + i];
        for (int c = 0; c < count; c++) yi[c] *= inverse;
    }
}

/* y <- L^-T y, as forward. */
INLINE void backward(const double *l, int size, double *y, int count, int ld) {
    for (int i = size - 1; i >= 0; i--) {
        double *yi = y + (size_t)i * ld;
        for (int k = i + 1; k < size; k++) {
            const double lki = l[k * size + i], *yk = y + (size_t)k * ld;
            for (int c = 0; c < count; c++) yi[c] -= lki * yk[c];
        }
        const double inverse = 1.0 / l[i * size + i];
        for (int c = 0; c < count; c++) yi[c] *= inverse;
    }
}

/* solver.linalg.nonnegative_linear for one problem: linear (m, 3) >= 0, and q->factor, the Cholesky
 * factor of Phi^T Phi with only the held ambient removed (for Kaufman's matrix). Returns 0 (all
 * NaN) where Phi^T Phi is not positive definite. */
INLINE int solve_linear(Problem *q, double *linear, const int m) {
    const int hold = q->hold_ambient, size = m - hold;
    double *gram = q->gram, *work = q->work, *rhs = q->rhs, *first = q->first;
    if (!cholesky_block(gram, m, hold, q->factor)) {
        for (int i = 0; i < 3 * m; i++) linear[i] = NAN;
        return 0;
    }
    /* The unconstrained solve of every channel. */
    memcpy(first, rhs, sizeof(double) * 3 * m);
    if (hold) first[0] = first[1] = first[2] = 0.0;
    forward(q->factor, size, first + 3 * hold, 3, 3);
    backward(q->factor, size, first + 3 * hold, 3, 3);
    int last_index[m], last_count = -1, last_ok = 0; /* the free set factored last */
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
        /* One active-set exchange: the negative ones held at zero, the rest solved again (by
         * the factor of the channel before where its free set is the same, as it mostly is). */
        int index[m], count = 0;
        for (int i = 0; i < m; i++)
            if (free_[i]) index[count++] = i;
        double *l = q->lower, solution[m];
        if (count != last_count || memcmp(index, last_index, sizeof(int) * count)) {
            for (int i = 0; i < count; i++)
                for (int j = 0; j < count; j++)
                    work[i * count + j] = gram[index[i] * m + index[j]];
            last_ok = cholesky_block(work, count, 0, l);
            last_count = count;
            memcpy(last_index, index, sizeof(int) * count);
        }
        const int ok = last_ok;
        for (int i = 0; i < count; i++) solution[i] = rhs[index[i] * 3 + c];
        if (ok) {
            forward(l, count, solution, 1, 1);
            backward(l, count, solution, 1, 1);
        }
        for (int i = 0; i < m; i++) linear[i * 3 + c] = 0.0;
        for (int i = 0; i < count; i++) {
            double x = ok ? solution[i] : NAN;
            linear[index[i] * 3 + c] = x < 0.0 ? 0.0 : x; /* clipped; NaN stays NaN */
        }
    }
    return 1;
}

/* varpro.Projected.linearize for one problem at at->directions, in two parts: evaluate_cost fills
 * linear and cost, evaluate_slopes then the gradient and hessian. A trial point needs only the
 * first until it is kept: a rejected trial, or the last point of a call, never pays for the
 * tangent products. N is a parameter so that evaluate can make a copy for each common light
 * count, where every small loop has a fixed length. */
INLINE void evaluate_cost(Problem *q, Point *at, const int N) {
    const int P = q->padded, m = N + 1;
    const double ka = q->ka;
    const double *nx = q->nx, *ny = q->ny, *nz = q->nz;
    const size_t stride = (size_t)P;
    const int C0 = 4;
    for (int k = 0; k < N; k++) {
        const double *d = at->directions + 3 * k;
        double *restrict ck = q->xd + (C0 + k) * stride;
        const double d0 = d[0], d1 = d[1], d2 = d[2];
        const vec zero = {0};
        for (int p = 0; p < P; p += LANES) {
            vec c = load(nx + p) * d0 + load(ny + p) * d1 + load(nz + p) * d2;
            vec cosine = (vec)((mask)c & (c > zero));
            memcpy(ck + p, &cosine, sizeof(vec));
        }
    }
    /* Products of the double rows (the [L, 1] tile is the target's, made once). */
    double tile[TILE * TILE];
    const int dt = q->d_rows / TILE;
    for (int ib = 0; ib < dt; ib++)
        for (int jb = ib ? ib : 1; jb < dt; jb++) {
            tile_double(q->xd, stride, P, ib * TILE, jb * TILE, tile);
            put_tile(tile, ib, jb, q->dd, q->d_rows);
        }
    /* Entries by row: C_k is d-row C0 + k and f-row FC0 + k, L_c d-row c and f-row FL0 + c, the
     * ones d-row 3 and f-row FL0 + 3, G_i f-row i. */
#define DD(i, j) q->dd[(i) * q->d_rows + (j)]
    /* Phi^T Phi and Phi^T L, Phi = [ka 1, C]. */
    double *gram = q->gram, *rhs = q->rhs;
    gram[0] = ka * ka * DD(3, 3);
    for (int k = 0; k < N; k++) {
        gram[1 + k] = gram[(1 + k) * m] = ka * DD(C0 + k, 3);
        for (int j = 0; j < N; j++) gram[(1 + k) * m + 1 + j] = DD(C0 + k, C0 + j);
    }
    for (int c = 0; c < 3; c++) {
        rhs[c] = ka * DD(c, 3);
        for (int k = 0; k < N; k++) rhs[(1 + k) * 3 + c] = DD(C0 + k, c);
    }
    double *linear = at->linear;
    if (!solve_linear(q, linear, m)) { /* not positive definite: a failed trial */
        at->cost = NAN;
        return;
    }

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
        cost += quadratic - 2.0 * cross + DD(c, c);
    }
    cost *= 0.5;
    at->cost = cost < 0.0 ? 0.0 : cost; /* rounding below an exact fit; NaN stays NaN */
#undef DD
}

/* The gradient and Gauss-Newton matrix at the point evaluate_cost was last called for (its
 * rows, linear solve and factor are still in q); leaves the point's tangents in q (rotate). */
INLINE void evaluate_slopes(Problem *q, Point *at, const int N) {
    const int P = q->padded, m = N + 1, n = 2 * N;
    const double ka = q->ka;
    const size_t stride = (size_t)P;
    const int C0 = 4, FC0 = q->g_rows, FL0 = q->g_rows + q->c_rows; /* first rows of C, L */
    /* The float rows: C rounded from its double row, and G1, G2 (the normals along each
     * tangent) kept where C is lit. Where a float vector is one register (AVX) and its halves
     * join in registers (joined), G is made in single precision from float normals and
     * tangents (relative error ~1e-7, below that of its products; 5-7 % of a step at 320 and
     * 1280 points); elsewhere, as where a vector is split in two (SSE, NEON), in double and
     * rounded, which GCC compiles better there (the float version was 12-19 % slower in an
     * x86-64 baseline build; joined through memory stalls the load that follows). */
    for (int k = 0; k < N; k++) {
        const double *d = at->directions + 3 * k;
        double *t1 = q->t1 + 3 * k, *t2 = q->t2 + 3 * k;
        tangents(d, t1, t2);
        const double *restrict ck = q->xd + (C0 + k) * stride;
        float *restrict g1 = q->xf + k * stride, *restrict g2 = q->xf + (N + k) * stride,
                        *restrict cf = q->xf + (FC0 + k) * stride;
#if FLOAT_TANGENTS
        const float *fx = q->fx, *fy = q->fy, *fz = q->fz;
        const float u0 = (float)t1[0], u1 = (float)t1[1], u2 = (float)t1[2];
        const float w0 = (float)t2[0], w1 = (float)t2[1], w2 = (float)t2[2];
        const vecf zero = {0};
        for (int p = 0; p < P; p += LANES_F) {
            const vecf cosine = joined(__builtin_convertvector(load(ck + p), halff),
                                       __builtin_convertvector(load(ck + p + LANES), halff));
            const maskf lit = cosine > zero; /* all ones where lit */
            const vecf ux = loadf(fx + p), uy = loadf(fy + p), uz = loadf(fz + p);
            const vecf along1 = (vecf)((maskf)(ux * u0 + uy * u1 + uz * u2) & lit),
                       along2 = (vecf)((maskf)(ux * w0 + uy * w1 + uz * w2) & lit);
            memcpy(cf + p, &cosine, sizeof(vecf));
            memcpy(g1 + p, &along1, sizeof(vecf));
            memcpy(g2 + p, &along2, sizeof(vecf));
        }
#else
        const double *nx = q->nx, *ny = q->ny, *nz = q->nz;
        const double u0 = t1[0], u1 = t1[1], u2 = t1[2], w0 = t2[0], w1 = t2[1], w2 = t2[2];
        const vec zero = {0};
        for (int p = 0; p < P; p += LANES) {
            vec ux = load(nx + p), uy = load(ny + p), uz = load(nz + p);
            vec cosine = load(ck + p);
            mask lit = cosine > zero; /* all ones where lit */
            halff rows[3] = {
                __builtin_convertvector(cosine, halff),
                __builtin_convertvector((vec)((mask)(ux * u0 + uy * u1 + uz * u2) & lit), halff),
                __builtin_convertvector((vec)((mask)(ux * w0 + uy * w1 + uz * w2) & lit), halff),
            };
            memcpy(cf + p, &rows[0], sizeof(halff));
            memcpy(g1 + p, &rows[1], sizeof(halff));
            memcpy(g2 + p, &rows[2], sizeof(halff));
        }
#endif
    }
    /* Products of G with every float row. */
    double tile[TILE * TILE];
    const int gt = q->g_rows / TILE, ft = q->f_rows / TILE;
    for (int ib = 0; ib < gt; ib++)
        for (int jb = ib; jb < ft; jb++) {
            tile_float(q->xf, stride, P, ib * TILE, jb * TILE, tile);
            for (int r = 0; r < TILE; r++)
                for (int c = 0; c < TILE; c++) {
                    q->ff[(ib * TILE + r) * q->f_rows + jb * TILE + c] = tile[r * TILE + c];
                    if (jb < gt)
                        q->ff[(jb * TILE + c) * q->f_rows + ib * TILE + r] = tile[r * TILE + c];
                }
        }
#define FF(i, j) q->ff[(i) * q->f_rows + (j)]
    const double *linear = at->linear;
    /* Angle gradient: G_i^T r_c = ka A_c G_i.1 + sum_j S_jc G_i.C_j - G_i.L_c, weighted by S. */
    for (int i = 0; i < n; i++) {
        const double *s = linear + 3 * (1 + i % N);
        double total = 0.0;
        for (int c = 0; c < 3; c++) {
            double r = ka * linear[c] * FF(i, FL0 + 3) - FF(i, FL0 + c);
            for (int j = 0; j < N; j++) r += linear[(1 + j) * 3 + c] * FF(i, FC0 + j);
            total += r * s[c];
        }
        at->gradient[i] = total;
    }
    /* Phi^T G (m, n), then Kaufman's matrix (G^T G - G^T Phi (Phi^T Phi)^-1 Phi^T G) o S S^T,
     * with only the held ambient removed (every radiance free). */
    double *kla = q->kla, *solved = q->solved;
    for (int i = 0; i < n; i++) {
        kla[i] = ka * FF(i, FL0 + 3);
        for (int j = 0; j < N; j++) kla[(1 + j) * n + i] = FF(i, FC0 + j);
    }
    /* (Phi^T G)^T (Phi^T Phi)^-1 (Phi^T G) = Y^T Y with Y = L^-1 Phi^T G (held ambient out). */
    const int hold = q->hold_ambient, size = m - hold;
    memcpy(solved, kla + hold * n, sizeof(double) * size * n);
    forward(q->factor, size, solved, n, n);
    double radiances[N * N]; /* s_k . s_l */
    for (int k = 0; k < N; k++) {
        const double *sk = linear + 3 * (1 + k);
        for (int l = 0; l < N; l++) {
            const double *sl = linear + 3 * (1 + l);
            radiances[k * N + l] = sk[0] * sl[0] + sk[1] * sl[1] + sk[2] * sl[2];
        }
    }
    /* A row at a time, in registers: G^T G - Y^T Y, times S S^T. */
    double *restrict h = at->hessian;
    for (int i = 0; i < n; i++) {
        double row[n];
        for (int j = 0; j < n; j++) row[j] = FF(i, j);
        for (int a = 0; a < size; a++) {
            const double *restrict y = solved + a * n;
            const double yi = y[i];
            for (int j = 0; j < n; j++) row[j] -= yi * y[j];
        }
        const double *restrict weight = radiances + (i % N) * N;
        for (int j = 0; j < n; j++) h[i * n + j] = row[j] * weight[j % N];
    }
#undef FF
}

/* Cost, linear part, gradient and matrix at at->directions (NaN where the linear solve fails). */
INLINE void evaluate_lights(Problem *q, Point *at, const int N) {
    evaluate_cost(q, at, N);
    if (isfinite(at->cost)) {
        evaluate_slopes(q, at, N);
    } else {
        for (int i = 0; i < 2 * N; i++) at->gradient[i] = NAN;
        for (int i = 0; i < 4 * N * N; i++) at->hessian[i] = NAN;
    }
}

static void evaluate(Problem *q, Point *at) {
    switch (q->n_lights) {
#define LIGHTS(count)                                                                          \
    case count:                                                                                \
        evaluate_lights(q, at, count);                                                         \
        return;
        LIGHTS(1) LIGHTS(2) LIGHTS(3) LIGHTS(4) LIGHTS(5) LIGHTS(6) LIGHTS(8)
#undef LIGHTS
    default:
        evaluate_lights(q, at, q->n_lights);
    }
}

/* varpro.rotate for one problem: exponential map by tangent steps (2, N). */
INLINE void rotate(Problem *q, const double *directions, const double *step, double *moved) {
    const int N = q->n_lights;
    for (int k = 0; k < N; k++) {
        /* The tangents of these directions are q's: evaluate_slopes made them there last. */
        const double *d = directions + 3 * k, *t1 = q->t1 + 3 * k, *t2 = q->t2 + 3 * k;
        double tangent[3], out[3];
        for (int i = 0; i < 3; i++) tangent[i] = step[k] * t1[i] + step[N + k] * t2[i];
        double angle = sqrt(tangent[0] * tangent[0] + tangent[1] * tangent[1] + tangent[2] * tangent[2]);
        if (angle > 1e-12) {
            double c = cos(angle), s = sin(angle) / angle;
            for (int i = 0; i < 3; i++) out[i] = c * d[i] + s * tangent[i];
        } else {
            for (int i = 0; i < 3; i++) out[i] = d[i] + tangent[i];
        }
        double inverse = 1.0 / sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2]);
        for (int i = 0; i < 3; i++) moved[3 * k + i] = out[i] * inverse;
    }
}

/* `size` doubles from *cursor, or NULL (and *overflow set) where that would pass `end`. */
static double *take(double **cursor, const double *end, size_t size, int *overflow) {
    double *start = *cursor;
    if (*overflow || size > (size_t)(end - start)) {
        *overflow = 1;
        return NULL;
    }
    *cursor = start + size;
    return start;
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

/* Lay out one call's working memory in a single zeroed block. The size is computed first
 * and every piece taken from it is checked against the end (a layout that outgrew its count
 * is a bug here: LF_WORKSPACE, before anything is written). Returns LF_OK, LF_NO_MEMORY or
 * LF_WORKSPACE; w->memory is to be freed only after LF_OK. */
static int open_workspace(Workspace *w, int N, int P, const double *normals,
                          const double *targets, double ka, int hold_ambient) {
    const int m = 1 + N, n = 2 * N;
    const int padded = (P + LANES_F - 1) / LANES_F * LANES_F;
    const int c_rows = (N + TILE - 1) / TILE * TILE, g_rows = (2 * N + TILE - 1) / TILE * TILE;
    const int d_rows = 4 + c_rows, f_rows = g_rows + c_rows + 4;
    const size_t doubles = 3 * (size_t)padded + 3 * (size_t)padded / 2 + (size_t)d_rows * padded
                           + ((size_t)f_rows * padded + 1) / 2
                           + (size_t)d_rows * d_rows + (size_t)g_rows * f_rows
                           + 6 * (size_t)N + 4 * (size_t)m * m + 6 * (size_t)m
                           + 2 * (size_t)m * n
                           + 2 * (3 * (size_t)N + 3 * (size_t)m + (size_t)n * n + n)
                           + (size_t)n * n + 3 * (size_t)n;
    w->memory = (double *)calloc(doubles, sizeof(double)); /* loads are unaligned (memcpy) */
    if (!w->memory) return LF_NO_MEMORY;
    double *cursor = w->memory;
    const double *const end = w->memory + doubles;
    int overflow = 0;
    /* The next `size` doubles; past the end, the flag is raised and nothing handed out. */
#define TAKE(size) take(&cursor, end, (size_t)(size), &overflow)
    Problem *q = &w->q;
    q->n_lights = N; q->n_points = P; q->ka = ka;
    q->hold_ambient = hold_ambient;
    q->padded = padded;
    q->d_rows = d_rows; q->f_rows = f_rows; q->g_rows = g_rows; q->c_rows = c_rows;
    q->xd = TAKE((size_t)d_rows * padded);
    double *nx = TAKE(padded), *ny = TAKE(padded), *nz = TAKE(padded);
    float *fx = (float *)TAKE(padded / 2), *fy = (float *)TAKE(padded / 2),
          *fz = (float *)TAKE(padded / 2); /* padded is even (a multiple of LANES_F) */
    q->xf = (float *)TAKE(((size_t)f_rows * padded + 1) / 2);
    q->nx = nx; q->ny = ny; q->nz = nz;
    q->fx = fx; q->fy = fy; q->fz = fz;
    q->dd = TAKE((size_t)d_rows * d_rows);
    q->ff = TAKE((size_t)g_rows * f_rows);
    q->t1 = TAKE(3 * N); q->t2 = TAKE(3 * N);
    q->gram = TAKE(m * m); q->factor = TAKE(m * m); q->work = TAKE(m * m);
    q->lower = TAKE(m * m);
    q->rhs = TAKE(3 * m); q->first = TAKE(3 * m);
    q->kla = TAKE(m * n); q->solved = TAKE(m * n);
    Point *points[2] = {&w->here, &w->trial};
    for (int i = 0; i < 2; i++) {
        points[i]->directions = TAKE(3 * N); points[i]->linear = TAKE(3 * m);
        points[i]->hessian = TAKE(n * n); points[i]->gradient = TAKE(n);
    }
    w->system = TAKE(n * n); w->scale = TAKE(n); w->step = TAKE(n); w->column = TAKE(n);
#undef TAKE
    if (overflow) {
        free(w->memory);
        w->memory = NULL;
        return LF_WORKSPACE;
    }
    const int ones_f = g_rows + c_rows + 3;
    for (int p = 0; p < P; p++) {
        nx[p] = normals[3 * p]; ny[p] = normals[3 * p + 1]; nz[p] = normals[3 * p + 2];
        fx[p] = (float)nx[p]; fy[p] = (float)ny[p]; fz[p] = (float)nz[p];
        q->xd[3 * (size_t)padded + p] = 1.0; /* the ones rows; zero past P */
        q->xf[ones_f * (size_t)padded + p] = 1.0f;
    }
    w->loaded = -1;
    w->targets = targets;
    return LF_OK;
}

/* Make target row `row` (P, 3) the current problem's: its rows of X, the products of its [L, 1]
 * rows (the same for every direction) and its exact-fit goal. */
static void load_target(Workspace *w, int64_t row, double tolerance) {
    if (row == w->loaded) return;
    Problem *q = &w->q;
    const int P = q->n_points, stride = q->padded;
    const double *t = w->targets + (size_t)row * P * 3;
    double squares = 0.0;
    for (int c = 0; c < 3; c++) {
        double *l = q->xd + (size_t)c * stride;
        float *lf = q->xf + (size_t)(q->g_rows + q->c_rows + c) * stride;
        for (int p = 0; p < P; p++) {
            l[p] = t[3 * p + c];
            lf[p] = (float)l[p];
            squares += l[p] * l[p];
        }
    }
    double tile[TILE * TILE];
    tile_double(q->xd, (size_t)stride, stride, 0, 0, tile);
    put_tile(tile, 0, 0, q->dd, q->d_rows);
    q->goal = 0.5 * tolerance * tolerance * squares;
    w->loaded = row;
}

/* The problems of lf_run_lm, one after another; N a parameter as in evaluate_lights. */
INLINE void solve_problems(Workspace *w, int64_t count, const int64_t *which, int32_t until,
                           double tolerance, const Damping *lm, double *directions,
                           double *linear, double *cost, double *damping, int64_t *iterations,
                           uint8_t *converged, const int N) {
    const int m = 1 + N, n = 2 * N;
    Problem *q = &w->q;
    Point here = w->here, trial = w->trial;
    double *system = w->system, *scale = w->scale, *step = w->step, *column = w->column;

    for (int64_t b = 0; b < count; b++) {
        load_target(w, which[b], tolerance);
        memcpy(here.directions, directions + (size_t)b * 3 * N, sizeof(double) * 3 * N);
        evaluate_lights(q, &here, N);
        double lambda = damping[b];
        int64_t done = iterations[b];
        int is_converged = 0;
        while (!is_converged && done < until) {
            /* The damped, Jacobi-scaled system (driver.step / jacobi_scale). */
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
            solve_positive(system, n, column);
            int finite = 1;
            for (int i = 0; i < n; i++) {
                step[i] = -scale[i] * column[i];
                if (!isfinite(step[i])) finite = 0;
            }
            if (finite) {
                rotate(q, here.directions, step, trial.directions);
                evaluate_cost(q, &trial, N); /* the slopes only if it is kept (below) */
                finite = isfinite(trial.cost);
            }
            /* driver.decide (a problem here is never converged on entry: the loop stops) */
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
                             && lambda <= lm->converged;
            double new_lambda = accept ? fmax(lambda * lm->down, lm->min)
                                       : fmin(lambda * lm->up, lm->max);
            if (accept) {
                Point swap = here;
                here = trial;
                trial = swap;
            }
            lambda = new_lambda;
            done += 1;
            is_converged = (accept && small_gain) || (!accept && negligible)
                           || here.cost <= q->goal || lambda >= lm->max;
            if (accept && !is_converged && done < until) evaluate_slopes(q, &here, N);
        }
        memcpy(directions + (size_t)b * 3 * N, here.directions, sizeof(double) * 3 * N);
        memcpy(linear + (size_t)b * 3 * m, here.linear, sizeof(double) * 3 * m);
        cost[b] = here.cost;
        damping[b] = lambda;
        iterations[b] = done;
        converged[b] = (uint8_t)is_converged;
    }
}

/* Whether the sizes of a problem batch are ones this file handles (the caller validates
 * everything first; this is the last guard before any pointer is followed). */
static int bad_sizes(int64_t count, int32_t n_lights, int32_t n_points, int64_t n_targets) {
    return count < 0 || n_lights < 1 || n_lights > LF_MAX_LIGHTS || n_points < 1
           || n_targets < 0 || (count > 0 && n_targets < 1);
}

/* Whether every problem's target row is one of the n_targets. */
static int bad_rows(int64_t count, const int64_t *which, int64_t n_targets) {
    for (int64_t b = 0; b < count; b++)
        if (which[b] < 0 || which[b] >= n_targets) return 1;
    return 0;
}

/* Levenberg-Marquardt on a batch of problems: evaluate at the start directions, then iterate
 * until each has converged or run `until` iterations in all (its `iterations` count included).
 *
 * normals (P, 3); targets (T, P, 3); which (count,): the target row of each problem;
 * lm: the driver's 6 constants (Constants' field order; the first is not used here);
 * directions (count, N, 3) in (start) and out; linear (count, 1 + N, 3), cost (count,) and
 * converged (count,) out; damping (count,) and iterations (count,) in and out.
 * Returns LF_OK, LF_BAD_ARGUMENT (sizes, rows, constants), LF_NO_MEMORY or LF_WORKSPACE. */
int lf_run_lm(int64_t count, int32_t n_lights, int32_t n_points, int64_t n_targets,
              const double *normals, const double *targets, const int64_t *which, double ka,
              int32_t hold_ambient, int32_t until, double tolerance, const double *lm,
              double *directions, double *linear, double *cost, double *damping,
              int64_t *iterations, uint8_t *converged) {
    if (bad_sizes(count, n_lights, n_points, n_targets) || until < 0 || !isfinite(ka)
        || !isfinite(tolerance) || !lm)
        return LF_BAD_ARGUMENT;
    /* The damping moves down towards min, up towards max, and a small gain counts only at or
     * below `converged`: anything else would never stop or never move. */
    const Damping damping_rule = {lm[1], lm[2], lm[3], lm[4], lm[5]};
    if (!(damping_rule.down > 0.0 && damping_rule.down < 1.0 && damping_rule.up > 1.0
          && damping_rule.min > 0.0 && damping_rule.min < damping_rule.max
          && isfinite(damping_rule.up) && isfinite(damping_rule.max)
          && damping_rule.converged >= 0.0))
        return LF_BAD_ARGUMENT;
    if (count == 0) return LF_OK;
    if (bad_rows(count, which, n_targets)) return LF_BAD_ARGUMENT;
    Workspace w;
    int status = open_workspace(&w, n_lights, n_points, normals, targets, ka, hold_ambient);
    if (status != LF_OK) return status;
    switch (n_lights) {
#define LIGHTS(lights)                                                                         \
    case lights:                                                                               \
        solve_problems(&w, count, which, until, tolerance, &damping_rule, directions, linear,  \
                       cost, damping, iterations, converged, lights);                          \
        break;
        LIGHTS(1) LIGHTS(2) LIGHTS(3) LIGHTS(4) LIGHTS(5) LIGHTS(6) LIGHTS(8)
#undef LIGHTS
    default:
        solve_problems(&w, count, which, until, tolerance, &damping_rule, directions, linear,
                       cost, damping, iterations, converged, n_lights);
    }
    free(w.memory);
    return LF_OK;
}

/* The linearisation at given directions, one per problem (varpro.Projected.linearize): linear
 * (count, 1 + N, 3), cost (count,), gradient (count, 2N) and Gauss-Newton matrix (count, 2N,
 * 2N) at directions (count, N, 3); layout and statuses as lf_run_lm. */
int lf_linearize(int64_t count, int32_t n_lights, int32_t n_points, int64_t n_targets,
                 const double *normals, const double *targets, const int64_t *which, double ka,
                 int32_t hold_ambient, const double *directions, double *linear, double *cost,
                 double *gradient, double *hessian) {
    if (bad_sizes(count, n_lights, n_points, n_targets) || !isfinite(ka))
        return LF_BAD_ARGUMENT;
    if (count == 0) return LF_OK;
    if (bad_rows(count, which, n_targets)) return LF_BAD_ARGUMENT;
    const int N = n_lights, m = 1 + N, n = 2 * N;
    Workspace w;
    int status = open_workspace(&w, N, n_points, normals, targets, ka, hold_ambient);
    if (status != LF_OK) return status;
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
    return LF_OK;
}

/* The first index of the largest of x (length a multiple of LANES_F; NaN never the largest,
 * 0 where all are -inf or NaN): every lane keeps its largest and where it first saw it. */
static int first_largest(const float *x, int length) {
    vecf top, value;
    maskf where, index;
    for (int l = 0; l < LANES_F; l++) {
        top[l] = -INFINITY;
        where[l] = index[l] = l;
    }
    const maskf lanes = index - index + LANES_F;
    for (int q = 0; q < length; q += LANES_F) {
        value = loadf(x + q);
        maskf larger = value > top;
        top = (vecf)(((maskf)value & larger) | ((maskf)top & ~larger));
        where = (index & larger) | (where & ~larger);
        index += lanes;
    }
    float best = -INFINITY;
    int first = 0;
    for (int l = 0; l < LANES_F; l++) {
        if (top[l] > best || (top[l] == best && where[l] < first)) {
            best = top[l];
            first = where[l];
        }
    }
    return first;
}

/* The first lobes of starts.start_directions: for each of `count` panoramas, `n_starts` times
 * the best lobe by its score (first_scores (count, Q), float), every lobe near it (near (Q, Q),
 * bytes) then ruled out; all ruled out, the first lobe wins (starts repeat, harmlessly).
 * chosen (count, n_starts) out. Returns LF_OK, LF_BAD_ARGUMENT or LF_NO_MEMORY. */
int lf_first_lobes(int64_t count, int32_t n_starts, int32_t n_lobes, const float *first_scores,
                   const uint8_t *near, int64_t *chosen) {
    if (count < 0 || n_starts < 0 || n_lobes < 1 || n_lobes > INT32_MAX - LANES_F)
        return LF_BAD_ARGUMENT;
    const int Q = n_lobes, padded = (Q + LANES_F - 1) / LANES_F * LANES_F;
    float *scores = (float *)malloc(sizeof(float) * (size_t)padded);
    if (!scores) return LF_NO_MEMORY;
    for (int q = Q; q < padded; q++) scores[q] = -INFINITY;
    for (int64_t b = 0; b < count; b++) {
        memcpy(scores, first_scores + (size_t)b * Q, sizeof(float) * Q);
        for (int s = 0; s < n_starts; s++) {
            const int best = first_largest(scores, padded);
            chosen[(size_t)b * n_starts + s] = best;
            const uint8_t *rule = near + (size_t)best * Q;
            for (int q = 0; q < Q; q++) scores[q] = rule[q] ? -INFINITY : scores[q];
        }
    }
    free(scores);
    return LF_OK;
}

/* The greedy steps of starts.start_directions: every further light of each start, from tables of
 * the start dictionary (Q lobes on the P screening normals) instead of the targets.
 *
 * count starts; panorama (count,): the target of each; chosen (count, N) holds each start's
 * first lobe in column 0 and receives the others. Scores are float, as in the torch version
 * (its float32 tables: 1.6 MB for Q = 642, where double ones would not stay in cache). Tables: lobe_gram (Q, Q) lobes^T lobes,
 * lobe_sums (Q,), lobe_scores (Q, Q) and ambient_scores (Q,) (scores of each column against the
 * centred, normalised basis); per panorama: target_lobes (B, Q) lobes^T lum, target_sums (B,)
 * and target_scores (B, Q). The refit of [ambient, chosen lobes] to the luminance is
 * solver.linalg.ridge_least_squares (ridge 1e-6 times the mean diagonal, clipped at zero).
 * n_panoramas: B, the rows of the per-panorama arrays (panorama indexes them).
 * Returns LF_OK, LF_BAD_ARGUMENT (sizes, a panorama or first lobe out of range) or
 * LF_NO_MEMORY. */
int lf_greedy_lobes(int64_t count, int32_t n_lights, int32_t n_lobes, int32_t n_points,
                    int64_t n_panoramas, double ka, int32_t with_ambient,
                    const int64_t *panorama, const double *lobe_gram, const double *lobe_sums,
                    const float *lobe_scores, const float *ambient_scores,
                    const double *target_lobes, const double *target_sums,
                    const float *target_scores, int64_t *chosen) {
    if (count < 0 || n_lights < 1 || n_lights > LF_MAX_LIGHTS || n_lobes < 1
        || n_lobes > INT32_MAX - LANES_F || n_points < 1 || n_panoramas < 0 || !isfinite(ka))
        return LF_BAD_ARGUMENT;
    for (int64_t s = 0; s < count; s++)
        if (panorama[s] < 0 || panorama[s] >= n_panoramas || chosen[(size_t)s * n_lights] < 0
            || chosen[(size_t)s * n_lights] >= n_lobes)
            return LF_BAD_ARGUMENT;
    const int N = n_lights, Q = n_lobes, a = with_ambient ? 1 : 0, most = a + N;
    const int padded = (Q + LANES_F - 1) / LANES_F * LANES_F;
    double *memory = (double *)malloc(
        sizeof(double) * ((size_t)padded / 2 + 3 * (size_t)most * most + 2 * most));
    if (!memory) return LF_NO_MEMORY;
    float *restrict scores = (float *)memory;
    double *gram = memory + padded / 2, *work = gram + most * most,
           *column = work + most * most, *rhs = column + most * most, *coeff = rhs + most;
    for (int q = Q; q < padded; q++) scores[q] = -INFINITY; /* never the best */
    for (int64_t s = 0; s < count; s++) {
        const int64_t b = panorama[s];
        int64_t *lights = chosen + (size_t)s * N;
        for (int k = 1; k < N; k++) {
            /* Ridge least squares on the columns [ka 1, lobes of lights 0..k-1]; the Gram
             * matrix (leading dimension `most`) gains one row and column a step. */
            const int size = a + k;
            for (int i = k == 1 ? 0 : size - 1; i < size; i++) {
                int64_t ci = i < a ? -1 : lights[i - a];
                rhs[i] = ci < 0 ? ka * target_sums[b] : target_lobes[(size_t)b * Q + ci];
                for (int j = 0; j <= i; j++) {
                    int64_t cj = j < a ? -1 : lights[j - a];
                    double g;
                    if (ci < 0 && cj < 0) g = ka * ka * n_points;
                    else if (ci < 0) g = ka * lobe_sums[cj];
                    else if (cj < 0) g = ka * lobe_sums[ci];
                    else g = lobe_gram[(size_t)ci * Q + cj];
                    gram[i * most + j] = gram[j * most + i] = g;
                }
            }
            double ridge = 0.0;
            for (int i = 0; i < size; i++) ridge += gram[i * most + i];
            ridge = 1e-6 * fmax(ridge / size, 1e-30);
            for (int i = 0; i < size; i++)
                for (int j = 0; j < size; j++)
                    work[i * size + j] = gram[i * most + j] + (i == j ? ridge : 0.0);
            sweep_inverse(work, size, column);
            for (int i = 0; i < size; i++) {
                double total = 0.0;
                for (int j = 0; j < size; j++) total += work[i * size + j] * rhs[j];
                coeff[i] = total < 0.0 ? 0.0 : total;
            }
            /* Scores against what the refit leaves unexplained; the best unchosen lobe wins. */
            const float *restrict base = target_scores + (size_t)b * Q;
            const float ambient = a ? (float)coeff[0] : 0.0f;
            for (int q = 0; q < Q; q++) scores[q] = base[q] - ambient * ambient_scores[q];
            for (int j = 0; j < k; j++) {
                const float *restrict row = lobe_scores + (size_t)lights[j] * Q;
                const float c = (float)coeff[a + j];
                for (int q = 0; q < Q; q++) scores[q] -= c * row[q];
            }
            for (int j = 0; j < k; j++) scores[lights[j]] = -INFINITY;
            lights[k] = first_largest(scores, padded);
        }
    }
    free(memory);
    return LF_OK;
}
