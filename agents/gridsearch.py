"""Shortest paths on an 8-connected grid: Dijkstra distance fields and path extraction.

Maps are 0/1/2 arrays; only free cells (0) are passable. Moves cost 1 (straight) or
sqrt 2 (diagonal); a diagonal move needs both orthogonal neighbours free (no corner
cutting), the same rule as ``world.grid.is_valid_move``. One distance field from the
robot gives the path cost to every frontier at once; a path to any cell follows the
field downhill, so it is exactly as short as A*'s.

With only two edge lengths, Dijkstra needs no heap: two FIFO queues (one per
length) stay sorted by themselves, so every queue operation is O(1). The kernels
are C (``agents/_gridc.c``); ``scripts/bench_search.py`` compares them with
``tcod.path.dijkstra2d``, ``scipy.sparse.csgraph.dijkstra`` and scikit-fmm.
"""

from __future__ import annotations

import ctypes

import numpy as np

from agents._native import SearchState, lib, ptr
from world.grid import Cell


class _Workspace:
    """Search buffers for one map size, reused across searches (reset after each).

    Indices are int32 (maps of up to 2^31 cells) and queue entries (cell, parent) pairs:
    on a 1000x1000 map this halves a robot's peak memory for a search.
    """

    def __init__(self, shape: tuple[int, int]) -> None:
        n = shape[0] * shape[1]
        if n >= 2**31:
            raise ValueError(f"map of {n} cells: the search supports fewer than 2^31")
        self.dist = np.full(n, np.inf)
        self.done = np.zeros(n, dtype=np.uint8)
        self.dropped = np.zeros(n, dtype=np.uint8)
        self.mark = np.zeros(n, dtype=np.uint8)
        self.visited = np.empty(n, dtype=np.int32)
        self.touched = np.empty(n, dtype=np.int32)
        # Each settled cell pushes at most 4 neighbours into each of the two queues. np.empty
        # maps pages lazily: only the entries a search writes become resident.
        self.queues = np.empty((2, 2 * (4 * n + 1)), dtype=np.int32)
        self.counts = np.zeros(2, dtype=np.int64)
        self._ptrs = [ptr(a) for a in (self.dist, self.done, self.dropped, self.mark, self.visited, self.touched)]
        self._queues = [self.queues[0].ctypes.data, self.queues[1].ctypes.data, ptr(self.counts)]

    def run(self, known: np.ndarray, start: Cell, min_cluster: int) -> int:
        h, w = known.shape
        return lib.fx_dijkstra(ptr(known), h, w, int(start[0]), int(start[1]), min_cluster, *self._ptrs,
                               *self._queues)

    def reset(self) -> None:
        lib.fx_reset(self._ptrs[0], self._ptrs[1], self._ptrs[2], self._ptrs[5], int(self.counts[0]),
                     self._ptrs[4], int(self.counts[1]))


_WORKSPACES: dict[tuple[int, int], _Workspace] = {}


def _workspace(shape: tuple[int, int]) -> _Workspace:
    ws = _WORKSPACES.get(shape)
    if ws is None:
        if len(_WORKSPACES) > 4:
            _WORKSPACES.clear()
        ws = _WORKSPACES[shape] = _Workspace(shape)
    return ws


def _descend(dist: np.ndarray, known: np.ndarray, goal: Cell) -> np.ndarray:
    """Cells from the field's source to ``goal`` following the field downhill; empty if it fails."""
    h, w = known.shape
    cap = 256
    while True:
        out = np.empty((cap, 2), dtype=np.int64)
        n = lib.fx_descend(ptr(dist), ptr(known), h, w, int(goal[0]), int(goal[1]), ptr(out), cap)
        if n >= 0:
            return out[:n][::-1].copy()
        cap *= 4


def distance_field(known: np.ndarray, start: Cell) -> np.ndarray:
    """Path cost from ``start`` to every cell over the free cells of ``known`` (``inf``: unreachable)."""
    _check_start(known, start)
    ws = _workspace(known.shape)
    ws.run(known, start, 0)
    dist = ws.dist.reshape(known.shape).copy()
    ws.reset()
    return dist


def nearest_frontier(known: np.ndarray, start: Cell, min_cluster: int = 1) -> tuple[Cell, np.ndarray, float] | None:
    """Path to the nearest frontier cell whose 8-connected frontier cluster has ``min_cluster`` cells.

    Falls back to the nearest frontier cell of any size; ``None`` when no frontier is
    reachable. Returns (goal, path from start to goal, path cost). The search stops
    at the goal, so it costs only the area within the goal's distance.
    """
    _check_start(known, start)
    ws = _workspace(known.shape)
    hit = ws.run(known, start, max(int(min_cluster), 1))
    try:
        if hit < 0:
            return None
        dist = ws.dist.reshape(known.shape)
        goal = (int(hit // known.shape[1]), int(hit % known.shape[1]))
        return goal, _descend(dist, known, goal), float(dist[goal])
    finally:
        ws.reset()


def extract_path(dist: np.ndarray, known: np.ndarray, goal: Cell) -> np.ndarray:
    """Shortest path (k, 2) from the field's source to ``goal``; empty if unreachable."""
    if not np.isfinite(dist[goal]):
        return np.empty((0, 2), dtype=np.int64)
    return _descend(np.ascontiguousarray(dist, dtype=np.float64), np.ascontiguousarray(known, dtype=np.uint8), goal)


def _check_start(known: np.ndarray, start: Cell) -> None:
    if known.dtype != np.uint8 or known.ndim != 2 or not known.flags.c_contiguous:
        raise TypeError("expected a C-contiguous 2-D uint8 map of cell states")
    if not (0 <= start[0] < known.shape[0] and 0 <= start[1] < known.shape[1]) or known[start] != 0:
        raise ValueError(f"start cell {start} is not a free cell of the map")


class _Buffers:
    """The buffers of one resumable search on a map of ``n`` cells (all reset when the search closes)."""

    def __init__(self, n: int) -> None:
        if n >= 2**31:
            raise ValueError(f"map of {n} cells: the search supports fewer than 2^31")
        self.dist = np.full(n, np.inf)
        self.done = np.zeros(n, dtype=np.uint8)
        self.touched = np.empty(n, dtype=np.int32)
        self.queues = np.empty((2, 2 * (4 * n + 1)), dtype=np.int32)
        self.clusters: tuple[np.ndarray, ...] | None = None
        # One C state per buffer set, its buffer addresses filled in once: a search sets only its own fields.
        self.state = SearchState()
        st = self.state
        st.dist, st.done, st.touched = ptr(self.dist), ptr(self.done), ptr(self.touched)
        st.sq, st.gq = self.queues[0].ctypes.data, self.queues[1].ctypes.data
        self.cluster_ptrs: tuple[int, ...] = ()

    def cluster_buffers(self) -> tuple[np.ndarray, ...]:
        """label (all -1), flooded cells, then per cluster: first cell, size, representative, goal, cy, cx, cost."""
        if self.clusters is None:
            n = self.dist.size
            ints = [np.empty(n, dtype=np.int32) for _ in range(5)]
            self.clusters = (np.full(n, -1, dtype=np.int32), *ints, np.empty(n), np.empty(n), np.empty(n))
            self.cluster_ptrs = tuple(a.ctypes.data for a in self.clusters)
        return self.clusters


_POOL: dict[int, list[_Buffers]] = {}
_POOL_KEEP = 16  # free buffer sets kept per map size


class Search:
    """A Dijkstra from ``start`` over the free cells of ``known`` that settles cells only as far as asked.

    Cells are settled in distance order, so after :meth:`run` every cell nearer than where it
    paused holds its final path cost, the same value as in :func:`distance_field`. With
    ``flood`` it also finds the frontier clusters it meets (:meth:`clusters`); with ``label``
    (cluster id per cell, -1 elsewhere) and ``costs`` (cost, goal, size arrays, one entry per
    cluster) it tracks the cost to each given cluster. Close it (or use ``with``) to return
    its buffers.
    """

    def __init__(self, known: np.ndarray, start: Cell, flood: bool = False, exclude_start: bool = False,
                 min_size: int = 1, label: np.ndarray | None = None,
                 costs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
        _check_start(known, start)
        self.known = known
        n = known.size
        if n not in _POOL and len(_POOL) > 4:
            _POOL.clear()
        free = _POOL.setdefault(n, [])
        self._buf = free.pop() if free else _Buffers(n)
        b = self._buf
        st = self.state = b.state
        st.known, st.h, st.w = known.ctypes.data, known.shape[0], known.shape[1]
        st.start, st.flood, st.exclude_start, st.min_size = start[0] * known.shape[1] + start[1], flood, \
            exclude_start, min_size
        arrays: tuple[np.ndarray, ...] = ()
        if flood:
            arrays = b.cluster_buffers()
            (st.label, st.fcells, st.c_first, st.c_size, st.c_rep, st.c_goal, st.c_cy, st.c_cx,
             st.c_cost) = b.cluster_ptrs
        elif label is not None and costs is not None:
            cost, goal, size = costs
            arrays = (label, np.empty(0, dtype=np.int32), np.empty(0, dtype=np.int32), size,
                      np.empty(0, dtype=np.int32), goal, np.empty(0), np.empty(0), cost)
            (st.label, st.fcells, st.c_first, st.c_size, st.c_rep, st.c_goal, st.c_cy, st.c_cx,
             st.c_cost) = (a.ctypes.data for a in arrays)
        else:
            st.label = None
        self._arrays = arrays
        self.ref = ctypes.byref(st)
        lib.fx_search_begin(self.ref)
        self.status = 0

    def run(self, limit: float = np.inf, target: int = 0, until: Cell | None = None) -> int:
        """Settle cells while the next one is at most ``limit`` away: 0 paused there, 1 after reaching
        ``target`` clusters of at least ``min_size`` cells, 2 all reachable cells settled, 3 ``until`` settled."""
        stop = -1 if until is None else until[0] * self.known.shape[1] + until[1]
        if self.status != 2:
            self.status = int(lib.fx_search_run(self.ref, float(limit), int(target), int(stop)))
        return self.status

    def extend(self, known: np.ndarray, new_free: np.ndarray) -> None:
        """Move the search onto ``known``, its map grown by the free cells ``new_free`` (flat int32
        indices; no free cell lost): afterwards it holds what a fresh search on ``known`` run as far holds."""
        _check_start(known, (self.state.start // known.shape[1], self.state.start % known.shape[1]))
        if known.shape != self.known.shape:
            raise ValueError("the grown map has another shape")
        self.known = known
        self.state.known = ptr(known)
        cells = np.ascontiguousarray(new_free, dtype=np.int32)
        if lib.fx_search_extend(self.ref, ptr(cells), cells.size) < 0:
            raise MemoryError("no memory to extend the search")
        self.status = 0

    def settled(self, cell: Cell) -> bool:
        """Whether ``cell`` has its final path cost."""
        return bool(self._buf.done[cell[0] * self.known.shape[1] + cell[1]])

    def cost(self, cell: Cell) -> float:
        """Path cost to ``cell``, settling cells up to it (``inf``: unreachable)."""
        if not self.settled(cell):
            self.run(until=cell)
        return float(self._buf.dist[cell[0] * self.known.shape[1] + cell[1]])

    def field(self) -> np.ndarray:
        """Path costs of the settled cells (``inf`` elsewhere), as a map."""
        out = np.full(self.known.shape, np.inf)
        lib.fx_search_export(self.ref, ptr(out))
        return out

    def path(self, goal: Cell) -> np.ndarray:
        """Shortest path (k, 2) from the start to ``goal``; empty if unreachable."""
        if not np.isfinite(self.cost(goal)):
            return np.empty((0, 2), dtype=np.int64)
        return _descend(self._buf.dist.reshape(self.known.shape), self.known, goal)

    def clusters(self) -> dict[str, np.ndarray]:
        """The flooded frontier clusters: their cells and per-cluster records (``flood`` searches)."""
        label, fcells, first, size, rep, goal, cy, cx, cost = self._arrays
        k, nf = self.state.n_clusters, self.state.n_fcells
        return {"label": label, "cells": fcells[:nf], "first": first[:k], "size": size[:k], "rep": rep[:k],
                "goal": goal[:k], "cy": cy[:k], "cx": cx[:k], "cost": cost[:k]}

    def close(self) -> None:
        """Reset the buffers and give them back to the pool."""
        if self._buf is None:
            return
        lib.fx_search_reset(self.ref)
        free = _POOL.setdefault(self.known.size, [])
        if len(free) < _POOL_KEEP:
            free.append(self._buf)
        self._buf = None

    def __enter__(self) -> Search:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
