"""Coordinated frontier exploration: Burgard's utility reduction and a global assignment.

Both policies read what teammates share (their poses and claimed goals) and try to
keep robots from heading for the same part of the map.
"""

from __future__ import annotations

import numpy as np

from agents.navigation import Survey, Surveyor, cell_of, cluster_costs
from agents.policies.base import Decision, Observation, Policy
from world.grid import FREE, Cell
from world.sensor import DEFAULT_RANGE

#: Stand-in cost for a cluster a robot cannot reach (the assignment needs finite costs).
UNREACHABLE_COST = 1e9


def goal_cells(s: Survey) -> np.ndarray:
    """(k, 2) row/col of each cluster's nearest cell, the goal a robot would drive to."""
    w = s.known.shape[1]
    return np.stack([s.cluster_goal // w, s.cluster_goal % w], axis=1)


def visibility_loss(targets: np.ndarray, claimed: list[Cell], sensor_range: float) -> np.ndarray:
    """Burgard's utility reduction: sum_j P(||t - goal_j||) for every target t, P(d) = max(0, 1 - d / range).

    ``P`` is the probability that a robot at ``goal_j`` also sees ``t``; ``targets``
    is (k, 2), the result has one entry per target (0 when nothing is claimed).
    """
    if not claimed:
        return np.zeros(len(targets))
    d = np.linalg.norm(targets[:, None, :] - np.asarray(claimed, dtype=float)[None, :, :], axis=2)
    return np.clip(1.0 - d / sensor_range, 0.0, None).sum(axis=1)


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
        with Surveyor(obs.known, obs.pose, self.min_frontier_size) as sv:
            s = sv.nearest(0)
            if len(s) == 0:
                return None
            targets = goal_cells(s)
            utility = 1.0 - visibility_loss(targets, list(obs.claimed.values()), self.sensor_range)
            cost = s.cluster_cost / max(float(s.cluster_cost.max()), 1e-9)
            best = int(np.argmax(utility - self.beta * cost))
            return self.go_along(sv, tuple(targets[best]))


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
        targets = goal_cells(s)
        cost = np.empty((len(robots), len(s)))
        for i, v in enumerate(robots):
            path = s.cluster_cost if v == obs.robot else cluster_costs(s, obs.teammates[v])
            others = [g for u, g in obs.claimed.items() if u != v]
            cost[i] = path + self.w_claim * visibility_loss(targets, others, self.sensor_range)
        # Imported here: scipy.optimize is a large import, which robot processes that never assign skip.
        from scipy.optimize import linear_sum_assignment

        rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, UNREACHABLE_COST))
        me = robots.index(obs.robot)
        mine = cols[rows == me]
        best = int(mine[0]) if mine.size else int(np.argmin(s.cluster_cost))
        return cell_of(s.cluster_goal[best], obs.known.shape)
