"""MMPF: the multi-robot multi-target potential field of SMMR-Explore (Yu et al., ICRA 2021)."""

from __future__ import annotations

import ctypes

import numpy as np

from agents._native import SearchState, lib, ptr
from agents.gridsearch import Search
from agents.navigation import Survey, Surveyor, cell_of
from agents.policies.base import Decision, Observation, Policy
from world.grid import FREE, Cell

_SCRATCH: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _scratch(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zeroed mark and zeros buffers and a visit list for the descent's frontier-cluster checks."""
    if n not in _SCRATCH:
        if len(_SCRATCH) > 4:
            _SCRATCH.clear()
        _SCRATCH[n] = (np.zeros(n, dtype=np.uint8), np.zeros(n, dtype=np.uint8), np.empty(n, dtype=np.int32))
    return _SCRATCH[n]


class _Fields:
    """The attracting clusters' searches of one robot's last decision, kept and grown with its map.

    Between decisions a map only gains free cells, and most clusters keep their source cell, so
    their searches are extended (:meth:`Search.extend`) instead of run again from scratch. A map
    that lost a free cell (another episode, another robot's map) starts the cache afresh.
    """

    def __init__(self) -> None:
        self.known: np.ndarray | None = None
        self.new_free = np.empty(0, dtype=np.int32)
        self.searches: dict[int, Search] = {}
        self.used: set[int] = set()

    def begin(self, known: np.ndarray) -> None:
        """Start a decision on ``known``: note the cells that became free since the last one."""
        k = -1
        if self.known is not None and self.known.shape == known.shape:
            out = np.empty(known.size, dtype=np.int32)
            k = int(lib.fx_new_free(ptr(self.known), ptr(known), known.size, ptr(out)))
            self.new_free = out[:max(k, 0)]
            np.copyto(self.known, known)
        else:
            self.known = known.copy()
        if k < 0:
            self.clear()
        self.used = set()

    def search(self, known: np.ndarray, source: Cell) -> Search:
        """The search from ``source`` on ``known``: the kept one brought up to date, or a new one."""
        key = source[0] * known.shape[1] + source[1]
        src = self.searches.get(key)
        if key in self.used and src is not None:
            return src
        self.used.add(key)
        if src is None:
            src = self.searches[key] = Search(known, source)
        elif src.known is not known or self.new_free.size:
            try:
                src.extend(known, self.new_free)
            except MemoryError:
                src.close()
                src = self.searches[key] = Search(known, source)
        return src

    def end(self) -> None:
        """Keep only the searches this decision used; the map they hold is then the current one."""
        for key in [k for k in self.searches if k not in self.used]:
            self.searches.pop(key).close()
        self.new_free = self.new_free[:0]

    def clear(self) -> None:
        """Drop every kept search."""
        for src in self.searches.values():
            src.close()
        self.searches.clear()

    def __deepcopy__(self, memo: dict) -> _Fields:
        return _Fields()  # searches hold C buffers: a copied policy starts its own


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
    only as far as those cells (D_j only up to ``r_rep``, and not at all beyond it by
    the octile distance), and the robot's own survey only up to the eighth nearest
    cluster: whether the descent ends on a frontier cell of a large enough cluster is
    checked at that cell. A cluster's source cell mostly outlives a decision and the
    map only gains free cells, so the D_f searches are kept from one decision to the
    next and repaired to the grown map (:class:`_Fields`), not run again from scratch.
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
        self._fields: _Fields | None = None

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
        if self._fields is None:
            self._fields = _Fields()
        fields = self._fields
        fields.begin(known)
        rep_searches: list[Search] = []
        try:
            att, weights = [], []
            for f in np.argsort(s.cluster_cost, kind="stable")[: self.max_clusters]:
                rep = (int(s.frontiers.representatives[f][0]), int(s.frontiers.representatives[f][1]))
                src = fields.search(known, rep)
                if not src.settled(pose):
                    src.run(until=pose)
                if not src.settled(pose):  # the representative is not reachable from the pose
                    src = fields.search(known, cell_of(s.cluster_goal[f], known.shape))
                att.append(src)
                weights.append(self.k_att * s.frontiers.sizes[f])
            for v in sorted(obs.teammates):
                if known[obs.teammates[v]] == FREE:
                    rep_searches.append(Search(known, obs.teammates[v]))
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
        except BaseException:
            fields.clear()
            raise
        finally:
            fields.end()
            for src in rep_searches:
                src.close()
