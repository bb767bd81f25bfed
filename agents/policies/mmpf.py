"""MMPF: the multi-robot multi-target potential field of SMMR-Explore (Yu et al., ICRA 2021)."""

from __future__ import annotations

import ctypes

import numpy as np

from agents._native import SearchState, lib, ptr
from agents.gridsearch import Search
from agents.navigation import Survey, Surveyor, cell_of
from agents.policies.base import Decision, Observation, Policy
from world.grid import FREE

_SCRATCH: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _scratch(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zeroed mark and zeros buffers and a visit list for the descent's frontier-cluster checks."""
    if n not in _SCRATCH:
        if len(_SCRATCH) > 4:
            _SCRATCH.clear()
        _SCRATCH[n] = (np.zeros(n, dtype=np.uint8), np.zeros(n, dtype=np.uint8), np.empty(n, dtype=np.int32))
    return _SCRATCH[n]


class MMPF(Policy):
    """Multi-robot multi-target potential field (Yu et al., "SMMR-Explore: SubMap-based
    Multi-Robot Exploration System with Multi-robot Multi-target Potential Field
    Exploration Method", ICRA 2021).

    On the robot's map, every free cell x reachable from the robot gets the potential

        U(x) = sum_f -k_att * size_f / (D_f(x) + 1) + sum_{j != me} k_rep * max(0, r_rep - D_j(x))

    - ``size_f``: cells of frontier cluster f; ``D_f``: path distance from its
      representative cell (from its nearest cell when the representative is not
      reachable);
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
    nearest by path cost attract; ``horizon = 300`` moves.

    U is needed only where the descent looks, so each D_f and D_j is a search grown
    only as far as those cells (D_j only up to ``r_rep``), and the robot's own survey
    only up to the eighth nearest cluster: whether the descent ends on a frontier
    cell of a large enough cluster is checked at that cell.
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

    def decide(self, obs: Observation) -> Decision | None:
        with Surveyor(obs.known, obs.pose, self.min_frontier_size) as sv:
            s = sv.nearest(self.max_clusters)
            if len(s) == 0:
                return None
            # Without a reachable cluster of min_frontier_size cells every reachable cluster counts.
            fallback = not bool(np.any(s.frontiers.sizes >= self.min_frontier_size))
            r, c, stopped = self._descend(s, obs, 1 if fallback else self.min_frontier_size)
            if not stopped or (r, c) == tuple(obs.pose):
                goal = cell_of(s.cluster_goal[int(np.argmin(s.cluster_cost))], obs.known.shape)
            else:
                goal = (r, c)
            return self.go_along(sv, goal)

    def _descend(self, s: Survey, obs: Observation, min_size: int) -> tuple[int, int, bool]:
        """Where the descent of U from the pose ends, and whether on a frontier cell of a cluster of
        ``min_size`` cells; U is evaluated only at the cells the descent looks at.

        Each cluster's and teammate's distance field is a :class:`Search` grown only as far
        as those cells (a teammate's only up to ``r_rep``: farther cells add nothing), with
        the same values as a full field, so the descent is the one over the full potential.
        """
        known = obs.known
        pose = (int(obs.pose[0]), int(obs.pose[1]))
        searches: list[Search] = []
        try:
            att, weights = [], []
            for f in np.argsort(s.cluster_cost, kind="stable")[: self.max_clusters]:
                rep = (int(s.frontiers.representatives[f][0]), int(s.frontiers.representatives[f][1]))
                src = Search(known, rep)
                searches.append(src)
                if src.run(until=pose) == 2:  # the representative is not reachable from the pose
                    src.close()
                    src = Search(known, cell_of(s.cluster_goal[f], known.shape))
                    searches.append(src)
                att.append(src)
                weights.append(self.k_att * s.frontiers.sizes[f])
            rep_searches = []
            for v in sorted(obs.teammates):
                if known[obs.teammates[v]] == FREE:
                    rep_searches.append(Search(known, obs.teammates[v]))
                    searches.append(rep_searches[-1])
            ptrs = ctypes.POINTER(SearchState)
            att_arr = (ptrs * max(len(att), 1))(*[ctypes.pointer(a.state) for a in att])
            rep_arr = (ptrs * max(len(rep_searches), 1))(*[ctypes.pointer(a.state) for a in rep_searches])
            w = np.asarray(weights, dtype=np.float64)
            mark, zeros, visited = _scratch(known.size)
            out = np.zeros(3, dtype=np.int64)
            lib.fx_mmpf_descent(ptr(known), known.shape[0], known.shape[1], ctypes.addressof(att_arr), ptr(w),
                                len(att), ctypes.addressof(rep_arr), len(rep_searches), float(self.k_rep),
                                float(self.r_rep), int(min_size), ptr(mark), ptr(zeros), ptr(visited), pose[0],
                                pose[1], int(self.horizon), ptr(out))
            return int(out[0]), int(out[1]), bool(out[2])
        finally:
            for src in searches:
                src.close()
