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
 * Layout: normals (P, 3), targets (T, P, 3), which (count) the targets of each problem,
 * linear (count, 1 + N, 3) the ambient then each light's radiance, directions (count, N, 3),
 * out (count); all float64, row-major and contiguous. which's entries are checked here.
 */
#include <stdint.h>

#define LF_OK 0
#define LF_BAD_ARGUMENT -2

int lf_shade_errors(int64_t count, int32_t n_points, int32_t n_lights, int64_t n_targets,
                    const double *normals, const double *targets, const int64_t *which,
                    const double *linear, const double *directions, double ka, double *out) {
    if (count < 0 || n_points < 1 || n_lights < 0 || n_targets < 1) return LF_BAD_ARGUMENT;
    for (int64_t i = 0; i < count; i++)
        if (which[i] < 0 || which[i] >= n_targets) return LF_BAD_ARGUMENT;
    for (int64_t i = 0; i < count; i++) {
        const double *l = linear + i * 3 * (int64_t)(1 + n_lights);
        const double *d = directions + i * 3 * (int64_t)n_lights;
        const double *t = targets + which[i] * 3 * (int64_t)n_points;
        const double a0 = ka * l[0], a1 = ka * l[1], a2 = ka * l[2];
        double sum = 0.0;
        for (int32_t p = 0; p < n_points; p++) {
            const double *n = normals + 3 * p;
            double r0 = a0, r1 = a1, r2 = a2;
            for (int32_t k = 0; k < n_lights; k++) {
                const double c = n[0] * d[3 * k] + n[1] * d[3 * k + 1] + n[2] * d[3 * k + 2];
                const double lit = c > 0.0 ? c : 0.0;
                r0 += lit * l[3 + 3 * k], r1 += lit * l[4 + 3 * k], r2 += lit * l[5 + 3 * k];
            }
            r0 -= t[3 * p], r1 -= t[3 * p + 1], r2 -= t[3 * p + 2];
            sum += r0 * r0 + r1 * r1 + r2 * r2;
        }
        out[i] = sum;
    }
    return LF_OK;
}
