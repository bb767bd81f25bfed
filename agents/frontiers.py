"""Frontiers: known free cells with an unknown 8-neighbour, clustered 8-connectedly.

Each cluster has a size, a centroid and a representative cell (the cluster cell
closest to the centroid, so it always lies on the frontier itself).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from agents._native import lib, ptr
from world.grid import FREE, UNKNOWN, Cell


@dataclass(frozen=True)
class Frontiers:
    """All frontier clusters of one map.

    ``cells`` holds the flat index of every frontier cell, ``cluster`` its cluster id
    (0..k-1, clusters ordered by their smallest flat index), ``sizes`` / ``centroids``
    / ``representatives`` one row per cluster.
    """

    shape: tuple[int, int]
    cells: np.ndarray
    cluster: np.ndarray
    sizes: np.ndarray
    centroids: np.ndarray
    representatives: np.ndarray

    def __len__(self) -> int:
        return len(self.sizes)

    @property
    def mask(self) -> np.ndarray:
        """Boolean map of frontier cells."""
        m = np.zeros(self.shape[0] * self.shape[1], dtype=bool)
        m[self.cells] = True
        return m.reshape(self.shape)

    def keep(self, clusters: np.ndarray) -> Frontiers:
        """Only the clusters whose ids are in ``clusters`` (renumbered 0..)."""
        clusters = np.asarray(clusters, dtype=np.int64)
        remap = np.full(len(self.sizes), -1, dtype=np.int64)
        remap[clusters] = np.arange(clusters.size)
        sel = remap[self.cluster] >= 0
        return Frontiers(self.shape, self.cells[sel], remap[self.cluster[sel]], self.sizes[clusters],
                         self.centroids[clusters], self.representatives[clusters])


_UNKNOWN_BYTE = bytes([UNKNOWN])


def is_frontier(known: np.ndarray, cell: Cell) -> bool:
    """Whether one cell is a frontier cell; cheap enough to check every step (every robot's goal is checked
    at every step: a uint8 map's 3 x 3 window is searched as 9 bytes, 3x faster than a numpy comparison)."""
    r, c = cell
    if known[r, c] != FREE:
        return False
    window = known[max(r - 1, 0): r + 2, max(c - 1, 0): c + 2]
    if known.dtype == np.uint8:
        return _UNKNOWN_BYTE in window.tobytes()
    return bool(np.any(window == UNKNOWN))


def _label(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices (raster order) of the set cells of ``mask`` and their 8-connected cluster ids.

    Cluster ids follow the raster order of each cluster's first cell, as ``ndimage.label``.
    """
    h, w = mask.shape
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    label = np.full(h * w, -1, dtype=np.int32)  # int32 scratch: half the memory on a large map
    stack = np.empty(h * w, dtype=np.int32)
    cells = np.empty(h * w, dtype=np.int32)
    ids = np.empty(h * w, dtype=np.int32)
    n = lib.fx_label(ptr(m), h, w, ptr(label), ptr(stack), ptr(cells), ptr(ids))
    return cells[:n].astype(np.int64), ids[:n].astype(np.int64)


def frontier_mask(known: np.ndarray) -> np.ndarray:
    """Free cells with at least one unknown 8-neighbour (beyond the map border counts as known)."""
    u = np.zeros((known.shape[0] + 2, known.shape[1] + 2), dtype=bool)
    u[1:-1, 1:-1] = known == UNKNOWN
    rows = u[:-2] | u[1:-1] | u[2:]
    near = rows[:, :-2] | rows[:, 1:-1] | rows[:, 2:]
    return (known == FREE) & near


def detect_frontiers(known: np.ndarray) -> Frontiers:
    """Find and cluster the frontier cells of ``known`` (a 0/1/2 map)."""
    h, w = known.shape
    free = known == FREE
    rows = np.flatnonzero(free.any(axis=1))
    if rows.size == 0:
        return _empty(known.shape)
    cols = np.flatnonzero(free.any(axis=0))
    # Frontiers lie inside the bounding box of the known free cells; its unknown
    # neighbours lie at most one cell outside it.
    r0, r1 = max(rows[0] - 1, 0), min(rows[-1] + 2, h)
    c0, c1 = max(cols[0] - 1, 0), min(cols[-1] + 2, w)
    local, lab = _label(frontier_mask(known[r0:r1, c0:c1]))
    if local.size == 0:
        return _empty(known.shape)
    k = int(lab.max()) + 1
    ys, xs = local // (c1 - c0) + r0, local % (c1 - c0) + c0
    flat = ys * w + xs
    sizes = np.bincount(lab, minlength=k)
    cy = np.bincount(lab, weights=ys, minlength=k) / sizes
    cx = np.bincount(lab, weights=xs, minlength=k) / sizes
    d2 = (ys - cy[lab]) ** 2 + (xs - cx[lab]) ** 2
    order = np.lexsort((d2, lab))
    first = order[np.r_[0, np.flatnonzero(np.diff(lab[order])) + 1]]
    reps = np.stack([ys[first], xs[first]], axis=1)
    return Frontiers(known.shape, flat, lab, sizes, np.stack([cy, cx], axis=1), reps)


def _empty(shape: tuple[int, int]) -> Frontiers:
    z = np.zeros(0, dtype=np.int64)
    return Frontiers(shape, z, z, z, np.zeros((0, 2)), np.zeros((0, 2), dtype=np.int64))


def disk(radius: int) -> np.ndarray:
    """Boolean (2r+1, 2r+1) mask of the cells within ``radius`` of the centre."""
    y, x = np.ogrid[-radius: radius + 1, -radius: radius + 1]
    return y * y + x * x <= radius * radius


@lru_cache(maxsize=8)
def disk_cells(radius: int) -> int:
    """Number of cells of :func:`disk` (``radius``): the most :func:`unknown_within` can count."""
    return int(disk(radius).sum())


def unknown_within(known: np.ndarray, cells: np.ndarray, radius: int) -> np.ndarray:
    """Number of UNKNOWN cells of ``known`` within ``radius`` of each of ``cells`` (k, 2).

    Cells beyond the map border count as known. Counted in C over the disk's rows at each
    cell, so a decision pays for its few candidate cells, not for a whole-map convolution.
    """
    pts = np.ascontiguousarray(np.asarray(cells, dtype=np.int64).reshape(-1, 2))
    kn = np.ascontiguousarray(known, dtype=np.uint8)
    out = np.empty(len(pts))
    lib.fx_unknown_within(ptr(kn), kn.shape[0], kn.shape[1], ptr(pts), len(pts), int(radius), ptr(out))
    return out
