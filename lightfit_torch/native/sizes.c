/* The paper's mode's light sizes (lightfit_torch/split.py, sketch_sizes and sizes_of) in C:
 * the same rule, step by step, on a panorama's sketch. The NumPy version is the definition;
 * tests/test_split.py checks this against it. Why a second copy: a light's rule is a few dozen
 * small array operations on a few thousand pixels, and in NumPy their per-call cost made the
 * sizes the largest part of a fit's work per file (3.5 ms of CPU at 4 lights, 8 at 8).
 *
 * For each light d, in order (split.sketch_sizes says why each step):
 *   reach   the pixels p with g_p . d >= reach_cos (g: the sketch's pixel directions), in
 *           row-major order; rows whose polar angle is too far from d's for any pixel of them
 *           to reach are skipped (cos(angle) <= cos(polar difference));
 *   level   the lower median of the reach's values l_p with g_p . d >= near_cos;
 *   bright  the reach's pixels with l_p >= contrast level and l_p >= floor mean;
 *   groups  their touching groups (8 neighbours; across the seam; through a pole, the same row
 *           half a turn round), labelled in the order of their first pixel;
 *   sources the groups with share >= min_share total and diameter <= max_diameter, where per
 *           group share = sum s, s = max(l - level, 0) omega, centre = sum s g normalised,
 *           E = sum s (acos(g . centre)^2 + omega / 2 pi) / share, radius = sqrt(2 E).
 * The sources of every light form one table. A light takes the first source c with
 * d . c >= cos(max(its angle / 2, 1 degree)). Each other light is as wide as the light it
 * stands for: over every pixel, nearest light by cosine (the first of equals), per light the
 * sums of w max(cos, 0) and w max(cos, 0) acos(cos)^2 (w = l omega), radius sqrt(2 E) at most
 * pi / 2.
 *
 * Sums are in pixel order, as NumPy's bincount, but for the nearest pass's (by row, each row's
 * in vector lanes); the results agree with the NumPy version to rounding (the selections are
 * made on the same double-precision cosines).
 *
 * Layout: lum (H W) float64, grid (3, H W) float64 the pixel directions by component (x, then
 * y, then z: the loops over pixels read whole vectors), omega (H) the solid angle of a pixel
 * of each row, directions (N, 3), out (N, 4): angle_deg, solid_angle_sr, clipped (0),
 * source (its row in the table, or -1).
 */
#define _POSIX_C_SOURCE 200112L
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define LF_OK 0
#define LF_NO_MEMORY -1
#define LF_BAD_ARGUMENT -2

static const double PI = 3.14159265358979323846;

/* The k-th smallest of a[0..n) (a reordered), as NumPy's partition gives it. */
static double select_kth(double *a, int64_t n, int64_t k) {
    int64_t lo = 0, hi = n - 1;
    while (lo < hi) {
        const double pivot = a[lo + (hi - lo) / 2];
        int64_t i = lo, j = hi;
        while (i <= j) {
            while (a[i] < pivot) i++;
            while (a[j] > pivot) j--;
            if (i <= j) {
                const double t = a[i];
                a[i] = a[j], a[j] = t;
                i++, j--;
            }
        }
        if (k <= j) hi = j;
        else if (k >= i) lo = i;
        else return a[k];
    }
    return a[k];
}

static int32_t find(int32_t *parent, int32_t i) {
    while (parent[i] != i) {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    return i;
}

/* Index of value in the ascending pixel[0..n), or -1. */
static int32_t search(const int32_t *pixel, int32_t n, int32_t value) {
    int32_t lo = 0, hi = n;
    while (lo < hi) {
        const int32_t mid = lo + (hi - lo) / 2;
        if (pixel[mid] < value) lo = mid + 1;
        else hi = mid;
    }
    return lo < n && pixel[lo] == value ? lo : -1;
}

/* y = acos(x) (x clamped to [-1, 1]), n of them, branch free so that the loop vectorises
 * (ternaries, not fmin / fmax, whose NaN rule does not), to about an ulp: fdlibm's rational
 * approximation of asin (|x| <= 1/2: acos x = pi/2 - asin x; beyond: acos |x| =
 * 2 asin sqrt((1 - |x|) / 2), and pi less that for x < 0). */
static void acos_all(int32_t n, const double *restrict xs, double *restrict y) {
    const double p0 = 1.66666666666666657415e-01, p1 = -3.25565818622400915405e-01,
                 p2 = 2.01212532134862925881e-01, p3 = -4.00555345006794114027e-02,
                 p4 = 7.91534994289814532176e-04, p5 = 3.47933107596021167570e-05,
                 q1 = -2.40339491173441421878e+00, q2 = 2.02094576023350569471e+00,
                 q3 = -6.88283971605453293030e-01, q4 = 7.70381505559019352791e-02;
    for (int32_t i = 0; i < n; i++) {
        double x = xs[i];
        x = x > 1.0 ? 1.0 : x;
        x = x < -1.0 ? -1.0 : x;
        const double a = fabs(x);
        const double z = a > 0.5 ? 0.5 * (1.0 - a) : x * x;
        const double r = z * (p0 + z * (p1 + z * (p2 + z * (p3 + z * (p4 + z * p5))))) /
                         (1.0 + z * (q1 + z * (q2 + z * (q3 + z * q4))));
        const double s = sqrt(z);
        const double tail = 2.0 * (s + s * r);
        const double far = x < 0.0 ? PI - tail : tail;
        y[i] = a > 0.5 ? far : PI / 2 - (x + x * r);
    }
}

/* Four pixels' doubles, and their lights' indices (the same lanes). */
typedef double quad __attribute__((vector_size(4 * sizeof(double))));
typedef int64_t quad_index __attribute__((vector_size(4 * sizeof(double))));

/* For each of n pixels (directions by component gx, gy, gz), the first of the lights nearest it
 * (the largest cosine) and that cosine: four pixels at a time, every light in registers (light
 * by light over memory, the loop had waited on its loads and stores). */
static void nearest_row(int32_t n, const double *restrict gx, const double *restrict gy,
                        const double *restrict gz, int32_t n_lights,
                        const double *restrict directions, double *restrict most,
                        int32_t *restrict best) {
    int32_t c = 0;
    for (; c + 4 <= n; c += 4) {
        quad x, y, z;
        memcpy(&x, gx + c, sizeof x), memcpy(&y, gy + c, sizeof y), memcpy(&z, gz + c, sizeof z);
        quad top = x * directions[0] + y * directions[1] + z * directions[2];
        quad_index which = {0, 0, 0, 0};
        for (int32_t i = 1; i < n_lights; i++) {
            const double *d = directions + 3 * i;
            const quad cos_ = x * d[0] + y * d[1] + z * d[2];
            const quad_index nearer = cos_ > top, light = {i, i, i, i};
            top = (quad)(((quad_index)cos_ & nearer) | ((quad_index)top & ~nearer));
            which = (light & nearer) | (which & ~nearer);
        }
        memcpy(most + c, &top, sizeof top);
        for (int k = 0; k < 4; k++) best[c + k] = (int32_t)which[k];
    }
    for (; c < n; c++) {
        double top = gx[c] * directions[0] + gy[c] * directions[1] + gz[c] * directions[2];
        int32_t which = 0;
        for (int32_t i = 1; i < n_lights; i++) {
            const double *d = directions + 3 * i;
            const double cos_ = gx[c] * d[0] + gy[c] * d[1] + gz[c] * d[2];
            if (cos_ > top) top = cos_, which = i;
        }
        most[c] = top, best[c] = which;
    }
}

typedef struct {
    double x, y, z, angle_deg, solid_angle;
} source_row;

int lf_sketch_sizes(int32_t height, int32_t width, const double *lum, const double *grid,
                    const double *omega, double total, int32_t n_lights,
                    const double *directions, double contrast, double floor_, double min_share,
                    double max_diameter, double reach_cos, double near_cos, double *out) {
    if (height < 1 || width < 2 || width % 2 || n_lights < 0 || !(total >= 0.0))
        return LF_BAD_ARGUMENT;
    const int64_t pixels = (int64_t)height * width;
    if (pixels > INT32_MAX) return LF_BAD_ARGUMENT;
    /* Per light: the reach's pixels, values and cosines, the values around, the bright
     * pixels, their parents and labels, and per group five sums; a row's cosines. */
    const size_t n = (size_t)pixels;
    char *memory = malloc(n * (4 * sizeof(int32_t) + 8 * sizeof(double)) +
                          sizeof(double) * (2 * ((size_t)n_lights + 1) + (size_t)width));
    if (!memory) return LF_NO_MEMORY;
    int32_t *reach = (int32_t *)memory, *bright = reach + n, *parent = bright + n;
    int32_t *label = parent + n;
    double *value = (double *)(label + n), *cosine = value + n, *around = cosine + n;
    double *share = around + n, *ax = share + n, *ay = ax + n, *az = ay + n, *spread = az + n;
    double *sums = spread + n, *moments = sums + n_lights; /* the nearest pass's, per light */
    double *row_cos = moments + n_lights;
    const double *gx = grid, *gy = grid + n, *gz = grid + 2 * n;
    source_row *rows = NULL;
    int64_t n_rows = 0, room = 0;
    int status = LF_OK;
    const double mean = total / (4.0 * PI);
    const double reach_angle = acos(reach_cos);
    for (int32_t i = 0; i < n_lights && total > 0.0; i++) {
        const double *d = directions + 3 * i;
        const double polar = acos(fmin(1.0, fmax(-1.0, d[1])));
        int32_t count = 0, any = 0;
        for (int32_t r = 0; r < height; r++) {
            const int64_t first = (int64_t)r * width;
            const double row_polar = acos(fmin(1.0, fmax(-1.0, gy[first])));
            if (fabs(row_polar - polar) > reach_angle + 1e-9) continue;
            for (int32_t c = 0; c < width; c++) /* vectorises; the selection below does not */
                row_cos[c] = gx[first + c] * d[0] + gy[first + c] * d[1] + gz[first + c] * d[2];
            for (int32_t c = 0; c < width; c++) {
                if (row_cos[c] >= reach_cos) {
                    const int32_t p = (int32_t)first + c;
                    reach[count] = p, value[count] = lum[p], cosine[count] = row_cos[c];
                    any |= lum[p] >= floor_ * mean;
                    count++;
                }
            }
        }
        if (!any) continue;
        int64_t n_around = 0;
        for (int32_t k = 0; k < count; k++)
            if (cosine[k] >= near_cos) around[n_around++] = value[k];
        if (!n_around) continue;
        const double level = select_kth(around, n_around, (n_around - 1) / 2);
        int32_t m = 0;
        for (int32_t k = 0; k < count; k++)
            if (value[k] >= contrast * level && value[k] >= floor_ * mean) bright[m++] = reach[k];
        if (!m) continue;
        for (int32_t k = 0; k < m; k++) parent[k] = k;
        for (int32_t k = 0; k < m; k++) {
            const int32_t y = bright[k] / width, x = bright[k] % width;
            for (int dy = -1; dy <= 1; dy++) {
                int32_t yy = y + dy, turn = 0;
                if (yy < 0 || yy >= height) { /* through the pole */
                    yy = yy < 0 ? 0 : height - 1;
                    turn = width / 2;
                }
                for (int dx = -1; dx <= 1; dx++) {
                    if (!dy && !dx) continue;
                    const int32_t xx = ((x + dx + turn) % width + width) % width;
                    const int32_t other = search(bright, m, yy * width + xx);
                    if (other < 0) continue;
                    const int32_t a = find(parent, k), b = find(parent, other);
                    if (a != b) parent[a > b ? a : b] = a < b ? a : b;
                }
            }
        }
        int32_t groups = 0;
        for (int32_t k = 0; k < m; k++) label[k] = find(parent, k) == k ? groups++ : 0;
        for (int32_t k = 0; k < m; k++) label[k] = label[find(parent, k)];
        memset(share, 0, sizeof(double) * (size_t)groups);
        memset(ax, 0, sizeof(double) * (size_t)groups);
        memset(ay, 0, sizeof(double) * (size_t)groups);
        memset(az, 0, sizeof(double) * (size_t)groups);
        memset(spread, 0, sizeof(double) * (size_t)groups);
        for (int32_t k = 0; k < m; k++) {
            const int32_t p = bright[k], g = label[k];
            const double s = fmax(lum[p] - level, 0.0) * omega[p / width];
            share[g] += s;
            ax[g] += s * gx[p];
            ay[g] += s * gy[p];
            az[g] += s * gz[p];
        }
        for (int32_t g = 0; g < groups; g++) {
            const double norm = fmax(sqrt(ax[g] * ax[g] + ay[g] * ay[g] + az[g] * az[g]), 1e-300);
            ax[g] /= norm, ay[g] /= norm, az[g] /= norm;
        }
        for (int32_t k = 0; k < m; k++) {
            const int32_t p = bright[k], g = label[k];
            const double w = omega[p / width];
            const double s = fmax(lum[p] - level, 0.0) * w;
            const double c = fmin(1.0, fmax(-1.0, gx[p] * ax[g] + gy[p] * ay[g] + gz[p] * az[g]));
            const double a = acos(c);
            spread[g] += s * (a * a + w / (2.0 * PI));
        }
        for (int32_t g = 0; g < groups; g++) {
            const double radius = sqrt(2.0 * spread[g] / fmax(share[g], 1e-300));
            if (!(share[g] >= min_share * total && 2.0 * radius <= max_diameter)) continue;
            if (n_rows == room) {
                room = room ? 2 * room : 16;
                source_row *grown = realloc(rows, sizeof(source_row) * (size_t)room);
                if (!grown) {
                    status = LF_NO_MEMORY;
                    goto done;
                }
                rows = grown;
            }
            rows[n_rows++] = (source_row){ax[g], ay[g], az[g], 2.0 * radius * (180.0 / PI),
                                          2.0 * PI * (1.0 - cos(radius))};
        }
    }
    /* Each light: the first source it points at, or the spread of the light it stands for. */
    int32_t unmatched = 0;
    for (int32_t i = 0; i < n_lights; i++) {
        const double *d = directions + 3 * i;
        double *o = out + 4 * i;
        o[0] = o[1] = o[2] = 0.0, o[3] = -1.0;
        for (int64_t k = 0; k < n_rows; k++) {
            const double half = fmax(rows[k].angle_deg / 2.0, 1.0);
            const double cos_ = d[0] * rows[k].x + d[1] * rows[k].y + d[2] * rows[k].z;
            if (cos_ >= cos(half * (PI / 180.0))) {
                o[0] = rows[k].angle_deg, o[1] = rows[k].solid_angle, o[3] = (double)k;
                break;
            }
        }
        unmatched += o[3] < 0.0;
    }
    if (unmatched) {
        memset(sums, 0, sizeof(double) * (size_t)n_lights);
        memset(moments, 0, sizeof(double) * (size_t)n_lights);
        /* A row at a time: each pixel's nearest light and cosine, the angles, each pixel's
         * weight s and s a^2, then per light without a source the row's sums of those of its
         * pixels (loops that vectorise: a sum into one light's total per pixel, in pixel
         * order, waited on its own previous addition). */
        double *best_cos = value, *angle = cosine, *weight = around, *spread_of = share;
        int32_t *best = reach;
        for (int32_t r = 0; r < height; r++) {
            const int64_t first = (int64_t)r * width;
            nearest_row(width, gx + first, gy + first, gz + first, n_lights, directions,
                        best_cos, best);
            acos_all(width, best_cos, angle);
            for (int32_t c = 0; c < width; c++) {
                const double lit = best_cos[c] > 0.0 ? best_cos[c] : 0.0;
                weight[c] = lum[first + c] * omega[r] * lit;
                spread_of[c] = weight[c] * (angle[c] * angle[c]);
            }
            for (int32_t i = 0; i < n_lights; i++) {
                if (out[4 * i + 3] >= 0.0) continue; /* its light has a source */
                double row_sum = 0.0, row_moment = 0.0;
                for (int32_t c = 0; c < width; c++) {
                    const int mine = best[c] == i;
                    row_sum += mine ? weight[c] : 0.0;
                    row_moment += mine ? spread_of[c] : 0.0;
                }
                sums[i] += row_sum, moments[i] += row_moment;
            }
        }
        for (int32_t i = 0; i < n_lights; i++) {
            double *o = out + 4 * i;
            if (o[3] >= 0.0) continue;
            const double radius = fmin(sqrt(2.0 * (moments[i] / fmax(sums[i], 1e-300))), PI / 2);
            o[0] = 2.0 * radius * (180.0 / PI), o[1] = 2.0 * PI * (1.0 - cos(radius));
        }
    }
done:
    free(rows);
    free(memory);
    return status;
}
