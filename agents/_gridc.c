/* Grid-search kernels of agents.gridsearch, agents.frontiers and the MMPF policy, in plain C.
 *
 * Called through ctypes (agents/_native.py) on numpy buffers; no Python objects are
 * touched here. The Python module init at the bottom exists only so that setuptools
 * builds this file as an extension inside the package.
 *
 * Maps are uint8 row-major (h, w) arrays of cell states: 0 free, 1 occupied, 2 unknown.
 * Moves are 8-connected, length 1 or sqrt 2; a diagonal needs both orthogonal
 * neighbours free (no corner cutting).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

static const int DR[8] = {-1, -1, -1, 0, 0, 1, 1, 1};
static const int DC[8] = {-1, 0, 1, -1, 1, -1, 0, 1};
static const int DIAG[8] = {1, 0, 1, 0, 0, 1, 0, 1};
#define SQRT2 1.4142135623730951

static int is_frontier(const uint8_t *known, int64_t h, int64_t w, int64_t r, int64_t c) {
    if (known[r * w + c] != 0) return 0;
    for (int64_t rr = (r > 0 ? r - 1 : 0); rr < (r + 2 < h ? r + 2 : h); rr++)
        for (int64_t cc = (c > 0 ? c - 1 : 0); cc < (c + 2 < w ? c + 2 : w); cc++)
            if (known[rr * w + cc] == 2) return 1;
    return 0;
}

/* Breadth-first visit of up to `limit` cells of the 8-connected frontier cluster around
 * `seed`, skipping dropped cells. Visited cells are flagged in `mark` and listed in
 * `visited`; returns their count. */
static int64_t frontier_cluster(const uint8_t *known, int64_t h, int64_t w, int64_t seed, int64_t limit,
                                const uint8_t *dropped, uint8_t *mark, int32_t *visited) {
    int64_t head = 0, tail = 1;
    mark[seed] = 1;
    visited[0] = (int32_t)seed;
    while (head < tail && tail < limit) {
        int64_t u = visited[head++], r = u / w, c = u % w;
        for (int j = 0; j < 8; j++) {
            int64_t rr = r + DR[j], cc = c + DC[j];
            if (rr < 0 || cc < 0 || rr >= h || cc >= w) continue;
            int64_t v = rr * w + cc;
            if (!mark[v] && !dropped[v] && tail < limit && is_frontier(known, h, w, rr, cc)) {
                mark[v] = 1;
                visited[tail++] = (int32_t)v;
            }
        }
    }
    return tail;
}

/* Dijkstra from (sr, sc) over free cells with two FIFO queues (one per edge length: each
 * stays sorted because cells leave in distance order). With min_cluster > 0 it stops at the
 * nearest frontier cell (not the start) whose frontier cluster has >= min_cluster cells and
 * returns it, else the nearest frontier cell of any size, else -1; with 0 it settles every
 * reachable cell and returns -1. `dist` must be all inf and done/dropped/mark all 0 on entry;
 * counts[0] = cells touched (listed in `touched`), counts[1] = cells dropped (in `visited`),
 * so the caller can reset the buffers cheaply. Queue entries are (cell, parent) pairs of int32:
 * an entry's key, parent's distance + the edge length, is recomputed from the settled parent
 * (exactly the value pushed), which takes half the memory of storing it. Each queue needs
 * room for 4 * h * w + 1 entries; maps must have fewer than 2^31 cells. */
static inline double entry_key(const double *dist, const int32_t *q, double edge) {
    return q[1] < 0 ? 0.0 : dist[q[1]] + edge;
}

int64_t fx_dijkstra(const uint8_t *known, int64_t h, int64_t w, int64_t sr, int64_t sc, int64_t min_cluster,
                    double *dist, uint8_t *done, uint8_t *dropped, uint8_t *mark, int32_t *visited,
                    int32_t *touched, int32_t *sq, int32_t *gq, int64_t *counts) {
    int64_t n = h * w, start = sr * w + sc;
    int64_t s_head = 0, s_tail = 1, g_head = 0, g_tail = 0, n_touched = 1, n_dropped = 0, fallback = -1;
    dist[start] = 0.0;
    touched[0] = (int32_t)start;
    sq[0] = (int32_t)start;
    sq[1] = -1;
    while (s_head < s_tail || g_head < g_tail) {
        double ds = s_head < s_tail ? entry_key(dist, sq + 2 * s_head, 1.0) : INFINITY;
        double dg = g_head < g_tail ? entry_key(dist, gq + 2 * g_head, SQRT2) : INFINITY;
        double d;
        int64_t u;
        if (g_head == g_tail || (s_head < s_tail && ds <= dg)) {
            d = ds;
            u = sq[2 * s_head++];
        } else {
            d = dg;
            u = gq[2 * g_head++];
        }
        if (done[u]) continue; /* a stale entry: settled at a shorter distance */
        done[u] = 1;
        int64_t r = u / w, c = u % w;
        int near_unknown = 0;
        for (int j = 0; j < 8; j++) {
            int64_t rr = r + DR[j], cc = c + DC[j];
            if (rr < 0 || cc < 0 || rr >= h || cc >= w) continue;
            uint8_t state = known[rr * w + cc];
            if (state == 2) near_unknown = 1;
            int64_t v = rr * w + cc;
            if (state != 0 || done[v]) continue;
            if (DIAG[j] && (known[r * w + cc] != 0 || known[rr * w + c] != 0)) continue;
            double nd = d + (DIAG[j] ? SQRT2 : 1.0);
            if (nd < dist[v]) {
                if (isinf(dist[v])) touched[n_touched++] = (int32_t)v;
                dist[v] = nd;
                int32_t *q = DIAG[j] ? gq + 2 * g_tail++ : sq + 2 * s_tail++;
                q[0] = (int32_t)v;
                q[1] = (int32_t)u;
            }
        }
        if (near_unknown && min_cluster > 0 && u != start && !dropped[u]) {
            int64_t m = frontier_cluster(known, h, w, u, min_cluster, dropped, mark, visited + n_dropped);
            for (int64_t i = 0; i < m; i++) mark[visited[n_dropped + i]] = 0;
            if (m >= min_cluster) {
                counts[0] = n_touched;
                counts[1] = n_dropped;
                return u;
            }
            if (fallback < 0) fallback = u;
            /* A cluster too small to count: drop all its cells from the targets. */
            m = frontier_cluster(known, h, w, u, n, dropped, mark, visited + n_dropped);
            for (int64_t i = 0; i < m; i++) {
                dropped[visited[n_dropped + i]] = 1;
                mark[visited[n_dropped + i]] = 0;
            }
            n_dropped += m;
        }
    }
    counts[0] = n_touched;
    counts[1] = n_dropped;
    return fallback;
}

void fx_reset(double *dist, uint8_t *done, uint8_t *dropped, const int32_t *touched, int64_t n_touched,
              const int32_t *visited, int64_t n_dropped) {
    for (int64_t i = 0; i < n_touched; i++) {
        dist[touched[i]] = INFINITY;
        done[touched[i]] = 0;
    }
    for (int64_t i = 0; i < n_dropped; i++) dropped[visited[i]] = 0;
}

/* Cells from the field's source to (gr, gc), following the field downhill, written goal
 * first into `out` (pairs of row, col); returns their count, 0 if the descent fails, or
 * -1 if `cap` cells are not enough. */
int64_t fx_descend(const double *dist, const uint8_t *known, int64_t h, int64_t w, int64_t gr, int64_t gc,
                   int64_t *out, int64_t cap) {
    int64_t r = gr, c = gc, n = 1;
    out[0] = r;
    out[1] = c;
    while (dist[r * w + c] > 0.0) {
        double best = INFINITY;
        int64_t br = -1, bc = -1;
        for (int j = 0; j < 8; j++) {
            int64_t rr = r + DR[j], cc = c + DC[j];
            if (rr < 0 || cc < 0 || rr >= h || cc >= w || known[rr * w + cc] != 0) continue;
            if (DIAG[j] && (known[r * w + cc] != 0 || known[rr * w + c] != 0)) continue;
            double val = dist[rr * w + cc] + (DIAG[j] ? SQRT2 : 1.0);
            if (val < best) {
                best = val;
                br = rr;
                bc = cc;
            }
        }
        if (br < 0 || dist[br * w + bc] >= dist[r * w + c]) return 0;
        if (n == cap) return -1;
        r = br;
        c = bc;
        out[2 * n] = r;
        out[2 * n + 1] = c;
        n++;
    }
    return n;
}

/* 8-connected labelling of the set cells of `mask` (h, w): `cells` gets their flat indices
 * in raster order and `ids` their cluster ids (numbered in raster order of each cluster's
 * first cell, as scipy.ndimage.label). `label` is scratch of h * w entries set to -1,
 * `stack` scratch of h * w entries (int32: fewer than 2^31 cells). Returns the number of set cells. */
int64_t fx_label(const uint8_t *mask, int64_t h, int64_t w, int32_t *label, int32_t *stack, int32_t *cells,
                 int32_t *ids) {
    int32_t k = 0;
    int64_t count = 0;
    for (int64_t s = 0; s < h * w; s++) {
        if (!mask[s] || label[s] >= 0) continue;
        int64_t top = 1;
        label[s] = k;
        stack[0] = (int32_t)s;
        while (top > 0) {
            int64_t u = stack[--top], y = u / w, x = u % w;
            count++;
            for (int64_t yy = (y > 0 ? y - 1 : 0); yy < (y + 2 < h ? y + 2 : h); yy++)
                for (int64_t xx = (x > 0 ? x - 1 : 0); xx < (x + 2 < w ? x + 2 : w); xx++) {
                    int64_t v = yy * w + xx;
                    if (mask[v] && label[v] < 0) {
                        label[v] = k;
                        stack[top++] = (int32_t)v;
                    }
                }
        }
        k++;
    }
    int64_t i = 0;
    for (int64_t s = 0; s < h * w; s++)
        if (label[s] >= 0) {
            cells[i] = (int32_t)s;
            ids[i++] = label[s];
        }
    return count;
}

/* Counts of each cell state (0 free, 1 occupied, 2 unknown) in every (bh, bw) block of a map cut into
 * size x size blocks (the last blocks may stick out past the map; any other state, such as the padding 3 of
 * an egocentric window, counts as none): `counts` is (3, size, size), zeroed on entry. One pass over the map:
 * the pooled channels of a learned actor's observation. */
void fx_pool_counts(const uint8_t *known, int64_t h, int64_t w, int64_t size, int64_t bh, int64_t bw,
                    int32_t *counts) {
    int64_t plane = size * size;
    for (int64_t r = 0; r < h; r++) {
        const uint8_t *row = known + r * w;
        int32_t *block_row = counts + (r / bh) * size;
        for (int64_t bc = 0; bc < size; bc++) {
            int64_t c0 = bc * bw, c1 = c0 + bw < w ? c0 + bw : w;
            int32_t n0 = 0, n1 = 0, n2 = 0; /* branch-free: vectorises, and maps are noisy */
            for (int64_t c = c0; c < c1; c++) {
                n0 += row[c] == 0;
                n1 += row[c] == 1;
                n2 += row[c] == 2;
            }
            block_row[bc] += n0;
            block_row[plane + bc] += n1;
            block_row[2 * plane + bc] += n2;
        }
    }
}

/* Steepest descent of `potential` from (r, c) over 8-connected free cells: each step moves
 * to the lowest strictly lower neighbour (ties: the first in row-major order); stops on a
 * `stop` cell, at a local minimum or after `horizon` moves. Writes the last cell to out[0..1]. */
void fx_potential_descent(const double *potential, const uint8_t *known, const uint8_t *stop, int64_t h,
                          int64_t w, int64_t r, int64_t c, int64_t horizon, int64_t *out) {
    for (int64_t step = 0; step < horizon; step++) {
        double best = potential[r * w + c];
        int64_t br = -1, bc = -1;
        for (int j = 0; j < 8; j++) {
            int64_t rr = r + DR[j], cc = c + DC[j];
            if (rr < 0 || cc < 0 || rr >= h || cc >= w || known[rr * w + cc] != 0) continue;
            if (DIAG[j] && (known[r * w + cc] != 0 || known[rr * w + c] != 0)) continue;
            if (potential[rr * w + cc] < best) {
                best = potential[rr * w + cc];
                br = rr;
                bc = cc;
            }
        }
        if (br < 0) break;
        r = br;
        c = bc;
        if (stop[r * w + c]) break;
    }
    out[0] = r;
    out[1] = c;
}

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_gridc",
                                    "C kernels loaded with ctypes by agents._native.", -1, NULL};

PyMODINIT_FUNC PyInit__gridc(void) { return PyModule_Create(&module); }
