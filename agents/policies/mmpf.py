"""MMPF: the multi-robot multi-target potential field of SMMR-Explore (Yu et al., ICRA 2021)."""

from __future__ import annotations

import numpy as np

from agents._native import lib, ptr
from agents.gridsearch import distance_field
from agents.navigation import Survey, cell_of, survey
from agents.policies.base import Decision, Observation, Policy
from world.grid import FREE, Cell


def _descend(potential: np.ndarray, known: np.ndarray, stop: np.ndarray, r: int, c: int,
             horizon: int) -> tuple[int, int]:
    """Steepest descent of ``potential`` from (r, c) over 8-connected free cells.

    Each step moves to the lowest strictly lower neighbour (a diagonal may not cut a
    corner; ties go to the first neighbour in row-major order). Stops on a cell of
    ``stop``, at a local minimum, or after ``horizon`` moves; returns the last cell.
    """
    h, w = known.shape
    pot = np.ascontiguousarray(potential, dtype=np.float64)
    kn = np.ascontiguousarray(known, dtype=np.uint8)
    st = np.ascontiguousarray(stop, dtype=np.uint8)
    out = np.zeros(2, dtype=np.int64)
    lib.fx_potential_descent(ptr(pot), ptr(kn), ptr(st), h, w, int(r), int(c), int(horizon), ptr(out))
    return int(out[0]), int(out[1])


class MMPF(Policy):
    """Multi-robot multi-target potential field (Yu et al., "SMMR-Explore: SubMap-based
    Multi-Robot Exploration System with Multi-robot Multi-target Potential Field
    Exploration Method", ICRA 2021).

    On the robot's map, every free cell x reachable from the robot gets the potential

        U(x) = sum_f -k_att * size_f / (D_f(x) + 1) + sum_{j != me} k_rep * max(0, r_rep - D_j(x))

    - ``size_f``: cells of frontier cluster f; ``D_f``: path distance from its
      representative cell (from its nearest cell when the representative is not
      reachable), one Dijkstra field per cluster;
    - ``D_j``: path distance from teammate j's shared pose (poses not free in the
      map are left out).

    The robot descends U from its pose (steepest descent over 8-connected free cells,
    at most ``horizon`` moves) until it steps on a frontier cell, which becomes the
    goal. A descent that stalls elsewhere (a local minimum, the horizon) falls back to
    the nearest cluster's nearest cell.

    Defaults: ``k_att = 1`` and ``k_rep = 1`` per cell as in the SMMR-Explore code;
    ``r_rep = 60`` cells (6 m; the code uses 2.5 m, and on the Explore-Bench maps
    35 cells already left the robots' scans overlapping more). The code's
    ``size_f / D_f`` skips the source cell itself; ``D_f + 1`` instead keeps every
    cluster's pull strictly growing up to its source, so a descent cannot stall on
    a plateau beside it. To bound the cost only the ``max_clusters = 8`` clusters
    nearest by path cost attract (one distance field each, plus one per teammate);
    ``horizon = 300`` moves.
    """

    name = "mmpf"
    uses_shared = True

    def __init__(self, min_frontier_size: int = 5, k_att: float = 1.0, k_rep: float = 1.0,
                 r_rep: float = 60.0, max_clusters: int = 8, horizon: int = 300) -> None:
        super().__init__(min_frontier_size)
        self.k_att = k_att
        self.k_rep = k_rep
        self.r_rep = r_rep
        self.max_clusters = max_clusters
        self.horizon = horizon

    def potential(self, s: Survey, teammates: dict[int, Cell]) -> np.ndarray:
        """U over the map of ``s`` (``inf`` on cells the robot cannot reach)."""
        known = s.known
        u = np.zeros(known.shape)
        nearest = np.argsort(s.cluster_cost, kind="stable")[: self.max_clusters]
        for f in nearest:
            rep = tuple(s.frontiers.representatives[f])
            source = rep if np.isfinite(s.dist[rep]) else cell_of(s.cluster_goal[f], known.shape)
            u -= self.k_att * s.frontiers.sizes[f] / (distance_field(known, source) + 1.0)
        for v in sorted(teammates):
            if known[teammates[v]] == FREE:
                u += self.k_rep * np.maximum(0.0, self.r_rep - distance_field(known, teammates[v]))
        u[~np.isfinite(s.dist)] = np.inf
        return u

    def decide(self, obs: Observation) -> Decision | None:
        s = survey(obs.known, obs.pose, self.min_frontier_size)
        if len(s) == 0:
            return None
        stop = s.frontiers.mask
        r, c = _descend(self.potential(s, obs.teammates), obs.known, stop, obs.pose[0], obs.pose[1],
                        self.horizon)
        if not stop[r, c] or (r, c) == tuple(obs.pose):
            return self.go_to(s, cell_of(s.cluster_goal[int(np.argmin(s.cluster_cost))], obs.known.shape))
        return self.go_to(s, (r, c))
