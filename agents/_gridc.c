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
#include <stdlib.h>
#include <string.h>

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
 * an egocentric window, counts as none): `counts` is (3, size, size), zeroed on entry. The pooled channels of
 * a learned actor's observation. Rows are summed column by column into 16-bit sums (long contiguous loops,
 * which vectorise: a block is only about ten cells wide), flushed into the blocks every band of bh rows
 * (or 65535 rows), in strips of 2048 columns that keep the sums on the stack. */
void fx_pool_counts(const uint8_t *known, int64_t h, int64_t w, int64_t size, int64_t bh, int64_t bw,
                    int32_t *counts) {
    enum { STRIP = 2048 };
    int64_t plane = size * size;
    uint16_t col0[STRIP], col1[STRIP], col2[STRIP];
    for (int64_t c0 = 0; c0 < w; c0 += STRIP) {
        int64_t cw = w - c0 < STRIP ? w - c0 : STRIP;
        for (int64_t r0 = 0; r0 < h; r0 += bh) {
            int64_t r1 = r0 + bh < h ? r0 + bh : h;
            int32_t *block_row = counts + (r0 / bh) * size;
            for (int64_t s0 = r0; s0 < r1; s0 += 65535) {
                int64_t s1 = s0 + 65535 < r1 ? s0 + 65535 : r1;
                for (int64_t c = 0; c < cw; c++) col0[c] = col1[c] = col2[c] = 0;
                for (int64_t r = s0; r < s1; r++) {
                    const uint8_t *row = known + r * w + c0;
                    for (int64_t c = 0; c < cw; c++) {
                        col0[c] += row[c] == 0;
                        col1[c] += row[c] == 1;
                        col2[c] += row[c] == 2;
                    }
                }
                for (int64_t c = 0, b = c0 / bw, next = (b + 1) * bw - c0; c < cw; c++) {
                    if (c == next) b++, next += bw;
                    block_row[b] += col0[c];
                    block_row[plane + b] += col1[c];
                    block_row[2 * plane + b] += col2[c];
                }
            }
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

/* ---- Resumable searches (agents.navigation) ----
 *
 * A Search is a Dijkstra from one start cell that can be paused at a path cost and resumed:
 * cells leave the two FIFO queues in distance order, so pausing before the first entry whose key
 * exceeds a limit leaves every cell within the limit settled with its final distance. Only
 * settled cells are exact; the others may hold tentative (larger) costs or inf. While it settles
 * cells it tracks frontier clusters: with `flood` set, the first settled cell of an 8-connected
 * frontier cluster labels the whole cluster (also its unreachable cells) and records its size,
 * smallest flat index, centroid and representative (the cell nearest the centroid, ties to the
 * smallest flat index); otherwise `label` is given (cluster ids of chosen cells). Either way a
 * cluster's cost is the distance of its first settled cell and its goal the smallest flat index
 * among its cells at that distance (the start does not count when `exclude_start` is set). With no
 * `label` it tracks no clusters. */
typedef struct {
    const uint8_t *known;
    int64_t h, w, start, flood, exclude_start, min_size;
    double *dist;
    uint8_t *done;
    int32_t *touched, *sq, *gq, *label, *fcells;
    int32_t *c_first, *c_size, *c_rep, *c_goal;
    double *c_cy, *c_cx, *c_cost;
    int64_t s_head, s_tail, g_head, g_tail, n_touched, n_fcells, n_clusters, n_reached, n_big;
} Search;

static int64_t flood_cluster(Search *s, int64_t seed) {
    const uint8_t *known = s->known;
    int64_t h = s->h, w = s->w, k = s->n_clusters++, head = s->n_fcells, tail = head + 1;
    int32_t *cells = s->fcells;
    s->label[seed] = (int32_t)k;
    cells[head] = (int32_t)seed;
    int64_t first = seed, sr = 0, sc = 0;
    while (head < tail) {
        int64_t u = cells[head++], r = u / w, c = u % w;
        sr += r;
        sc += c;
        if (u < first) first = u;
        for (int j = 0; j < 8; j++) {
            int64_t rr = r + DR[j], cc = c + DC[j];
            if (rr < 0 || cc < 0 || rr >= h || cc >= w) continue;
            int64_t v = rr * w + cc;
            if (s->label[v] < 0 && is_frontier(known, h, w, rr, cc)) {
                s->label[v] = (int32_t)k;
                cells[tail++] = (int32_t)v;
            }
        }
    }
    int64_t n = tail - s->n_fcells;
    double cy = (double)sr / (double)n, cx = (double)sc / (double)n, best = INFINITY;
    int64_t rep = -1;
    for (int64_t i = s->n_fcells; i < tail; i++) {
        int64_t u = cells[i];
        double dy = (double)(u / w) - cy, dx = (double)(u % w) - cx;
        double d2 = dy * dy + dx * dx;
        if (d2 < best || (d2 == best && u < rep)) {
            best = d2;
            rep = u;
        }
    }
    s->c_first[k] = (int32_t)first;
    s->c_size[k] = (int32_t)n;
    s->c_cy[k] = cy;
    s->c_cx[k] = cx;
    s->c_rep[k] = (int32_t)rep;
    s->c_cost[k] = INFINITY;
    s->c_goal[k] = -1;
    s->n_fcells = tail;
    return k;
}

void fx_search_begin(Search *s) {
    s->dist[s->start] = 0.0;
    s->touched[0] = (int32_t)s->start;
    s->sq[0] = (int32_t)s->start;
    s->sq[1] = -1;
    s->s_head = s->g_head = s->g_tail = 0;
    s->s_tail = s->n_touched = 1;
    s->n_fcells = s->n_clusters = s->n_reached = s->n_big = 0;
}

/* Relax the edge u -> v of cost nd (never improves a settled v: its distance is at most u's). */
#define RELAX(v, nd, q, tail)                                    \
    do {                                                         \
        int64_t v_ = (v);                                        \
        double nd_ = (nd);                                       \
        if (nd_ < dist[v_]) {                                    \
            if (isinf(dist[v_])) touched[n_touched++] = (int32_t)v_; \
            dist[v_] = nd_;                                      \
            (q)[2 * (tail)] = (int32_t)v_;                       \
            (q)[2 * (tail) + 1] = (int32_t)u;                    \
            (tail)++;                                            \
        }                                                        \
    } while (0)

/* Settle cells in distance order while the next key is <= `limit`. Returns 0 when paused at the
 * limit, 1 once `target` clusters of >= min_size cells are reached (target > 0), 2 when every
 * reachable cell is settled, 3 once cell `until` (>= 0) is settled. */
int64_t fx_search_run(Search *s, double limit, int64_t target, int64_t until) {
    const uint8_t *known = s->known;
    const int64_t h = s->h, w = s->w;
    double *dist = s->dist;
    uint8_t *done = s->done;
    int32_t *touched = s->touched, *sq = s->sq, *gq = s->gq;
    int64_t s_head = s->s_head, s_tail = s->s_tail, g_head = s->g_head, g_tail = s->g_tail;
    int64_t n_touched = s->n_touched, status;
    for (;;) {
        int has_s = s_head < s_tail, has_g = g_head < g_tail;
        if (!has_s && !has_g) {
            status = 2;
            break;
        }
        double ds = has_s ? entry_key(dist, sq + 2 * s_head, 1.0) : INFINITY;
        double dg = has_g ? entry_key(dist, gq + 2 * g_head, SQRT2) : INFINITY;
        double d;
        int64_t u;
        if (!has_g || (has_s && ds <= dg)) {
            if (ds > limit) {
                status = 0;
                break;
            }
            d = ds;
            u = sq[2 * s_head++];
        } else {
            if (dg > limit) {
                status = 0;
                break;
            }
            d = dg;
            u = gq[2 * g_head++];
        }
        if (done[u]) continue;
        done[u] = 1;
        int64_t r = u / w, c = u - r * w;
        int near_unknown = 0;
        if (r > 0 && c > 0 && r < h - 1 && c < w - 1) {
            const uint8_t *k = known + u;
            uint8_t nw = k[-w - 1], n = k[-w], ne = k[-w + 1], we = k[-1], ea = k[1], sw = k[w - 1], so = k[w],
                    se = k[w + 1];
            near_unknown = (nw == 2) | (n == 2) | (ne == 2) | (we == 2) | (ea == 2) | (sw == 2) | (so == 2) | (se == 2);
            double d1 = d + 1.0, d2 = d + SQRT2;
            if (n == 0) {
                RELAX(u - w, d1, sq, s_tail);
                if (nw == 0 && we == 0) RELAX(u - w - 1, d2, gq, g_tail);
                if (ne == 0 && ea == 0) RELAX(u - w + 1, d2, gq, g_tail);
            }
            if (we == 0) RELAX(u - 1, d1, sq, s_tail);
            if (ea == 0) RELAX(u + 1, d1, sq, s_tail);
            if (so == 0) {
                RELAX(u + w, d1, sq, s_tail);
                if (sw == 0 && we == 0) RELAX(u + w - 1, d2, gq, g_tail);
                if (se == 0 && ea == 0) RELAX(u + w + 1, d2, gq, g_tail);
            }
        } else {
            for (int j = 0; j < 8; j++) {
                int64_t rr = r + DR[j], cc = c + DC[j];
                if (rr < 0 || cc < 0 || rr >= h || cc >= w) continue;
                uint8_t state = known[rr * w + cc];
                if (state == 2) near_unknown = 1;
                if (state != 0) continue;
                if (DIAG[j] && (known[r * w + cc] != 0 || known[rr * w + c] != 0)) continue;
                if (DIAG[j])
                    RELAX(rr * w + cc, d + SQRT2, gq, g_tail);
                else
                    RELAX(rr * w + cc, d + 1.0, sq, s_tail);
            }
        }
        int64_t k = s->label ? s->label[u] : -1;
        if (k < 0 && s->flood && near_unknown) k = flood_cluster(s, u);
        if (k >= 0 && !(s->exclude_start && u == s->start)) {
            if (isinf(s->c_cost[k])) {
                s->c_cost[k] = d;
                s->c_goal[k] = (int32_t)u;
                s->n_reached++;
                if (s->c_size[k] >= s->min_size) s->n_big++;
                if (target > 0 && s->n_big >= target) {
                    status = 1;
                    break;
                }
            } else if (d == s->c_cost[k] && u < s->c_goal[k]) {
                s->c_goal[k] = (int32_t)u;
            }
        }
        if (u == until) {
            status = 3;
            break;
        }
    }
    s->s_head = s_head;
    s->s_tail = s_tail;
    s->g_head = g_head;
    s->g_tail = g_tail;
    s->n_touched = n_touched;
    return status;
}

/* Forget a search: inf / 0 on the cells it touched and, with `flood`, -1 on the labels it set. */
void fx_search_reset(Search *s) {
    for (int64_t i = 0; i < s->n_touched; i++) {
        s->dist[s->touched[i]] = INFINITY;
        s->done[s->touched[i]] = 0;
    }
    if (s->flood)
        for (int64_t i = 0; i < s->n_fcells; i++) s->label[s->fcells[i]] = -1;
    s->n_touched = s->n_fcells = 0;
}

/* Copy the settled distances of a search into `out` (all inf on entry). */
void fx_search_export(const Search *s, double *out) {
    for (int64_t i = 0; i < s->n_touched; i++) {
        int64_t v = s->touched[i];
        if (s->done[v]) out[v] = s->dist[v];
    }
}

/* Distance of cell v from a search's start, settling cells as far as needed; inf if unreachable.
 * With a finite `cap`, stops once every cell nearer than `cap` is settled and returns `cap` when v
 * is not among them (its distance is then at least `cap`). */
static double search_distance(Search *s, int64_t v, double cap) {
    if (!s->done[v]) {
        int64_t status = fx_search_run(s, isinf(cap) ? INFINITY : nextafter(cap, -INFINITY), 0, v);
        if (status == 0) return cap;
        if (status == 2) return INFINITY;
    }
    return s->dist[v];
}

/* Whether cell v (free, reachable) is a stop cell of the MMPF descent: a frontier cell whose
 * cluster has at least min_size cells (any size with min_size <= 1). */
static int mmpf_stop(const uint8_t *known, int64_t h, int64_t w, int64_t v, int64_t min_size, uint8_t *mark,
                     const uint8_t *zeros, int32_t *visited) {
    if (!is_frontier(known, h, w, v / w, v % w)) return 0;
    if (min_size <= 1) return 1;
    int64_t m = frontier_cluster(known, h, w, v, min_size, zeros, mark, visited);
    for (int64_t i = 0; i < m; i++) mark[visited[i]] = 0;
    return m >= min_size;
}

/* MMPF potential at cell v: sum over attracting searches of -weight / (D + 1), then over repelling
 * searches (capped at `r_rep`) of k_rep * max(0, r_rep - D), in that order. */
static double mmpf_potential(Search **att, const double *weight, int64_t n_att, Search **rep, int64_t n_rep,
                             double k_rep, double r_rep, int64_t v) {
    double u = 0.0;
    for (int64_t i = 0; i < n_att; i++) u -= weight[i] / (search_distance(att[i], v, INFINITY) + 1.0);
    for (int64_t i = 0; i < n_rep; i++) {
        /* No path is shorter than the octile distance: past r_rep (with room for rounding) the term is 0. */
        int64_t w = rep[i]->w, dy = llabs(v / w - rep[i]->start / w), dx = llabs(v % w - rep[i]->start % w);
        if ((double)(dy > dx ? dy : dx) + (SQRT2 - 1.0) * (double)(dy > dx ? dx : dy) >= r_rep + 1e-6) continue;
        double m = r_rep - search_distance(rep[i], v, r_rep);
        u += k_rep * (m > 0.0 ? m : 0.0);
    }
    return u;
}

/* The MMPF descent of fx_potential_descent on a potential evaluated only where the descent looks,
 * each distance field grown only as far as needed. Stops on a stop cell (see mmpf_stop), at a local
 * minimum or after `horizon` moves; writes the last cell to out[0..1] and to out[2] whether it is a stop cell. */
void fx_mmpf_descent(const uint8_t *known, int64_t h, int64_t w, Search **att, const double *weight, int64_t n_att,
                     Search **rep, int64_t n_rep, double k_rep, double r_rep, int64_t min_size, uint8_t *mark,
                     const uint8_t *zeros, int32_t *visited, int64_t r, int64_t c, int64_t horizon, int64_t *out) {
    int64_t stopped = 0;
    for (int64_t step = 0; step < horizon; step++) {
        double best = mmpf_potential(att, weight, n_att, rep, n_rep, k_rep, r_rep, r * w + c);
        int64_t br = -1, bc = -1;
        for (int j = 0; j < 8; j++) {
            int64_t rr = r + DR[j], cc = c + DC[j];
            if (rr < 0 || cc < 0 || rr >= h || cc >= w || known[rr * w + cc] != 0) continue;
            if (DIAG[j] && (known[r * w + cc] != 0 || known[rr * w + c] != 0)) continue;
            double p = mmpf_potential(att, weight, n_att, rep, n_rep, k_rep, r_rep, rr * w + cc);
            if (p < best) {
                best = p;
                br = rr;
                bc = cc;
            }
        }
        if (br < 0) break;
        r = br;
        c = bc;
        if (mmpf_stop(known, h, w, r * w + c, min_size, mark, zeros, visited)) {
            stopped = 1;
            break;
        }
    }
    out[0] = r;
    out[1] = c;
    out[2] = stopped;
}

/* Number of unknown cells (2) within `radius` of each of `k` cells (row, col pairs), beyond the
 * border counting as known: the disk dy^2 + dx^2 <= radius^2, counted row by row. */
void fx_unknown_within(const uint8_t *known, int64_t h, int64_t w, const int64_t *cells, int64_t k, int64_t radius,
                       double *out) {
    for (int64_t i = 0; i < k; i++) {
        int64_t r0 = cells[2 * i], c0 = cells[2 * i + 1], count = 0;
        for (int64_t dy = -radius; dy <= radius; dy++) {
            int64_t r = r0 + dy;
            if (r < 0 || r >= h) continue;
            int64_t half = 0;
            while ((half + 1) * (half + 1) + dy * dy <= radius * radius) half++;
            int64_t lo = c0 - half < 0 ? 0 : c0 - half, hi = c0 + half >= w ? w - 1 : c0 + half;
            const uint8_t *row = known + r * w;
            for (int64_t c = lo; c <= hi; c++) count += row[c] == 2;
        }
        out[i] = (double)count;
    }
}

/* ---- Decision surveys (agents.navigation.Surveyor.survey) ----
 *
 * What a policy reads from a paused flood search, in one call instead of a score of numpy steps per
 * decision: the clusters it reached with at least min_size cells (all it reached when none has that
 * many), ordered by their smallest flat index, and their frontier cells in flat-index order. */

static int cmp_int32(const void *a, const void *b) {
    int32_t x = *(const int32_t *)a, y = *(const int32_t *)b;
    return (x > y) - (x < y);
}

/* Writes per kept cluster (in order) its size, representative (row, col), goal, centroid (row, col) and
 * cost, then every cell of the kept clusters in flat-index order with its new cluster id; `scratch` holds
 * 2 * n_clusters entries, `cells` n_fcells. ints: size[k], rep[2k], goal[k], cell[m], id[m];
 * floats: centroid[2k], cost[k], with k <= n_clusters and m <= n_fcells. Returns k + (m << 32). */
int64_t fx_survey_kept(const Search *s, int64_t *ints, double *floats, int32_t *scratch, int32_t *cells) {
    int64_t nc = s->n_clusters, k = 0, m = 0, any_big = 0, w = s->w;
    for (int64_t i = 0; i < nc; i++)
        if (!isinf(s->c_cost[i]) && s->c_size[i] >= s->min_size) any_big = 1;
    int32_t *order = scratch; /* kept cluster ids, sorted by first cell below */
    for (int64_t i = 0; i < nc; i++)
        if (!isinf(s->c_cost[i]) && (!any_big || s->c_size[i] >= s->min_size)) order[k++] = (int32_t)i;
    for (int64_t i = 1; i < k; i++) { /* insertion sort by first cell: clusters are few */
        int32_t v = order[i];
        int64_t j = i;
        for (; j > 0 && s->c_first[order[j - 1]] > s->c_first[v]; j--) order[j] = order[j - 1];
        order[j] = v;
    }
    int64_t *size = ints, *rep = ints + k, *goal = ints + 3 * k;
    double *cen = floats, *cost = floats + 2 * k;
    for (int64_t j = 0; j < k; j++) {
        int64_t i = order[j];
        size[j] = s->c_size[i];
        rep[2 * j] = s->c_rep[i] / w;
        rep[2 * j + 1] = s->c_rep[i] % w;
        goal[j] = s->c_goal[i];
        cen[2 * j] = s->c_cy[i];
        cen[2 * j + 1] = s->c_cx[i];
        cost[j] = s->c_cost[i];
    }
    int32_t *map = scratch + nc; /* new id of each cluster, -1: not kept */
    for (int64_t i = 0; i < nc; i++) map[i] = -1;
    for (int64_t j = 0; j < k; j++) map[order[j]] = (int32_t)j;
    for (int64_t i = 0; i < s->n_fcells; i++)
        if (map[s->label[s->fcells[i]]] >= 0) cells[m++] = s->fcells[i];
    qsort(cells, (size_t)m, sizeof(int32_t), cmp_int32);
    int64_t *out_cell = ints + 4 * k, *out_id = out_cell + m;
    for (int64_t i = 0; i < m; i++) {
        out_cell[i] = cells[i];
        out_id[i] = map[s->label[cells[i]]];
    }
    return k + (m << 32);
}

/* Number of 8-connected frontier clusters of the whole map with at least `min_size` cells (reachable or
 * not): once a search has reached that many, no cluster it could still reach is large enough. Frontier
 * cells are found a row at a time (unknown in the three rows around, then in the three columns around: both
 * loops vectorise), then labelled by a flood; `mark` (h * w, all 0, left so) and `stack` (h * w) are scratch. */
int64_t fx_count_big_clusters(const uint8_t *known, int64_t h, int64_t w, int64_t min_size, uint8_t *mark,
                              int32_t *stack, uint8_t *rowbuf) {
    int64_t n_front = 0;
    for (int64_t r = 0; r < h; r++) {
        const uint8_t *up = known + (r > 0 ? r - 1 : r) * w, *mid = known + r * w,
                      *down = known + (r + 1 < h ? r + 1 : r) * w;
        for (int64_t c = 0; c < w; c++) rowbuf[c + 1] = (up[c] == 2) | (mid[c] == 2) | (down[c] == 2);
        rowbuf[0] = rowbuf[w + 1] = 0;
        uint8_t *m = mark + r * w;
        for (int64_t c = 0; c < w; c++) m[c] = (mid[c] == 0) & (rowbuf[c] | rowbuf[c + 1] | rowbuf[c + 2]);
        int64_t c = 0;
        for (; c + 8 <= w; c += 8) { /* frontier cells are sparse: skip eight clear cells at a time */
            uint64_t word;
            memcpy(&word, m + c, 8);
            if (word)
                for (int64_t j = c; j < c + 8; j++)
                    if (m[j]) stack[n_front++] = (int32_t)(r * w + j);
        }
        for (; c < w; c++)
            if (m[c]) stack[n_front++] = (int32_t)(r * w + c);
    }
    /* The frontier cells sit at stack[0..n_front); a flood from each unlabelled one uses the rest. */
    int64_t big = 0;
    for (int64_t i = 0; i < n_front; i++) {
        int64_t seed = stack[i];
        if (!mark[seed]) continue;
        mark[seed] = 0;
        int64_t top = n_front, size = 0;
        stack[top++] = (int32_t)seed;
        while (top > n_front) {
            int64_t u = stack[--top], r = (uint32_t)u / (uint32_t)w, c = u - r * w; /* 32-bit: cheaper */
            size++;
            for (int64_t rr = (r > 0 ? r - 1 : 0); rr < (r + 2 < h ? r + 2 : h); rr++)
                for (int64_t cc = (c > 0 ? c - 1 : 0); cc < (c + 2 < w ? c + 2 : w); cc++)
                    if (mark[rr * w + cc]) {
                        mark[rr * w + cc] = 0;
                        stack[top++] = (int32_t)(rr * w + cc);
                    }
        }
        big += size >= min_size;
    }
    return big;
}

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_gridc",
                                    "C kernels loaded with ctypes by agents._native.", -1, NULL};

PyMODINIT_FUNC PyInit__gridc(void) { return PyModule_Create(&module); }

/* ---- Searches kept across a robot's decisions as its map grows (agents.policies.mmpf) ----
 *
 * A map only gains free cells between decisions (unknown cells become known), so a search's
 * graph only gains edges and every distance can only fall. A settled Dijkstra value is the least
 * float path cost over all paths (the left fold of the edge lengths, as the search adds them),
 * whatever order the cells were settled in; fx_search_extend repairs a paused search to the values
 * a fresh search on the grown map has, so the MMPF fields need not be recomputed at every decision. */

/* Flat indices of the cells that are free in `known` but were not in `prev` (into `out`); their count,
 * or -1 if a cell free in `prev` is not free in `known` (the map is not a grown `prev`). */
int64_t fx_new_free(const uint8_t *prev, const uint8_t *known, int64_t n, int32_t *out) {
    int64_t k = 0;
    for (int64_t i = 0; i < n; i++) {
        if (prev[i] == known[i]) continue;
        if (prev[i] == 0) return -1;
        if (known[i] == 0) out[k++] = (int32_t)i;
    }
    return k;
}

typedef struct {
    double key;
    int32_t cell, parent;
} Entry;

typedef struct {
    Entry *a;
    int64_t n, cap;
} Heap;

static int heap_push(Heap *h, double key, int64_t cell) {
    if (h->n == h->cap) {
        int64_t cap = h->cap ? 2 * h->cap : 1024;
        Entry *a = realloc(h->a, (size_t)cap * sizeof(Entry));
        if (!a) return -1;
        h->a = a;
        h->cap = cap;
    }
    int64_t i = h->n++;
    while (i > 0 && h->a[(i - 1) / 2].key > key) {
        h->a[i] = h->a[(i - 1) / 2];
        i = (i - 1) / 2;
    }
    h->a[i].key = key;
    h->a[i].cell = (int32_t)cell;
    return 0;
}

static Entry heap_pop(Heap *h) {
    Entry top = h->a[0], last = h->a[--h->n];
    int64_t i = 0;
    for (;;) {
        int64_t c = 2 * i + 1;
        if (c >= h->n) break;
        if (c + 1 < h->n && h->a[c + 1].key < h->a[c].key) c++;
        if (h->a[c].key >= last.key) break;
        h->a[i] = h->a[c];
        i = c;
    }
    if (h->n > 0) h->a[i] = last;
    return top;
}

/* Whether the move u -> (rr, cc) (direction j) is an edge of `known`. */
static inline int is_edge(const uint8_t *known, int64_t h, int64_t w, int64_t r, int64_t c, int j) {
    int64_t rr = r + DR[j], cc = c + DC[j];
    if (rr < 0 || cc < 0 || rr >= h || cc >= w || known[rr * w + cc] != 0) return 0;
    return !DIAG[j] || (known[r * w + cc] == 0 && known[rr * w + c] == 0);
}

/* The least fold over v's settled neighbours u of dist[u] + edge; the best u in *parent, -1 if none. */
static double settled_best(const Search *s, int64_t v, int64_t *parent, int *diag) {
    int64_t r = v / s->w, c = v % s->w;
    double best = INFINITY;
    *parent = -1;
    for (int j = 0; j < 8; j++) {
        if (!is_edge(s->known, s->h, s->w, r, c, j)) continue;
        int64_t u = (r + DR[j]) * s->w + c + DC[j];
        if (!s->done[u]) continue;
        double nd = s->dist[u] + (DIAG[j] ? SQRT2 : 1.0);
        if (nd < best) {
            best = nd;
            *parent = u;
            *diag = DIAG[j];
        }
    }
    return best;
}

static int entry_order(const void *a, const void *b) {
    const Entry *x = a, *y = b;
    if (x->key != y->key) return x->key < y->key ? -1 : 1;
    return (x->cell > y->cell) - (x->cell < y->cell);
}

/* Compact a queue's entries [head, tail) to its start, keeping those of unsettled cells whose key is
 * their value (the best entry of each; the others can only be stale) and whose parent kept its value
 * (done 2: settled again lower by the repair, which noted its entries anew): the kept keys are the
 * pushed ones, so they stay in order. Returns how many are kept. */
static int64_t compact_queue(const Search *s, int32_t *q, int64_t head, int64_t tail, double edge) {
    int64_t m = 0;
    for (int64_t i = head; i < tail; i++) {
        int32_t v = q[2 * i];
        if (s->done[v] || (q[2 * i + 1] >= 0 && s->done[q[2 * i + 1]] == 2) ||
            entry_key(s->dist, q + 2 * i, edge) != s->dist[v])
            continue;
        q[2 * m] = v;
        q[2 * m + 1] = q[2 * i + 1];
        m++;
    }
    return m;
}

/* Merge the sorted entries `add` (n_add of them, their keys in `key`) into queue q's sorted first m
 * entries, from the back; returns the new count. */
static int64_t merge_queue(const Search *s, int32_t *q, int64_t m, const Entry *add, int64_t n_add, double edge) {
    int64_t i = m - 1, j = n_add - 1, o = m + n_add - 1;
    while (j >= 0) {
        if (i >= 0 && entry_key(s->dist, q + 2 * i, edge) > add[j].key) {
            q[2 * o] = q[2 * i];
            q[2 * o + 1] = q[2 * i + 1];
            i--;
        } else {
            q[2 * o] = add[j].cell;
            q[2 * o + 1] = add[j].parent;
            j--;
        }
        o--;
    }
    return m + n_add;
}

/* Note that v's value became nd through its settled neighbour u: a queue entry to add unless v settles. */
static int note_entry(Entry **list, int64_t *n, int64_t *cap, double nd, int64_t v, int64_t u) {
    if (*n == *cap) {
        int64_t c = *cap ? 2 * *cap : 1024;
        Entry *a = realloc(*list, (size_t)c * sizeof(Entry));
        if (!a) return -1;
        *list = a;
        *cap = c;
    }
    (*list)[*n].key = nd;
    (*list)[*n].cell = (int32_t)v;
    (*list)[(*n)++].parent = (int32_t)u;
    return 0;
}

/* Repair a search after its map (s->known, already the grown map) gained the free cells `cells`.
 * Every cell settled so far is at most r0, the least key still queued. Values below r0 are brought
 * down to the grown map's (a Dijkstra from the changed cells, in key order) and settled; the queues
 * keep the best entry of every unsettled cell, old or noted during the repair (all keys >= r0), in
 * key order, so that fx_search_run goes on as a fresh search on the grown map would. Returns the
 * number of queued entries, -1 when out of memory (the search is then unusable: reset it). */
int64_t fx_search_extend(Search *s, const int32_t *cells, int64_t k) {
    const uint8_t *known = s->known;
    const int64_t h = s->h, w = s->w;
    double *dist = s->dist;
    uint8_t *done = s->done;
    double r0 = INFINITY;
    if (s->s_head < s->s_tail) r0 = entry_key(dist, s->sq + 2 * s->s_head, 1.0);
    if (s->g_head < s->g_tail && entry_key(dist, s->gq + 2 * s->g_head, SQRT2) < r0)
        r0 = entry_key(dist, s->gq + 2 * s->g_head, SQRT2);
    Heap heap = {NULL, 0, 0};
    Entry *lists[3] = {NULL, NULL, NULL}; /* noted straight and diagonal entries, cells the repair settled */
    int64_t n_list[3] = {0, 0, 0}, cap_list[3] = {0, 0, 0}, n_s, n_g;
    for (int64_t i = 0; i < k; i++) {
        int64_t r = cells[i] / w, c = cells[i] % w;
        for (int j = -1; j < 8; j++) { /* the new cell and its neighbours: every new edge ends there */
            int64_t rr = j < 0 ? r : r + DR[j], cc = j < 0 ? c : c + DC[j];
            if (rr < 0 || cc < 0 || rr >= h || cc >= w || known[rr * w + cc] != 0) continue;
            int64_t v = rr * w + cc, parent;
            int diag = 0;
            double best = settled_best(s, v, &parent, &diag);
            if (best < dist[v]) {
                if (isinf(dist[v])) s->touched[s->n_touched++] = (int32_t)v;
                dist[v] = best;
                if (best < r0 ? heap_push(&heap, best, v) : note_entry(&lists[diag], &n_list[diag], &cap_list[diag],
                                                                       best, v, parent))
                    goto oom;
            }
        }
    }
    while (heap.n > 0) {
        Entry e = heap_pop(&heap);
        int64_t u = e.cell;
        if (e.key > dist[u]) continue;
        done[u] = 2; /* settled by the repair (each cell once: later keys are larger); 1 again below */
        if (note_entry(&lists[2], &n_list[2], &cap_list[2], e.key, u, -1)) goto oom;
        int64_t r = u / w, c = u % w;
        for (int j = 0; j < 8; j++) {
            if (!is_edge(known, h, w, r, c, j)) continue;
            int64_t v = (r + DR[j]) * w + c + DC[j];
            double nd = e.key + (DIAG[j] ? SQRT2 : 1.0);
            if (nd < dist[v]) {
                if (isinf(dist[v])) s->touched[s->n_touched++] = (int32_t)v;
                dist[v] = nd;
                if (nd < r0 ? heap_push(&heap, nd, v)
                            : note_entry(&lists[DIAG[j]], &n_list[DIAG[j]], &cap_list[DIAG[j]], nd, v, u))
                    goto oom;
            } else if (nd == dist[v] && !done[v]) { /* u's lower value rounds to the same key: re-note it */
                if (note_entry(&lists[DIAG[j]], &n_list[DIAG[j]], &cap_list[DIAG[j]], nd, v, u)) goto oom;
            }
        }
    }
    n_s = compact_queue(s, s->sq, s->s_head, s->s_tail, 1.0);
    n_g = compact_queue(s, s->gq, s->g_head, s->g_tail, SQRT2);
    for (int64_t i = 0; i < n_list[2]; i++) done[lists[2][i].cell] = 1;
    for (int d = 0; d < 2; d++) { /* the noted entries that are still their cell's best */
        int64_t m = 0;
        for (int64_t i = 0; i < n_list[d]; i++)
            if (!done[lists[d][i].cell] && lists[d][i].key == dist[lists[d][i].cell]) lists[d][m++] = lists[d][i];
        qsort(lists[d], (size_t)m, sizeof(Entry), entry_order);
        n_list[d] = m;
    }
    s->s_tail = merge_queue(s, s->sq, n_s, lists[0], n_list[0], 1.0);
    s->g_tail = merge_queue(s, s->gq, n_g, lists[1], n_list[1], SQRT2);
    s->s_head = s->g_head = 0;
    free(heap.a);
    for (int d = 0; d < 3; d++) free(lists[d]);
    return s->s_tail + s->g_tail;
oom:
    free(heap.a);
    for (int d = 0; d < 3; d++) free(lists[d]);
    return -1;
}
