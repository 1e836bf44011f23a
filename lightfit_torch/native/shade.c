/* The search's judge (lightfit_torch/solver/search.py, _judged; dense.dense_squared_error) in
 * C: the squared error, on a set of normals, of the shading of ambient + N directional lights
 * against a panorama's true probe radiance, for many lights at once. The torch version is the
 * definition; tests/test_native.py checks this against it. Why a second copy: in torch each
 * chunk of refined starts is a (count, N, D) cosine table and two more of its size in double
 * precision, fresh memory each time; at 4 lights that was a third of a fit's time.
 *
 *     error = sum over normals p and channels c of (ka A_c + sum_k S_kc max(0, n_p . d_k)
 *             - L_pc)^2
 *
 * Four normals at a time, one in each lane of a vector (the normals and targets by component,
 * so that four consecutive normals' are one load), the lights' constants broadcast once per
 * problem; a normal's residual is made as alone (the same operations in the same order), and
 * the squares are summed per lane, then across the lanes and the last P mod 4 normals.
 *
 * Layout: normals (3, P) by component, targets (T, 3, P) by channel, which (count) the targets
 * of each problem, linear (count, 1 + N, 3) the ambient then each light's radiance, directions
 * (count, N, 3), out (count); all float64, row-major and contiguous. which's entries and N
 * (at most LF_MAX_LIGHTS, the stack scratch) are checked here.
 */
#include <stdint.h>
#include <string.h>

#define LF_OK 0
#define LF_BAD_ARGUMENT -2

#ifndef LF_MAX_LIGHTS
#error "LF_MAX_LIGHTS is undefined: build with -DLF_MAX_LIGHTS=<lightfit_torch.limits.MAX_LIGHTS>"
#endif

typedef double lanes __attribute__((vector_size(4 * sizeof(double))));
typedef int64_t lane_mask __attribute__((vector_size(4 * sizeof(double))));

/* Four consecutive doubles from memory aligned to a double only. */
static inline lanes load(const double *p) {
    lanes v;
    memcpy(&v, p, sizeof(v));
    return v;
}

/* max(0, c) per lane, 0 where c is NaN (as c > 0 ? c : 0). */
static inline lanes lit(lanes c) {
    const lanes zero = {0.0, 0.0, 0.0, 0.0};
    return (lanes)((lane_mask)c & (lane_mask)(c > zero));
}

int lf_shade_errors(int64_t count, int32_t n_points, int32_t n_lights, int64_t n_targets,
                    const double *normals, const double *targets, const int64_t *which,
                    const double *linear, const double *directions, double ka, double *out) {
    if (count < 0 || n_points < 1 || n_lights < 0 || n_lights > LF_MAX_LIGHTS || n_targets < 1)
        return LF_BAD_ARGUMENT;
    for (int64_t i = 0; i < count; i++)
        if (which[i] < 0 || which[i] >= n_targets) return LF_BAD_ARGUMENT;
    const double *nx = normals, *ny = normals + n_points, *nz = normals + 2 * (int64_t)n_points;
    const int32_t whole = n_points - n_points % 4;
    lanes light[6 * LF_MAX_LIGHTS]; /* per light d_k, then S_k, each component broadcast */
    for (int64_t i = 0; i < count; i++) {
        const double *l = linear + i * 3 * (int64_t)(1 + n_lights);
        const double *d = directions + i * 3 * (int64_t)n_lights;
        const double *t0 = targets + which[i] * 3 * (int64_t)n_points, *t1 = t0 + n_points,
                     *t2 = t1 + n_points;
        const double a0 = ka * l[0], a1 = ka * l[1], a2 = ka * l[2];
        for (int32_t k = 0; k < n_lights; k++)
            for (int j = 0; j < 3; j++) {
                const lanes direction = {d[3 * k + j], d[3 * k + j], d[3 * k + j], d[3 * k + j]};
                const double s = l[3 + 3 * k + j];
                const lanes radiance = {s, s, s, s};
                light[6 * k + j] = direction, light[6 * k + 3 + j] = radiance;
            }
        lanes squares = {0.0, 0.0, 0.0, 0.0};
        for (int32_t p = 0; p < whole; p += 4) {
            const lanes x = load(nx + p), y = load(ny + p), z = load(nz + p);
            lanes r0 = {a0, a0, a0, a0}, r1 = {a1, a1, a1, a1}, r2 = {a2, a2, a2, a2};
            for (int32_t k = 0; k < n_lights; k++) {
                const lanes *g = light + 6 * k;
                const lanes c = lit(x * g[0] + y * g[1] + z * g[2]);
                r0 += c * g[3], r1 += c * g[4], r2 += c * g[5];
            }
            r0 -= load(t0 + p), r1 -= load(t1 + p), r2 -= load(t2 + p);
            squares += r0 * r0 + r1 * r1 + r2 * r2;
        }
        double sum = (squares[0] + squares[1]) + (squares[2] + squares[3]);
        for (int32_t p = whole; p < n_points; p++) {
            double r0 = a0, r1 = a1, r2 = a2;
            for (int32_t k = 0; k < n_lights; k++) {
                const double c = nx[p] * d[3 * k] + ny[p] * d[3 * k + 1] + nz[p] * d[3 * k + 2];
                const double on = c > 0.0 ? c : 0.0;
                r0 += on * l[3 + 3 * k], r1 += on * l[4 + 3 * k], r2 += on * l[5 + 3 * k];
            }
            r0 -= t0[p], r1 -= t1[p], r2 -= t2[p];
            sum += r0 * r0 + r1 * r1 + r2 * r2;
        }
        out[i] = sum;
    }
    return LF_OK;
}
