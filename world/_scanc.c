/* The sensor's ray walk in C (world/sensor.py loads it with ctypes).
 *
 * Each ray is a row of precomputed cell offsets into the padded ground truth; a ray
 * sees its cells in order up to and including the first cell that is not free.
 * Every cell seen is marked in `hit` by its id (several rays share a cell), so the
 * caller gets each visible cell once, in id order, exactly as the numpy version did. The rays' offsets and ids
 * are int32 (world/sensor.py checks they fit): half the memory to walk, and the walk is most of a scan.
 */
#include <stdint.h>

void sc_rays(const uint8_t *padded, int64_t base, const int32_t *ray_off, const int32_t *ids,
             const int64_t *lengths, int64_t n_rays, int64_t stride, uint8_t free_value, uint8_t *hit) {
    for (int64_t i = 0; i < n_rays; i++) {
        const int32_t *off = ray_off + i * stride, *id = ids + i * stride;
        for (int64_t j = 0; j < lengths[i]; j++) {
            hit[id[j]] = 1;
            if (padded[base + off[j]] != free_value) break;
        }
    }
}

/* The cells marked in `hit`, in id order, that are inside the map (not UNKNOWN, the
 * padding and the outside): their flat map indices and true states. Returns how many;
 * `hit` is all zero again on return, ready for the next scan. */
int64_t sc_gather(const uint8_t *padded, int64_t base, int64_t origin, uint8_t *hit, int64_t n_cells,
                  const int64_t *cell_off_padded, const int64_t *cell_off, uint8_t unknown_value,
                  int64_t *flat, uint8_t *states) {
    int64_t k = 0;
    for (int64_t c = 0; c < n_cells; c++) {
        if (!hit[c]) continue;
        hit[c] = 0;
        uint8_t s = padded[base + cell_off_padded[c]];
        if (s == unknown_value) continue;
        flat[k] = origin + cell_off[c];
        states[k++] = s;
    }
    return k;
}

/* Reveal the `k` cells `flat` in a robot's local map: each one still UNKNOWN there takes its true
 * state and is listed in `out`. Returns how many were new. */
int64_t sc_reveal(const int64_t *flat, int64_t k, const uint8_t *truth, uint8_t *local, uint8_t unknown_value,
                  int64_t *out) {
    int64_t n = 0;
    for (int64_t i = 0; i < k; i++) {
        int64_t f = flat[i];
        if (local[f] != unknown_value) continue;
        local[f] = truth[f];
        out[n++] = f;
    }
    return n;
}

/* Count the `k` cells `flat` as observed by one robot (`mine`) and by anyone (`any`), flags set on the way:
 * counts[0] += cells new to the robot, counts[1] += cells new to everyone. */
void sc_observe(const int64_t *flat, int64_t k, uint8_t *mine, uint8_t *any, int64_t *counts) {
    int64_t own = 0, all = 0;
    for (int64_t i = 0; i < k; i++) {
        int64_t f = flat[i];
        if (mine[f]) continue;
        mine[f] = 1;
        own++;
        if (!any[f]) {
            any[f] = 1;
            all++;
        }
    }
    counts[0] += own;
    counts[1] += all;
}

/* A scanner's fixed arguments (world/_native.py mirrors this layout as `ScanArgs`). */
typedef struct {
    const uint8_t *padded;          /* the ground truth padded by the range with UNKNOWN, flat */
    const int32_t *ray_off, *ids;
    const int64_t *lengths;
    int64_t n_rays, stride;
    uint8_t *hit;                   /* scratch, all zero between calls */
    int64_t n_cells;
    const int64_t *cell_off_padded, *cell_off;
    uint8_t free_value, unknown_value;
    int64_t range, row_stride;      /* the sensor range (the padding) and the padded map's row length */
} sc_scan_args;

/* One robot's sensing from one pose in one pass, as sc_rays, sc_gather, sc_reveal and sc_observe in a row would
 * do it: every visible cell inside the map, in id order, is revealed in `local` (those that were UNKNOWN there
 * listed in `out`) and flagged in `mine` and `any` (counts[0] = new to the robot, counts[1] = new to anyone).
 * The two halves touch different arrays, so doing both per cell changes nothing. Returns how many cells `local`
 * gained. */
int64_t sc_sense(const sc_scan_args *a, int64_t base, int64_t origin, uint8_t *local, uint8_t *mine, uint8_t *any,
                 int64_t *out, int64_t *counts) {
    const uint8_t *padded = a->padded;
    uint8_t *hit = a->hit;
    sc_rays(padded, base, a->ray_off, a->ids, a->lengths, a->n_rays, a->stride, a->free_value, hit);
    int64_t n = 0, own = 0, all = 0;
    for (int64_t c = 0; c < a->n_cells; c++) {
        if (!hit[c]) continue;
        hit[c] = 0;
        uint8_t s = padded[base + a->cell_off_padded[c]];
        if (s == a->unknown_value) continue;
        int64_t f = origin + a->cell_off[c];
        if (local[f] == a->unknown_value) {
            local[f] = s;
            out[n++] = f;
        }
        if (!mine[f]) {
            mine[f] = 1;
            own++;
            if (!any[f]) {
                any[f] = 1;
                all++;
            }
        }
    }
    counts[0] = own;
    counts[1] = all;
    return n;
}

/* Fusion of the `k` cells `cells` (each revealed by some robot) into the fused map and the `n` local maps of `hw`
 * cells each: each takes its true state; map_version[u] goes up by one where robot u's map learned a cell. */
void sc_fuse(const int64_t *cells, int64_t k, const uint8_t *truth, uint8_t *fused, uint8_t *local, int64_t n,
             int64_t hw, uint8_t unknown_value, int64_t *map_version) {
    for (int64_t i = 0; i < k; i++) fused[cells[i]] = truth[cells[i]];
    for (int64_t u = 0; u < n; u++) {
        uint8_t *map = local + u * hw;
        int gained = 0;
        for (int64_t i = 0; i < k; i++) {
            int64_t f = cells[i];
            if (map[f] == unknown_value) {
                map[f] = truth[f];
                gained = 1;
            }
        }
        map_version[u] += gained;
    }
}

/* Whether a robot may move from (ar, ac) to (br, bc) in one step on the (h, w) mask `free`: 8-connected, both cells
 * free and inside, and a diagonal only with both orthogonal neighbours free (world.grid.is_valid_move). */
static int valid_move(const uint8_t *free, int64_t h, int64_t w, int64_t ar, int64_t ac, int64_t br, int64_t bc) {
    int64_t dr = br - ar, dc = bc - ac;
    int64_t adr = dr < 0 ? -dr : dr, adc = dc < 0 ? -dc : dc;
    if ((adr > adc ? adr : adc) != 1) return 0;
    if (br < 0 || br >= h || bc < 0 || bc >= w || ar < 0 || ar >= h || ac < 0 || ac >= w) return 0;
    if (!free[ar * w + ac] || !free[br * w + bc]) return 0;
    if (dr && dc) return free[(ar + dr) * w + ac] && free[ar * w + ac + dc];
    return 1;
}

/* One step of every robot u with has[u], in id order, as World.move would take them: if the move from
 * (moves[4u], moves[4u+1]) to (moves[4u+2], moves[4u+3]) is legal on the (h, w) mask `free`, the robot senses
 * at its new cell (sc_sense into row u of `local` and `mine`; the cells its map gained go to out + u * n_cells,
 * their number to n_new[u], its counts to counts[2u], counts[2u+1]) and status[u] = 1; otherwise status[u] = 0.
 * Robots without a move get status 0 and are not touched. */
void sc_move_all(const sc_scan_args *a, const uint8_t *free, int64_t h, int64_t w, int64_t n, const int64_t *moves,
                 const uint8_t *has, uint8_t *local, uint8_t *mine, uint8_t *any, int64_t *out, int64_t *n_new,
                 int64_t *counts, uint8_t *status) {
    int64_t hw = h * w;
    for (int64_t u = 0; u < n; u++) {
        const int64_t *m = moves + 4 * u;
        status[u] = has[u] && valid_move(free, h, w, m[0], m[1], m[2], m[3]);
        n_new[u] = 0;
        counts[2 * u] = counts[2 * u + 1] = 0;
        if (!status[u]) continue;
        int64_t base = (m[2] + a->range) * a->row_stride + m[3] + a->range;
        n_new[u] = sc_sense(a, base, m[2] * w + m[3], local + u * hw, mine + u * hw, any, out + u * a->n_cells,
                            counts + 2 * u);
    }
}

/* Every robot walks its path, one cell a step, as World.move_all and World.end_step in a loop would with fusion
 * every step over perfect links (the training environment's decision): at each step every robot u that has
 * cells left on its path and has not been refused moves to the next one, in id order (refused, if it is not
 * alive or the move is not one legal step: rejected[u] = 1 and its path ends there), senses there (its cells
 * written at `fusing`, one robot after the other, for the step's fusion), and its distance, moves, observed
 * cells, the known count, map version, gain (cells new to anyone) and seen_again (new to it, not to anyone)
 * grow as World.move_all books them; then the step's new cells are fused (sc_fuse) and the step recorded:
 * every robot's distance at step_distance[t * n + u], the known count, the observed cells' sum and robot 0's
 * moves. The walk stops when no robot moved, after `max_moves` steps, or once known / n_explorable reaches
 * `target`. `path` holds every robot's cells as (row, col) pairs, robot u's from offsets[u] to offsets[u + 1]
 * (its first the cell it stands on); poses[u] is where robot u stands, walked[u] how many cells it went (both
 * updated). Returns the number of steps. */
int64_t sc_walk(const sc_scan_args *a, const uint8_t *free, int64_t h, int64_t w, int64_t n, const int64_t *path,
                const int64_t *offsets, const uint8_t *alive, int64_t max_moves, int64_t n_explorable, double target,
                double diagonal, uint8_t *local, uint8_t *mine, uint8_t *any, const uint8_t *truth, uint8_t *fused,
                int64_t *fusing, int64_t *map_version, int64_t *poses, int64_t *walked, int64_t *rejected,
                int64_t *gain, int64_t *seen_again, double *distance, int64_t *moves, int64_t *observed,
                int64_t *known, double *step_distance, int64_t *step_known, int64_t *step_observed,
                int64_t *step_moves0) {
    int64_t hw = h * w, steps = 0;
    while (steps < max_moves) {
        int moved = 0;
        int64_t k = 0;
        for (int64_t u = 0; u < n; u++) {
            int64_t i = offsets[u] + 1 + walked[u];
            if (rejected[u] || i >= offsets[u + 1]) continue;
            int64_t *from = poses + 2 * u;
            int64_t r = path[2 * i], c = path[2 * i + 1];
            if (!alive[u] || !valid_move(free, h, w, from[0], from[1], r, c)) {
                rejected[u] = 1;
                continue;
            }
            int64_t counts[2];
            int64_t base = (r + a->range) * a->row_stride + c + a->range;
            int64_t got = sc_sense(a, base, r * w + c, local + u * hw, mine + u * hw, any, fusing + k, counts);
            k += got;
            distance[u] += (from[0] != r && from[1] != c) ? diagonal : 1.0;
            moves[u] += 1;
            observed[u] += counts[0];
            *known += counts[1];
            map_version[u] += got > 0;
            gain[u] += counts[1];
            seen_again[u] += counts[0] - counts[1];
            from[0] = r;
            from[1] = c;
            walked[u] += 1;
            moved = 1;
        }
        if (!moved) break;
        if (k) sc_fuse(fusing, k, truth, fused, local, n, hw, a->unknown_value, map_version);
        int64_t seen = 0;
        for (int64_t u = 0; u < n; u++) {
            step_distance[steps * n + u] = distance[u];
            seen += observed[u];
        }
        step_known[steps] = *known;
        step_observed[steps] = seen;
        step_moves0[steps] = moves[0];
        steps++;
        if ((double)*known / (double)n_explorable >= target) break;
    }
    return steps;
}
