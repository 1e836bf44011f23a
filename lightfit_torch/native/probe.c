/* The probe step (lightfit_torch/ibl.py) in C: a latlong block's pixels -> cell moments
 * (lf_moments, MomentAccumulator's torch products), cell moments -> probe radiance (lf_probe,
 * _ProbeOperator's sparse products). The torch versions are the reference: tests/test_ibl.py
 * checks these against them. Why a second copy: on a reader's one thread the torch products
 * took five times the budget of a 1K file's probe step (their small matrix products, the
 * layout copies between them, and sparse products of three columns).
 *
 * Moments. A cell's moment is m = sum_j L_j omega_j l_j with l = (sin t sin p, cos t,
 * -sin t cos p): each pixel row is weighted by omega sin t and omega cos t and summed over the
 * rows of its cell row (float, as the torch product in the pixels' float32), then each cell's
 * columns by sin p, 1 and -cos p (float within a cell) into the float64 sums. One pass over
 * the pixels, a plane at a time in their order; the two row sums (2 x k floats) stay in cache.
 *
 * Radiance. For a normal n, the cells wholly lit by n form runs in row-major cell order, whose
 * moments sum to differences of prefix sums S; the cells its terminator crosses are dotted
 * with n and clamped one by one:
 *
 *     L(n) = (1 / pi) (n . sum over runs of (S[end] - S[first]) + sum over crossed of max(0, n . m))
 *
 * per channel, in double precision. Cell by cell, in order: each cell's moments (and the
 * running prefix sum S) are read once, in order, and added to the sums of the normals whose
 * runs end or start there, or whose terminator crosses it; those sums (a few hundred KiB for
 * the two icospheres) stay in cache. Normal by normal instead, each normal gathered its own
 * few hundred cells from all over the grid: after a decode, 5 % slower by the median of
 * interleaved calls, 10-13 % by the best. Each normal's sums are made in the order they were
 * normal by normal (its runs' ends then its starts, each in ascending cell order; its crossed
 * cells in ascending order into two partial sums, alternately, the last of an odd count into
 * the second), so the result is the same to the bit.
 *
 * Antipodes. Cell by cell max(0, x) - max(0, -x) = x, so where the terminator split of -n
 * mirrors that of n (the same crossed cells, the others lit for one exactly where dark for the
 * other), L(-n) = L(n) - n . M / pi with M the moments' sum S[cells]: one dot product instead
 * of a normal's sums. The icospheres' normals come in exact antipodal pairs, and 97 % of the
 * pairs split so (the others have a sample exactly on the terminator).
 *
 * Layout: moments and sums (batch, cells, 3xyz, 4) with the three channels in the first three of
 * the four lanes (the fourth is ignored), normals (P, 3), out (batch, P, 3). antipode (P): -1
 * for a normal summed, else the summed normal it is the antipode of. The S summed normals:
 * summed (S) their indices, summed_normals (S, 4) them (the fourth lane ignored). end_start
 * (cells + 2): at boundary c (0..cells), S[c] is added to the runs of the summed normals
 * ends[end_start[c] .. end_start[c+1]) (indices into 0..S), and subtracted, likewise, for
 * begins[begin_start[c] ..). cross_start (cells + 1): cell c's entries crossed[cross_start[c]
 * .. cross_start[c+1]), each 2 s + h: summed normal s's partial sum h (0 or 1). All row-major
 * and contiguous. The sizes and ranges are checked here; the entries of antipode, summed, ends,
 * begins and crossed, which native.probe_plan checked once, are not (a pass over them took a
 * fifth of the time).
 */
#define _POSIX_C_SOURCE 200112L
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* Statuses (native/kernels.py maps them to exceptions), as in projected.c. */
#define LF_OK 0
#define LF_NO_MEMORY -1
#define LF_BAD_ARGUMENT -2

/* Four channels' lanes (three used): one AVX2 register of doubles, two SSE2 ones. */
typedef double lanes __attribute__((vector_size(4 * sizeof(double))));
typedef int64_t lane_mask __attribute__((vector_size(4 * sizeof(double))));
/* The caller's memory is aligned to its element only. */
typedef double lanes_unaligned __attribute__((vector_size(4 * sizeof(double)), aligned(8)));

/* Whether start (n + 1) splits [0, count) into ascending ranges. */
static int ranges_ok(int64_t n, const int32_t *start, int64_t count) {
    if (start[0] != 0 || start[n] != count) return 0;
    for (int64_t i = 0; i < n; i++)
        if (start[i + 1] < start[i]) return 0;
    return 1;
}

/* Whether cell (n) ascends within [0, bound). */
static int cells_ok(int32_t n, const int32_t *cell, int32_t bound) {
    if (cell[0] < 0 || cell[n - 1] >= bound) return 0;
    for (int32_t i = 1; i < n; i++)
        if (cell[i] < cell[i - 1]) return 0;
    return 1;
}

int lf_moments(int64_t n_images, int32_t n_rows, int32_t n_cols, const float *planes,
               int32_t height, int32_t width, int32_t row, int32_t col,
               const float *row_weights, const int32_t *row_cell, const float *col_weights,
               const int32_t *col_cell, int32_t grid_rows, int32_t grid_cols, double *sums) {
    if (n_images < 0 || n_rows < 1 || n_cols < 1 || grid_rows < 1 || grid_cols < 1 ||
        row < 0 || col < 0 || (int64_t)row + n_rows > height ||
        (int64_t)col + n_cols > width)
        return LF_BAD_ARGUMENT;
    row_cell += row, col_cell += col;
    if (!cells_ok(n_rows, row_cell, grid_rows) || !cells_ok(n_cols, col_cell, grid_cols))
        return LF_BAD_ARGUMENT;
    const float *sin_theta = row_weights + row, *cos_theta = row_weights + height + row;
    const float *sin_phi = col_weights + col, *cos_phi = col_weights + width + col;

    /* The row sums weighted by omega sin t and omega cos t, then where each cell column of
     * the block begins (cell_col_start, n_cell_cols + 1 entries). */
    float *row_sums = NULL;
    const size_t n = (size_t)n_cols;
    if (posix_memalign((void **)&row_sums, 64, sizeof(float) * 3 * n + sizeof(int32_t) * (n + 1)))
        return LF_NO_MEMORY;
    float *sin_sums = row_sums, *cos_sums = row_sums + n;
    int32_t *cell_col_start = (int32_t *)(row_sums + 2 * n), n_cell_cols = 0;
    for (int32_t j = 0; j < n_cols; j++)
        if (j == 0 || col_cell[j] != col_cell[j - 1]) cell_col_start[n_cell_cols++] = j;
    cell_col_start[n_cell_cols] = n_cols;

    const int64_t n_cells = (int64_t)grid_rows * grid_cols;
    for (int64_t plane = 0; plane < 3 * n_images; plane++) {
        const float *pixels = planes + plane * n_rows * (int64_t)n_cols;
        double *cells = sums + plane / 3 * n_cells * 12 + plane % 3;
        for (int32_t first = 0, last; first < n_rows; first = last) {
            for (last = first + 1; last < n_rows && row_cell[last] == row_cell[first]; last++) {
            }
            for (int32_t j = 0; j < n_cols; j++) {
                const float value = pixels[first * (int64_t)n_cols + j];
                sin_sums[j] = sin_theta[first] * value, cos_sums[j] = cos_theta[first] * value;
            }
            for (int32_t i = first + 1; i < last; i++) {
                const float *line = pixels + i * (int64_t)n_cols, s = sin_theta[i], c = cos_theta[i];
                for (int32_t j = 0; j < n_cols; j++)
                    sin_sums[j] += s * line[j], cos_sums[j] += c * line[j];
            }
            double *cell_row = cells + (int64_t)row_cell[first] * grid_cols * 12;
            for (int32_t q = 0; q < n_cell_cols; q++) {
                float x = 0.0f, y = 0.0f, z = 0.0f;
                for (int32_t j = cell_col_start[q]; j < cell_col_start[q + 1]; j++)
                    x += sin_sums[j] * sin_phi[j], y += cos_sums[j], z += sin_sums[j] * cos_phi[j];
                double *m = cell_row + (int64_t)col_cell[cell_col_start[q]] * 12;
                m[0] += x, m[4] += y, m[8] += z;
            }
        }
    }
    free(row_sums);
    return LF_OK;
}

/* The box sums of a block of pixels into bins (a panorama's sketch): for each of the 3
 * planes (n_rows x n_cols float32, row-major), sums[plane][row_bin[i]][col_bin[j]] +=
 * planes[plane][i][j]. The rows of one bin row are summed first, column by column (in
 * float32, as the moments' row sums: a few rows), then each bin's run of columns in double. */
int lf_box_sums(int32_t n_rows, int32_t n_cols, const float *planes, const int32_t *row_bin,
                const int32_t *col_bin, int32_t bin_rows, int32_t bin_cols, double *sums) {
    if (n_rows < 1 || n_cols < 1 || bin_rows < 1 || bin_cols < 1) return LF_BAD_ARGUMENT;
    if (!cells_ok(n_rows, row_bin, bin_rows) || !cells_ok(n_cols, col_bin, bin_cols))
        return LF_BAD_ARGUMENT;
    /* The row sums of a bin row, then where each bin column of the block begins. */
    float *line_sums = NULL;
    const size_t n = (size_t)n_cols;
    if (posix_memalign((void **)&line_sums, 64, sizeof(float) * n + sizeof(int32_t) * (n + 1)))
        return LF_NO_MEMORY;
    int32_t *bin_start = (int32_t *)(line_sums + n), n_bins = 0;
    for (int32_t j = 0; j < n_cols; j++)
        if (j == 0 || col_bin[j] != col_bin[j - 1]) bin_start[n_bins++] = j;
    bin_start[n_bins] = n_cols;
    const int64_t plane_pixels = (int64_t)n_rows * n_cols, plane_bins = (int64_t)bin_rows * bin_cols;
    for (int plane = 0; plane < 3; plane++) {
        const float *pixels = planes + plane * plane_pixels;
        for (int32_t first = 0, last; first < n_rows; first = last) {
            const float *line = pixels + (int64_t)first * n_cols;
            for (int32_t j = 0; j < n_cols; j++) line_sums[j] = line[j];
            for (last = first + 1; last < n_rows && row_bin[last] == row_bin[first]; last++) {
                line = pixels + (int64_t)last * n_cols;
                for (int32_t j = 0; j < n_cols; j++) line_sums[j] += line[j];
            }
            double *bins = sums + plane * plane_bins + (int64_t)row_bin[first] * bin_cols;
            for (int32_t q = 0; q < n_bins; q++) {
                double run = 0.0;
                for (int32_t j = bin_start[q]; j < bin_start[q + 1]; j++) run += line_sums[j];
                bins[col_bin[bin_start[q]]] += run;
            }
        }
    }
    free(line_sums);
    return LF_OK;
}

/* n . v for the three channel lanes of v (xyz rows). */
static inline lanes dot(const double *normal, lanes x, lanes y, lanes z) {
    return normal[0] * x + normal[1] * y + normal[2] * z;
}

/* max(0, d), NaN kept (as torch.relu keeps it: NaN <= 0 is false). */
static inline lanes clamped(lanes d) {
    const lanes zero = {0.0, 0.0, 0.0, 0.0};
    return (lanes)((lane_mask)d & ~(d <= zero));
}

int lf_probe(int64_t batch, int32_t n_cells, int32_t n_normals, const double *moments,
             const double *normals, const int32_t *antipode, int32_t n_summed,
             const int32_t *summed, const double *summed_normals, int64_t n_ends,
             const int32_t *end_start, const int32_t *ends, int64_t n_begins,
             const int32_t *begin_start, const int32_t *begins, int64_t n_crossed,
             const int32_t *cross_start, const int32_t *crossed, double *out) {
    if (batch < 0 || n_cells < 1 || n_normals < 0 || n_summed < 0 || n_summed > n_normals ||
        n_ends < 0 || n_begins < 0 || n_crossed < 0)
        return LF_BAD_ARGUMENT;
    if (!ranges_ok((int64_t)n_cells + 1, end_start, n_ends) ||
        !ranges_ok((int64_t)n_cells + 1, begin_start, n_begins) ||
        !ranges_ok(n_cells, cross_start, n_crossed))
        return LF_BAD_ARGUMENT;

    /* Per summed normal: its runs' moments (3xyz lanes), then its two partial sums. */
    lanes *sums = NULL;
    if (posix_memalign((void **)&sums, 64, sizeof(lanes) * (5 * (size_t)n_summed + 1)))
        return LF_NO_MEMORY;
    lanes *runs = sums, *partial = sums + 3 * (size_t)n_summed;
    const double inv_pi = 0.318309886183790671537767526745028724;
    const lanes zero = {0.0, 0.0, 0.0, 0.0};
    for (int64_t b = 0; b < batch; b++) {
        const lanes_unaligned *m = (const lanes_unaligned *)(moments + b * (int64_t)n_cells * 12);
        double *o = out + b * (int64_t)n_normals * 3;
        for (int64_t i = 0; i < 3 * (int64_t)n_summed; i++) runs[i] = zero;
        /* The runs: S[c] at each boundary, ends first, then starts (two passes, as a normal's
         * ends were all summed before its starts). */
        lanes sx, sy, sz;
        for (int pass = 0; pass < 2; pass++) {
            const int32_t *start = pass ? begin_start : end_start, *entry = pass ? begins : ends;
            sx = sy = sz = zero;
            for (int32_t c = 0; c <= n_cells; c++) {
                for (int32_t e = start[c]; e < start[c + 1]; e++) {
                    lanes *r = runs + 3 * (int64_t)entry[e];
                    if (pass)
                        r[0] -= sx, r[1] -= sy, r[2] -= sz;
                    else
                        r[0] += sx, r[1] += sy, r[2] += sz;
                }
                if (c < n_cells) sx += m[3 * c], sy += m[3 * c + 1], sz += m[3 * c + 2];
            }
        }
        for (int32_t s = 0; s < n_summed; s++) {
            const lanes *r = runs + 3 * (int64_t)s;
            partial[2 * s] = dot(summed_normals + 4 * s, r[0], r[1], r[2]);
            partial[2 * s + 1] = zero;
        }
        /* The crossed cells, each clamped into one of its normal's two partial sums. */
        for (int32_t c = 0; c < n_cells; c++) {
            const lanes x = m[3 * c], y = m[3 * c + 1], z = m[3 * c + 2];
            for (int32_t e = cross_start[c]; e < cross_start[c + 1]; e++) {
                const int32_t k = crossed[e];
                partial[k] += clamped(dot(summed_normals + 4 * (k >> 1), x, y, z));
            }
        }
        for (int32_t s = 0; s < n_summed; s++) {
            const lanes total = (partial[2 * s] + partial[2 * s + 1]) * inv_pi;
            double *to = o + 3 * (int64_t)summed[s];
            to[0] = total[0], to[1] = total[1], to[2] = total[2];
        }
        /* sx, sy, sz: S[cells], the moments' sum M. */
        for (int32_t p = 0; p < n_normals; p++) {
            const int32_t q = antipode[p];
            if (q < 0) continue;
            const lanes total = dot(normals + 3 * q, sx, sy, sz) * inv_pi;
            o[3 * p] = o[3 * q] - total[0], o[3 * p + 1] = o[3 * q + 1] - total[1],
                  o[3 * p + 2] = o[3 * q + 2] - total[2];
        }
    }
    free(sums);
    return LF_OK;
}
