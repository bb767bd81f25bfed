"""A robot's view of its options at one decision: reachable frontiers and their path costs.

:func:`survey` runs frontier detection and one distance field from the robot's pose
over the known free cells of its local map; policies pick a goal from it and
:func:`path_to` turns the goal into a path (an optimal 8-connected path, as A*'s).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from agents._native import lib, ptr
from agents.frontiers import Frontiers
from agents.gridsearch import Search, extract_path
from world.grid import Cell


@dataclass(frozen=True)
class Survey:
    """Frontier clusters reachable from ``pose``, with path costs from ``dist``.

    ``cluster_cost[k]`` is the cost to the nearest cell of cluster k and
    ``cluster_goal[k]`` that cell. Clusters smaller than the minimum size are left
    out unless no larger one is reachable. ``dist`` is ``None`` in the surveys of a
    :class:`Surveyor`, whose search gives paths instead (:meth:`Surveyor.path`).
    """

    known: np.ndarray
    pose: Cell
    frontiers: Frontiers
    dist: np.ndarray | None
    cluster_cost: np.ndarray
    cluster_goal: np.ndarray

    def __len__(self) -> int:
        return len(self.frontiers)

    @cached_property
    def goals(self) -> np.ndarray:
        """(k, 2) row/col of ``cluster_goal``, the cell a robot would drive to (computed once per survey)."""
        out = np.empty((len(self.cluster_goal), 2), dtype=np.int64)
        np.divmod(self.cluster_goal, self.known.shape[1], out=(out[:, 0], out[:, 1]))
        return out


def survey(known: np.ndarray, pose: Cell, min_size: int = 1) -> Survey:
    """Frontier clusters reachable from ``pose`` on the map ``known``, and their path costs."""
    with Surveyor(known, pose, min_size) as sv:
        sv.search.run()
        return sv.survey(field=True)


class Surveyor:
    """A :func:`survey` grown only as far as a policy needs: one search from the pose, paused and resumed.

    :meth:`nearest` settles cells until the ``k`` nearest clusters (of ``min_size`` cells) are
    known, :meth:`within` until every cluster within a path cost is; each returns the
    :class:`Survey` of the clusters found so far, exactly as :func:`survey` has them (same
    order, sizes, costs, goals) but without ``dist``: :meth:`path` gives the path to a goal
    from the search itself. A policy whose choice cannot lie beyond some cost decides
    without a full distance field. Frontier clusters are found by the search itself, so
    frontier cells the robot cannot reach are never looked at.
    """

    def __init__(self, known: np.ndarray, pose: Cell, min_size: int = 1) -> None:
        self.known, self.pose, self.min_size = known, (int(pose[0]), int(pose[1])), min_size
        self.search = Search(known, self.pose, flood=True, exclude_start=True, min_size=min_size)
        self.radius = 0.0
        self._big_count = -1

    @property
    def complete(self) -> bool:
        """Whether every reachable cell is settled (the survey is the full one)."""
        return self.search.status == 2

    def nearest(self, k: int = 1) -> Survey:
        """The survey once the ``k`` nearest clusters of ``min_size`` cells (and every tie) are settled;
        ``k = 0``: once every reachable cell is (the full survey).

        For the full survey it first counts the map's clusters of ``min_size`` cells: once the search
        has reached them all, settling farther cells cannot change the survey, so it stops there (the count
        costs a pass over the map, about a tenth of a full search: not worth it for a few nearest clusters).
        """
        if k == 0:
            k = self.big_clusters()
        if self.search.run(target=k) == 1:
            self.radius = float(np.max(self.search.clusters()["cost"][self._big()]))
            self.search.run(self.radius)
        return self.survey()

    def within(self, radius: float) -> Survey:
        """The survey once every cell within path cost ``radius`` is settled."""
        if radius > self.radius:
            self.radius = radius
            self.search.run(radius)
        return self.survey()

    def big_clusters(self) -> int:
        """Frontier clusters of at least ``min_size`` cells in the whole map, reachable or not."""
        if self._big_count < 0:
            self._big_count = count_big_clusters(self.known, self.min_size)
        return self._big_count

    def _big(self) -> np.ndarray:
        c = self.search.clusters()
        return np.isfinite(c["cost"]) & (c["size"] >= self.min_size)

    def path(self, goal: Cell) -> tuple[np.ndarray, float]:
        """Shortest path (k, 2) from the pose to ``goal`` (empty if unreachable) and its cost."""
        return self.search.path(goal), self.search.cost(goal)

    def survey(self, field: bool = False) -> Survey:
        """The clusters settled so far (all of them once the search is complete) as a :class:`Survey`;
        ``field``: with the distance field of the settled cells (a copy, ``inf`` elsewhere)."""
        st = self.search.state
        nc, nf = st.n_clusters, st.n_fcells
        ints, floats = np.empty(4 * nc + 2 * nf, dtype=np.int64), np.empty(3 * nc)
        at = ptr(_scratch(2 * nc + nf))  # order and renumbering (2 * nc int32), then the cells (nf)
        packed = lib.fx_survey_kept(self.search.ref, ptr(ints), ptr(floats), at, at + 8 * nc)
        k, m = packed & 0xFFFFFFFF, packed >> 32
        fr = Frontiers(self.known.shape, ints[4 * k: 4 * k + m], ints[4 * k + m: 4 * k + 2 * m], ints[:k],
                       floats[: 2 * k].reshape(k, 2), ints[k: 3 * k].reshape(k, 2))
        return Survey(self.known, self.pose, fr, self.search.field() if field else None, floats[2 * k: 3 * k],
                      ints[3 * k: 4 * k])

    def close(self) -> None:
        """Give the search's buffers back."""
        self.search.close()

    def __enter__(self) -> Surveyor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ClusterSearch:
    """A search from ``pose`` that tracks the path cost to every cluster of survey ``s``, grown on demand.

    ``cost[k]`` is exact once cluster k is reached (``inf`` before, and for good when unreachable);
    :meth:`reach` settles cells until ``j`` clusters are, and every cluster not reached by then is at
    least :attr:`reached_cost` away. One at a time (the cluster labels share one scratch map).
    """

    def __init__(self, s: Survey, pose: Cell) -> None:
        self.cells = s.frontiers.cells
        self.label = _label_scratch(s.known.size)
        self.label[self.cells] = s.frontiers.cluster
        k = len(s)
        self.cost, goal, size = np.full(k, np.inf), np.empty(k, dtype=np.int32), np.zeros(k, dtype=np.int32)
        self.search = Search(s.known, pose, min_size=0, label=self.label, costs=(self.cost, goal, size))

    def reach(self, j: int) -> bool:
        """Settle cells until ``j`` clusters are reached; ``False`` when the search ran out first."""
        return self.search.run(target=j) == 1

    @property
    def reached_cost(self) -> float:
        """The farthest reached cluster's cost: every cell nearer is settled."""
        finite = self.cost[np.isfinite(self.cost)]
        return float(finite.max()) if finite.size else 0.0

    def close(self) -> None:
        """Clear the labels and give the search's buffers back."""
        self.label[self.cells] = -1
        self.search.close()

    def __enter__(self) -> ClusterSearch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def cluster_costs(s: Survey, pose: Cell) -> np.ndarray:
    """Path cost from ``pose`` to the nearest cell of every cluster of ``s`` (``inf``: unreachable).

    The search stops once every cluster is reached instead of settling the whole map.
    """
    with ClusterSearch(s, pose) as cs:
        cs.reach(len(s))
        return cs.cost


_CENSUS: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def count_big_clusters(known: np.ndarray, min_size: int) -> int:
    """Number of 8-connected frontier clusters of ``known`` with at least ``min_size`` cells (one C pass)."""
    h, w = known.shape
    if (h, w) not in _CENSUS:
        if len(_CENSUS) > 4:
            _CENSUS.clear()
        _CENSUS[h, w] = (np.zeros(h * w, dtype=np.uint8), np.empty(2 * h * w, dtype=np.int32),
                         np.empty(w + 2, dtype=np.uint8))
    mark, stack, row = _CENSUS[h, w]
    return int(lib.fx_count_big_clusters(ptr(known), h, w, int(min_size), ptr(mark), ptr(stack), ptr(row)))


_LABELS: dict[int, np.ndarray] = {}
_SCRATCH = [np.empty(0, dtype=np.int32)]


def _scratch(n: int) -> np.ndarray:
    """An int32 work array of at least ``n`` entries for :meth:`Surveyor.survey`, reused (grown as needed)."""
    if _SCRATCH[0].size < n:
        _SCRATCH[0] = np.empty(max(n, 2 * _SCRATCH[0].size), dtype=np.int32)
    return _SCRATCH[0]


def _label_scratch(n: int) -> np.ndarray:
    """An all -1 int32 array of ``n`` entries, reused (callers set it back to -1)."""
    if n not in _LABELS:
        if len(_LABELS) > 4:
            _LABELS.clear()
        _LABELS[n] = np.full(n, -1, dtype=np.int32)
    return _LABELS[n]


def cell_of(flat: int, shape: tuple[int, int]) -> Cell:
    """(row, col) of a flat index."""
    return int(flat // shape[1]), int(flat % shape[1])


def path_to(s: Survey, goal: Cell) -> np.ndarray:
    """Shortest path (k, 2) from the survey's pose to ``goal``; empty if unreachable (surveys with ``dist``)."""
    if s.dist is None:
        raise ValueError("this survey has no distance field: take the path from its Surveyor")
    return extract_path(s.dist, s.known, goal)
