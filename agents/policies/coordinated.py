"""Coordinated frontier exploration: Burgard's utility reduction and a global assignment.

Both policies read what teammates share (their poses and claimed goals) and try to
keep robots from heading for the same part of the map.
"""

from __future__ import annotations

import numpy as np

from agents.navigation import ClusterSearch, Survey, Surveyor, cell_of, cluster_costs
from agents.policies.base import Decision, Observation, Policy
from world.grid import FREE, Cell
from world.sensor import DEFAULT_RANGE

#: Stand-in cost for a cluster a robot cannot reach (the assignment needs finite costs).
UNREACHABLE_COST = 1e9
#: Cost gap (cells) and score margin that :meth:`Coordinated._certain` asks for: far above float rounding.
EPS, TOL = 1e-3, 1e-9
#: How much cheaper (cells) the pair :meth:`CoordinatedAssignment._pair` settles on must be than any other.
PAIR_MARGIN = 1e-3


def visibility_loss(targets: np.ndarray, claimed: list[Cell], sensor_range: float) -> np.ndarray:
    """Burgard's utility reduction: sum_j P(||t - goal_j||) for every target t, P(d) = max(0, 1 - d / range).

    ``P`` is the probability that a robot at ``goal_j`` also sees ``t``; ``targets``
    is (k, 2), the result has one entry per target (0 when nothing is claimed).
    """
    if not claimed:
        return np.zeros(len(targets))
    diff = targets[:, None, :] - np.asarray(claimed, dtype=float)[None, :, :]
    d = np.sqrt((diff * diff).sum(axis=2))  # np.linalg.norm's own arithmetic, without its overhead
    return np.maximum(1.0 - d / sensor_range, 0.0).sum(axis=1)


class Coordinated(Policy):
    """Burgard et al., "Coordinated multi-robot exploration", IEEE T-RO 21(3), 2005.

    Every reachable frontier cluster t (its target cell is the cluster's nearest cell,
    ``survey.cluster_goal``) starts with utility ``U_t = 1``; the goals other robots
    have already claimed reduce it:

        U_t = 1 - sum_j P(||t - goal_j||),   P(d) = max(0, 1 - d / range)

    (the linear visibility probability of the paper, ``range`` = sensor range, 35
    cells). The robot drives to

        argmax_t  U_t - beta * V_t,   V_t = cost_t / max_t' cost_t'

    where ``cost_t`` is the path cost to the cluster and the maximum runs over the
    reachable clusters; ``beta`` (default 1) trades travel against overlap. Ties go
    to the lowest cluster id, so the decision is deterministic.
    """

    name = "coordinated"
    uses_shared = True

    def __init__(self, min_frontier_size: int = 5, beta: float = 1.0,
                 sensor_range: float = DEFAULT_RANGE) -> None:
        super().__init__(min_frontier_size)
        self.beta = beta
        self.sensor_range = sensor_range

    def decide(self, obs: Observation) -> Decision | None:
        claimed = list(obs.claimed.values())
        with Surveyor(obs.known, obs.pose, self.min_frontier_size) as sv:
            k = 1
            s = sv.nearest(k)
            while True:  # the k nearest clusters, k growing, until the winner is certain or all are known
                if len(s) == 0:
                    return None
                targets = s.goals
                utility = 1.0 - visibility_loss(targets, claimed, self.sensor_range)
                if sv.complete:
                    break
                w = self._contender(s, utility)
                if w is not None and sv.radius < s.cluster_cost[w] + EPS:
                    s = sv.within(float(s.cluster_cost[w]) + EPS)
                    continue
                if w is not None and self._wins(s, utility, w):
                    return self.go_along(sv, tuple(targets[w]))
                if np.count_nonzero(s.frontiers.sizes >= self.min_frontier_size) >= sv.big_clusters():
                    break  # every large cluster is settled: this is the full survey's set
                k += 1
                s = sv.nearest(k)
            cost = s.cluster_cost / max(float(s.cluster_cost.max()), 1e-9)
            best = int(np.argmax(utility - self.beta * cost))
            return self.go_along(sv, tuple(targets[best]))

    def _contender(self, s: Survey, utility: np.ndarray) -> int | None:
        """The nearest cluster with full utility (lowest id among equal costs): the only one that can win
        before the farthest cluster's cost is known; ``None`` if there is none (or ``beta`` <= 0)."""
        full = np.flatnonzero(utility == 1.0)
        if full.size == 0 or self.beta <= 0:
            return None
        return int(full[np.argmin(s.cluster_cost[full])])

    def _wins(self, s: Survey, utility: np.ndarray, w: int) -> bool:
        """Whether cluster ``w`` wins whatever the farthest cluster's cost M turns out to be.

        ``s`` holds every cluster within its radius, at least ``EPS`` beyond ``w``'s cost; M is only known
        to be at least the farthest of them, so y = beta / M lies in (0, beta / that]. Scores are linear
        in y, so ``w`` beats a cluster t on the whole interval when it does at both ends; clusters not
        yet reached are farther than the radius and have at most full utility, so they lose to ``w``.
        The margins keep float rounding from turning a loss into a tie.
        """
        c = s.cluster_cost
        y = self.beta / float(c.max())
        after = (c > c[w] + EPS) | ((c == c[w]) & (np.arange(c.size) >= w))  # equal scores: the lowest id wins
        ok = np.where(utility == 1.0, after, (1.0 - utility) - np.maximum(c[w] - c, 0.0) * y > TOL)
        return bool(ok.all())


class CoordinatedAssignment(Policy):
    """Globally assign robots to frontier clusters with the Hungarian method.

    The deciding robot searches, on its own map, from every robot (its own pose and
    every teammate's shared pose; a teammate whose pose is not free in the map is left
    out; a teammate's search stops once it has reached every cluster) and builds a
    cost matrix ``C[i, t]`` over robots i and reachable clusters t:

        C[i, t] = d_i(t) + w_claim * sum_{j != i} P(||g_t - goal_j||)

    with ``d_i(t)`` the path cost from robot i to the nearest cell of cluster t,
    ``g_t`` that cell as seen from the deciding robot, ``goal_j`` the goals claimed by
    the other robots and ``P`` Burgard's visibility probability (see
    :class:`Coordinated`). ``w_claim`` (default 300 cells) keeps a robot off the
    cluster a teammate already drives to: without it a robot that re-decides while
    its teammate is on the way often gets the teammate's cluster, and both go there.
    ``scipy.optimize.linear_sum_assignment`` minimises the summed cost; the robot
    takes its own cluster, or its nearest one when there are fewer clusters than
    robots and it was left unassigned. Robots are ordered by id, so every robot
    solving the same problem gets the same answer.
    """

    name = "coordinated_assignment"
    uses_shared = True

    def __init__(self, min_frontier_size: int = 5, w_claim: float = 300.0,
                 sensor_range: float = DEFAULT_RANGE) -> None:
        super().__init__(min_frontier_size)
        self.w_claim = w_claim
        self.sensor_range = sensor_range

    def decide(self, obs: Observation) -> Decision | None:
        with Surveyor(obs.known, obs.pose, self.min_frontier_size) as sv:
            s = sv.nearest(0)
            if len(s) == 0:
                return None
            return self.go_along(sv, self._choose(s, obs))

    def _choose(self, s: Survey, obs: Observation) -> Cell:
        """The goal the assignment gives this robot on the full survey ``s``."""
        mates = sorted(v for v, p in obs.teammates.items() if obs.known[p] == FREE)
        robots = sorted([obs.robot, *mates])
        targets = s.goals
        if len(s) == 1:  # assigned or not, the robot goes to the only cluster
            return cell_of(s.cluster_goal[0], obs.known.shape)
        claim = [self.w_claim * visibility_loss(targets, [g for u, g in obs.claimed.items() if u != v],
                                                self.sensor_range) for v in robots]
        paths = {obs.robot: s.cluster_cost}
        if len(mates) == 1:
            best, paths[mates[0]] = self._pair(s, obs, mates[0], claim[robots.index(obs.robot)],
                                               claim[robots.index(mates[0])])
            if best is not None:
                return cell_of(s.cluster_goal[best], obs.known.shape)
        cost = np.empty((len(robots), len(s)))
        for i, v in enumerate(robots):
            cost[i] = (paths[v] if v in paths else cluster_costs(s, obs.teammates[v])) + claim[i]
        # Imported here: scipy.optimize is a large import, which robot processes that never assign skip.
        from scipy.optimize import linear_sum_assignment

        rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, UNREACHABLE_COST))
        me = robots.index(obs.robot)
        mine = cols[rows == me]
        best = int(mine[0]) if mine.size else int(np.argmin(s.cluster_cost))
        return cell_of(s.cluster_goal[best], obs.known.shape)

    def _pair(self, s: Survey, obs: Observation, mate: int, my_claim: np.ndarray,
              mate_claim: np.ndarray) -> tuple[int | None, np.ndarray]:
        """With one teammate and at least two clusters: this robot's cluster in the unique cheapest pair
        (mine + the teammate's, two different clusters), the teammate's search grown only until that
        pair is certain. Otherwise (a tie, or near one) ``None`` and the teammate's path cost to every
        cluster, for the assignment to decide as before.

        A cluster the teammate's search has not reached costs it at least the farthest reached one's
        cost plus its claim term, so pairs priced with those lower bounds can only get dearer: once the
        cheapest of them uses a reached cluster for the teammate and beats every other pair by a margin,
        it is the cheapest pair of the full cost matrix, and the only one, so the assignment returns it.
        """
        mine = s.cluster_cost + my_claim
        off = ~np.eye(len(s), dtype=bool)
        with ClusterSearch(s, obs.teammates[mate]) as cs:
            j = 1
            while cs.reach(j):
                known = np.isfinite(cs.cost)
                theirs = np.where(known, cs.cost + mate_claim, cs.reached_cost + mate_claim)
                pairs = np.where(off, mine[:, None] + theirs[None, :], np.inf)
                a, b = np.unravel_index(int(np.argmin(pairs)), pairs.shape)
                if known[b]:
                    best = pairs[a, b]
                    pairs[a, b] = np.inf
                    if float(pairs.min()) > best + PAIR_MARGIN:
                        return int(a), cs.cost
                    break
                j += 1
            cs.reach(len(s))
            return None, cs.cost
