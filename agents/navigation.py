"""A robot's view of its options at one decision: reachable frontiers and their path costs.

:func:`survey` runs frontier detection and one distance field from the robot's pose
over the known free cells of its local map; policies pick a goal from it and
:func:`path_to` turns the goal into a path (an optimal 8-connected path, as A*'s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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

    @property
    def complete(self) -> bool:
        """Whether every reachable cell is settled (the survey is the full one)."""
        return self.search.status == 2

    def nearest(self, k: int = 1) -> Survey:
        """The survey once the ``k`` nearest clusters of ``min_size`` cells (and every tie) are settled;
        ``k = 0``: once every reachable cell is (the full survey)."""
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

    def _big(self) -> np.ndarray:
        c = self.search.clusters()
        return np.isfinite(c["cost"]) & (c["size"] >= self.min_size)

    def path(self, goal: Cell) -> tuple[np.ndarray, float]:
        """Shortest path (k, 2) from the pose to ``goal`` (empty if unreachable) and its cost."""
        return self.search.path(goal), self.search.cost(goal)

    def survey(self, field: bool = False) -> Survey:
        """The clusters settled so far (all of them once the search is complete) as a :class:`Survey`;
        ``field``: with the distance field of the settled cells (a copy, ``inf`` elsewhere)."""
        c = self.search.clusters()
        reached = np.isfinite(c["cost"])
        keep = np.flatnonzero(reached & (c["size"] >= self.min_size))
        if keep.size == 0:
            keep = np.flatnonzero(reached)
        keep = keep[np.argsort(c["first"][keep])]
        remap = np.full(c["size"].size, -1, dtype=np.int64)
        remap[keep] = np.arange(keep.size)
        lab = remap[c["label"][c["cells"]]]
        sel = lab >= 0
        cells = c["cells"][sel].astype(np.int64)
        order = np.argsort(cells)
        w = self.known.shape[1]
        rep = c["rep"][keep].astype(np.int64)
        fr = Frontiers(self.known.shape, cells[order], lab[sel][order], c["size"][keep].astype(np.int64),
                       np.stack([c["cy"][keep], c["cx"][keep]], axis=1), np.stack([rep // w, rep % w], axis=1))
        return Survey(self.known, self.pose, fr, self.search.field() if field else None, c["cost"][keep].copy(),
                      c["goal"][keep].astype(np.int64))

    def close(self) -> None:
        """Give the search's buffers back."""
        self.search.close()

    def __enter__(self) -> Surveyor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def cluster_costs(s: Survey, pose: Cell) -> np.ndarray:
    """Path cost from ``pose`` to the nearest cell of every cluster of ``s`` (``inf``: unreachable).

    The search stops once every cluster is reached instead of settling the whole map.
    """
    label = _label_scratch(s.known.size)
    label[s.frontiers.cells] = s.frontiers.cluster
    k = len(s)
    cost, goal, size = np.full(k, np.inf), np.empty(k, dtype=np.int32), np.zeros(k, dtype=np.int32)
    try:
        with Search(s.known, pose, min_size=0, label=label, costs=(cost, goal, size)) as search:
            search.run(target=k)
    finally:
        label[s.frontiers.cells] = -1
    return cost


_LABELS: dict[int, np.ndarray] = {}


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
