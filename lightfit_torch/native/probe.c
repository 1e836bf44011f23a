/* The probe step's end (lightfit_torch/ibl.py, _ProbeOperator): cell moments -> probe radiance.
 *
 * The same sums as the torch operator, written as one sweep over the cells: for each normal n,
 * the cells wholly lit by n form runs in row-major cell order, whose moments sum to differences
 * of prefix sums S; the cells its terminator crosses are dotted with n and clamped one by one:
 *
 *     L(n) = (1 / pi) (sum over runs of n . (S[end] - S[first]) + sum over crossed of max(0, n . m))
 *
 * per channel. The sweep keeps S running: at each cell boundary it adds n . S for the normals
 * whose runs end there and subtracts it for those whose runs start there; at each cell it adds
 * max(0, n . m) for the normals whose terminator crosses it. The moments are read once, in
 * order, and the per-normal sums (P x 4 doubles) stay in cache. The torch operator is the
 * reference: tests/test_ibl.py checks this file against it. Why a second copy: the torch
 * operator's three sparse matrix products with three columns took most of a file's probe step
 * on a reader's one thread (2562 dense normals and 1280 fitting ones).
 *
 * Everything is double precision (the torch operator multiplies the crossed cells in the
 * moments' dtype): the results agree to the moments' rounding.
 *
 * Layout: moments (batch, cells, 3xyz, 4) with the three channels in the first three of the four
 * lanes (the fourth is ignored), normals (P, 3), out (batch, P, 3). edges: the normals at each
 * cell boundary c in 0..cells, edge_start (cells + 2) giving each boundary's entries; an entry
 * p >= 0 adds n_p . S (a run ends at c), -1 - p subtracts it (a run starts at c). crossed: the
 * normals whose terminator crosses each cell, crossed_start (cells + 1). All row-major and
 * contiguous. The sizes and ranges are checked here; the entries of edges and crossed, which
 * native.probe_plan checked once, are not (a pass over them took a fifth of the time).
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

/* n_p . v for the three channel lanes of v (xyz rows). */
static inline lanes dot(const double *normal, lanes x, lanes y, lanes z) {
    return normal[0] * x + normal[1] * y + normal[2] * z;
}

int lf_probe(int64_t batch, int32_t n_cells, int32_t n_normals, const double *moments,
             const double *normals, int64_t n_edges, const int32_t *edge_start,
             const int32_t *edges, int64_t n_crossed, const int32_t *crossed_start,
             const int32_t *crossed, double *out) {
    if (batch < 0 || n_cells < 1 || n_normals < 0 || n_edges < 0 || n_crossed < 0)
        return LF_BAD_ARGUMENT;
    if (!ranges_ok((int64_t)n_cells + 1, edge_start, n_edges) ||
        !ranges_ok(n_cells, crossed_start, n_crossed))
        return LF_BAD_ARGUMENT;

    lanes *sums = NULL; /* (P) per-normal sums over the cells so far */
    if (posix_memalign((void **)&sums, 64, sizeof(lanes) * ((size_t)n_normals + 1)))
        return LF_NO_MEMORY;
    const double inv_pi = 0.318309886183790671537767526745028724;
    const lanes zero = {0.0, 0.0, 0.0, 0.0};
    for (int64_t b = 0; b < batch; b++) {
        const lanes_unaligned *m = (const lanes_unaligned *)(moments + b * (int64_t)n_cells * 12);
        memset(sums, 0, sizeof(lanes) * (size_t)n_normals);
        lanes sx = zero, sy = zero, sz = zero; /* S: moments of the cells before c */
        for (int32_t c = 0;; c++) {
            for (int32_t e = edge_start[c]; e < edge_start[c + 1]; e++) {
                const int32_t q = edges[e];
                if (q >= 0)
                    sums[q] += dot(normals + 3 * q, sx, sy, sz);
                else
                    sums[-1 - q] -= dot(normals + 3 * (-1 - q), sx, sy, sz);
            }
            if (c == n_cells) break;
            const lanes mx = m[3 * c], my = m[3 * c + 1], mz = m[3 * c + 2];
            for (int32_t k = crossed_start[c]; k < crossed_start[c + 1]; k++) {
                const int32_t p = crossed[k];
                const lanes d = dot(normals + 3 * p, mx, my, mz);
                /* max(0, n . m), NaN kept (as torch.relu keeps it) */
                sums[p] += (lanes)((lane_mask)d & ((d > zero) | (d != d)));
            }
            sx += mx, sy += my, sz += mz;
        }
        double *o = out + b * (int64_t)n_normals * 3;
        for (int32_t p = 0; p < n_normals; p++)
            o[3 * p] = sums[p][0] * inv_pi, o[3 * p + 1] = sums[p][1] * inv_pi,
            o[3 * p + 2] = sums[p][2] * inv_pi;
    }
    free(sums);
    return LF_OK;
}
