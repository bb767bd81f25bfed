"""A robot's view of its options at one decision: reachable frontiers and their path costs.

:func:`survey` runs frontier detection and one distance field from the robot's pose
over the known free cells of its local map; policies pick a goal from it and
:func:`path_to` turns the goal into a path (an optimal 8-connected path, as A*'s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.frontiers import Frontiers, detect_frontiers
from agents.gridsearch import distance_field, extract_path
from world.grid import Cell


@dataclass(frozen=True)
class Survey:
    """Frontier clusters reachable from ``pose``, with path costs from ``dist``.

    ``cluster_cost[k]`` is the cost to the nearest cell of cluster k and
    ``cluster_goal[k]`` that cell. Clusters smaller than the minimum size are left
    out unless no larger one is reachable.
    """

    known: np.ndarray
    pose: Cell
    frontiers: Frontiers
    dist: np.ndarray
    cluster_cost: np.ndarray
    cluster_goal: np.ndarray

    def __len__(self) -> int:
        return len(self.frontiers)


def survey(known: np.ndarray, pose: Cell, min_size: int = 1) -> Survey:
    """Frontier clusters reachable from ``pose`` on the map ``known``, and their path costs."""
    fr = detect_frontiers(known)
    dist = distance_field(known, pose)
    costs = dist.ravel()[fr.cells]
    costs[fr.cells == pose[0] * known.shape[1] + pose[1]] = np.inf  # never the robot's own cell
    reachable = np.zeros(len(fr), dtype=bool)
    reachable[fr.cluster[np.isfinite(costs)]] = True
    keep = np.flatnonzero(reachable & (fr.sizes >= min_size))
    if keep.size == 0:
        keep = np.flatnonzero(reachable)
    return _reachable(known, pose, fr, dist, costs, keep)


def _reachable(known: np.ndarray, pose: Cell, cand: Frontiers, dist: np.ndarray, costs: np.ndarray,
               keep: np.ndarray) -> Survey:
    """Restrict ``cand`` to the clusters ``keep`` and find each one's nearest cell."""
    sel = np.isin(cand.cluster, keep)
    fr = cand.keep(keep)
    cells, cl, c = cand.cells[sel], fr.cluster, costs[sel]
    order = np.lexsort((cells, c, cl))
    first = order[np.r_[0, np.flatnonzero(np.diff(cl[order])) + 1]] if order.size else order
    return Survey(known, pose, fr, dist, c[first], cells[first])


def cell_of(flat: int, shape: tuple[int, int]) -> Cell:
    """(row, col) of a flat index."""
    return int(flat // shape[1]), int(flat % shape[1])


def path_to(s: Survey, goal: Cell) -> np.ndarray:
    """Shortest path (k, 2) from the survey's pose to ``goal``; empty if unreachable."""
    return extract_path(s.dist, s.known, goal)
