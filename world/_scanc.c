/* The sensor's ray walk in C (world/sensor.py loads it with ctypes).
 *
 * Each ray is a row of precomputed cell offsets into the padded ground truth; a ray
 * sees its cells in order up to and including the first cell that is not free.
 * Every cell seen is marked in `hit` by its id (several rays share a cell), so the
 * caller gets each visible cell once, in id order, exactly as the numpy version did.
 */
#include <stdint.h>

void sc_rays(const uint8_t *padded, int64_t base, const int64_t *ray_off, const int64_t *ids,
             const int64_t *lengths, int64_t n_rays, int64_t stride, uint8_t free_value, uint8_t *hit) {
    for (int64_t i = 0; i < n_rays; i++) {
        const int64_t *off = ray_off + i * stride, *id = ids + i * stride;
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
