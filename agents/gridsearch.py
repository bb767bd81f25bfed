"""Shortest paths on an 8-connected grid: Dijkstra distance fields and path extraction.

Maps are 0/1/2 arrays; only free cells (0) are passable. Moves cost 1 (straight) or
sqrt 2 (diagonal); a diagonal move needs both orthogonal neighbours free (no corner
cutting), the same rule as ``world.grid.is_valid_move``. One distance field from the
robot gives the path cost to every frontier at once; a path to any cell follows the
field downhill, so it is exactly as short as A*'s.

With only two edge lengths, Dijkstra needs no heap: two FIFO queues (one per
length) stay sorted by themselves, so every queue operation is O(1). The kernels
are compiled with numba; ``scripts/bench_search.py`` compares them with
``tcod.path.dijkstra2d``, ``scipy.sparse.csgraph.dijkstra`` and scikit-fmm.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from world.grid import Cell

_SQRT2 = math.sqrt(2.0)
_DR = np.array([-1, -1, -1, 0, 0, 1, 1, 1])
_DC = np.array([-1, 0, 1, -1, 1, -1, 0, 1])
_COST = np.array([_SQRT2, 1.0, _SQRT2, 1.0, 1.0, _SQRT2, 1.0, _SQRT2])
_DIAGONAL = np.array([True, False, True, False, False, True, False, True])


@numba.njit(cache=True, nogil=True)
def _is_frontier(known: np.ndarray, r: int, c: int) -> bool:
    h, w = known.shape
    if known[r, c] != 0:
        return False
    for rr in range(max(r - 1, 0), min(r + 2, h)):
        for cc in range(max(c - 1, 0), min(c + 2, w)):
            if known[rr, cc] == 2:
                return True
    return False


@numba.njit(cache=True, nogil=True)
def _frontier_cluster(known: np.ndarray, seed: int, limit: int, dropped: np.ndarray,
                      mark: np.ndarray, visited: np.ndarray) -> int:
    """Visit up to ``limit`` cells of the 8-connected frontier cluster around ``seed``.

    Visited cells are flagged in ``mark`` and listed in ``visited``; returns their count.
    """
    h, w = known.shape
    mark[seed] = True
    visited[0] = seed
    head, tail = 0, 1
    while head < tail and tail < limit:
        u = visited[head]
        head += 1
        r, c = u // w, u % w
        for j in range(8):
            rr, cc = r + _DR[j], c + _DC[j]
            if rr < 0 or cc < 0 or rr >= h or cc >= w:
                continue
            v = rr * w + cc
            if not mark[v] and not dropped[v] and tail < limit and _is_frontier(known, rr, cc):
                mark[v] = True
                visited[tail] = v
                tail += 1
    return tail


@numba.njit(cache=True, nogil=True)
def _dijkstra(known: np.ndarray, sr: int, sc: int, min_cluster: int, dist: np.ndarray, done: np.ndarray,
              dropped: np.ndarray, mark: np.ndarray, visited: np.ndarray, touched: np.ndarray,
              queue_d: np.ndarray, queue_i: np.ndarray) -> tuple[int, int, int]:
    """Distances from (sr, sc) over the free cells of ``known``, written into ``dist`` (flat).

    With ``min_cluster`` > 0 the search stops at the nearest frontier cell (other than
    the start) whose 8-connected frontier cluster has at least ``min_cluster`` cells
    (else it falls back to the nearest frontier cell of any size); with 0 it settles
    every reachable cell. ``dist`` must be all inf and ``done``/``dropped``/``mark``
    all False on entry. Returns (goal or -1, cells touched, cells dropped): the first
    entries of ``touched`` list the cells whose ``dist``/``done`` were set, those of
    ``visited`` the dropped ones, so a caller can reset the buffers cheaply.
    """
    h, w = known.shape
    n = h * w
    start = sr * w + sc
    dist[start] = 0.0
    touched[0] = start
    n_touched = 1
    n_dropped = 0
    # Two FIFO queues, one per edge length: cells leave in order of distance, and
    # d(u) + length is non-decreasing within each queue, so no heap is needed.
    straight_d, straight_i = queue_d[0], queue_i[0]
    diag_d, diag_i = queue_d[1], queue_i[1]
    straight_d[0], straight_i[0] = 0.0, start
    s_head, s_tail, g_head, g_tail = 0, 1, 0, 0
    fallback = -1
    while s_head < s_tail or g_head < g_tail:
        if g_head == g_tail or (s_head < s_tail and straight_d[s_head] <= diag_d[g_head]):
            d, u = straight_d[s_head], straight_i[s_head]
            s_head += 1
        else:
            d, u = diag_d[g_head], diag_i[g_head]
            g_head += 1
        if done[u]:
            continue  # a stale entry: u was settled at a shorter distance
        done[u] = True
        r, c = u // w, u % w
        near_unknown = False
        for j in range(8):
            rr, cc = r + _DR[j], c + _DC[j]
            if rr < 0 or cc < 0 or rr >= h or cc >= w:
                continue
            state = known[rr, cc]
            if state == 2:
                near_unknown = True
            v = rr * w + cc
            if state != 0 or done[v]:
                continue
            if _DIAGONAL[j] and (known[r, cc] != 0 or known[rr, c] != 0):
                continue
            nd = d + _COST[j]
            if nd < dist[v]:
                if dist[v] == np.inf:
                    touched[n_touched] = v
                    n_touched += 1
                dist[v] = nd
                if _DIAGONAL[j]:
                    diag_d[g_tail], diag_i[g_tail] = nd, v
                    g_tail += 1
                else:
                    straight_d[s_tail], straight_i[s_tail] = nd, v
                    s_tail += 1
        if near_unknown and min_cluster > 0 and u != start and not dropped[u]:
            m = _frontier_cluster(known, u, min_cluster, dropped, mark, visited[n_dropped:])
            for i in range(m):
                mark[visited[n_dropped + i]] = False
            if m >= min_cluster:
                return u, n_touched, n_dropped
            if fallback < 0:
                fallback = u
            # A cluster too small to count: drop all its cells from the targets.
            m = _frontier_cluster(known, u, n, dropped, mark, visited[n_dropped:])
            for i in range(m):
                dropped[visited[n_dropped + i]] = True
                mark[visited[n_dropped + i]] = False
            n_dropped += m
    return fallback, n_touched, n_dropped


@numba.njit(cache=True, nogil=True)
def _reset(dist: np.ndarray, done: np.ndarray, dropped: np.ndarray, touched: np.ndarray, n_touched: int,
           visited: np.ndarray, n_dropped: int) -> None:
    for i in range(n_touched):
        dist[touched[i]] = np.inf
        done[touched[i]] = False
    for i in range(n_dropped):
        dropped[visited[i]] = False


class _Workspace:
    """Search buffers for one map size, reused across searches (reset after each)."""

    def __init__(self, shape: tuple[int, int]) -> None:
        n = shape[0] * shape[1]
        self.dist = np.full(n, np.inf)
        self.done = np.zeros(n, dtype=np.bool_)
        self.dropped = np.zeros(n, dtype=np.bool_)
        self.mark = np.zeros(n, dtype=np.bool_)
        self.visited = np.empty(n, dtype=np.int64)
        self.touched = np.empty(n, dtype=np.int64)
        # Each settled cell pushes at most 4 neighbours into each of the two queues.
        self.queue_d = np.empty((2, 4 * n + 1))
        self.queue_i = np.empty((2, 4 * n + 1), dtype=np.int64)

    def run(self, known: np.ndarray, start: Cell, min_cluster: int) -> tuple[int, int, int]:
        return _dijkstra(known, int(start[0]), int(start[1]), min_cluster, self.dist, self.done,
                         self.dropped, self.mark, self.visited, self.touched, self.queue_d, self.queue_i)

    def reset(self, n_touched: int, n_dropped: int) -> None:
        _reset(self.dist, self.done, self.dropped, self.touched, n_touched, self.visited, n_dropped)


_WORKSPACES: dict[tuple[int, int], _Workspace] = {}


def _workspace(shape: tuple[int, int]) -> _Workspace:
    ws = _WORKSPACES.get(shape)
    if ws is None:
        if len(_WORKSPACES) > 4:
            _WORKSPACES.clear()
        ws = _WORKSPACES[shape] = _Workspace(shape)
    return ws


@numba.njit(cache=True, nogil=True)
def _descend(dist: np.ndarray, known: np.ndarray, goal_r: int, goal_c: int) -> np.ndarray:
    """Cells from the field's source to the goal, following the field downhill."""
    h, w = dist.shape
    out = np.empty((64, 2), dtype=np.int64)
    r, c = goal_r, goal_c
    out[0, 0] = r
    out[0, 1] = c
    n = 1
    while dist[r, c] > 0.0:
        best = np.inf
        br, bc = -1, -1
        for j in range(8):
            rr, cc = r + _DR[j], c + _DC[j]
            if rr < 0 or cc < 0 or rr >= h or cc >= w or known[rr, cc] != 0:
                continue
            if _DIAGONAL[j] and (known[r, cc] != 0 or known[rr, c] != 0):
                continue
            val = dist[rr, cc] + _COST[j]
            if val < best:
                best = val
                br, bc = rr, cc
        if br < 0 or dist[br, bc] >= dist[r, c]:
            return out[:0]
        r, c = br, bc
        if n == out.shape[0]:
            out = np.concatenate((out, np.empty_like(out)))
        out[n, 0] = r
        out[n, 1] = c
        n += 1
    return out[:n][::-1].copy()


def distance_field(known: np.ndarray, start: Cell) -> np.ndarray:
    """Path cost from ``start`` to every cell over the free cells of ``known`` (``inf``: unreachable)."""
    _check_start(known, start)
    ws = _workspace(known.shape)
    _, n_touched, n_dropped = ws.run(known, start, 0)
    dist = ws.dist.reshape(known.shape).copy()
    ws.reset(n_touched, n_dropped)
    return dist


def nearest_frontier(known: np.ndarray, start: Cell, min_cluster: int = 1) -> tuple[Cell, np.ndarray, float] | None:
    """Path to the nearest frontier cell whose 8-connected frontier cluster has ``min_cluster`` cells.

    Falls back to the nearest frontier cell of any size; ``None`` when no frontier is
    reachable. Returns (goal, path from start to goal, path cost). The search stops
    at the goal, so it costs only the area within the goal's distance.
    """
    _check_start(known, start)
    ws = _workspace(known.shape)
    hit, n_touched, n_dropped = ws.run(known, start, max(int(min_cluster), 1))
    try:
        if hit < 0:
            return None
        dist = ws.dist.reshape(known.shape)
        goal = (int(hit // known.shape[1]), int(hit % known.shape[1]))
        return goal, _descend(dist, known, goal[0], goal[1]), float(dist[goal])
    finally:
        ws.reset(n_touched, n_dropped)


def extract_path(dist: np.ndarray, known: np.ndarray, goal: Cell) -> np.ndarray:
    """Shortest path (k, 2) from the field's source to ``goal``; empty if unreachable."""
    if not np.isfinite(dist[goal]):
        return np.empty((0, 2), dtype=np.int64)
    return _descend(dist, known, int(goal[0]), int(goal[1]))


def _check_start(known: np.ndarray, start: Cell) -> None:
    if known.dtype != np.uint8 or known.ndim != 2:
        raise TypeError("expected a 2-D uint8 map of cell states")
    if not (0 <= start[0] < known.shape[0] and 0 <= start[1] < known.shape[1]) or known[start] != 0:
        raise ValueError(f"start cell {start} is not a free cell of the map")
