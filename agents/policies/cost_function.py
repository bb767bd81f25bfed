"""Cost function: the frontier cluster with the least travel-minus-information cost (the paper's baseline)."""

from __future__ import annotations

import numpy as np

from agents.frontiers import disk_cells, unknown_within
from agents.navigation import Survey, Surveyor
from agents.policies.base import Decision, Observation, Policy
from agents.policies.coordinated import visibility_loss
from world.sensor import DEFAULT_RANGE


class CostFunction(Policy):
    """The reachable frontier cluster c with the least

        cost(c) = d(c) - w_info * I(c) + w_prox * sum_{j != me} max(0, 1 - ||g_c - goal_j|| / r)

    - ``d(c)``: path cost (cells) to the cluster's nearest cell ``g_c`` (``survey.cluster_cost``);
    - ``I(c)``: UNKNOWN cells within a disk of radius ``r`` around ``g_c``, what a scan
      from there could reveal;
    - ``goal_j``: the goals teammates claimed (``obs.claimed``); the last term is
      Burgard's linear visibility overlap with each of them;
    - ``r``: the sensor range, 35 cells.

    Defaults: ``w_info = 0.02`` (a fully unknown disk, about 3850 cells, is worth
    77 cells of travel) and ``w_prox = 150`` (a cluster right at a teammate's goal
    costs 150 cells more, so two robots split up unless the other side is much
    farther). The goal is ``g_c``, the cluster's nearest cell, so the robot scans the
    cluster as soon as possible. Ties go to the lowest cluster id.

    The information term is at most the disk's cell count and the overlap term is at
    least 0, so no cluster more than ``w_info * disk`` farther than the best cost found
    among the nearest clusters can win: the survey stops there.
    """

    name = "cost_function"
    uses_shared = True

    def __init__(self, min_frontier_size: int = 5, w_info: float = 0.02, w_prox: float = 150.0,
                 sensor_range: int = DEFAULT_RANGE) -> None:
        super().__init__(min_frontier_size)
        self.w_info = w_info
        self.w_prox = w_prox
        self.sensor_range = sensor_range

    def decide(self, obs: Observation) -> Decision | None:
        claimed = list(obs.claimed.values())
        slack = abs(self.w_info) * disk_cells(self.sensor_range) + max(-self.w_prox, 0.0) * len(claimed)
        with Surveyor(obs.known, obs.pose, self.min_frontier_size) as sv:
            s = sv.nearest()
            if not sv.complete:
                s = sv.within(float(np.min(self.scores(s, claimed))) + slack + 1e-6)
            if len(s) == 0:
                return None
            best = int(np.argmin(self.scores(s, claimed)))
            return self.go_along(sv, tuple(s.goals[best]))

    def scores(self, s: Survey, claimed: list) -> np.ndarray:
        """cost(c) of every cluster of ``s``."""
        goals = s.goals
        info = unknown_within(s.known, goals, self.sensor_range)
        prox = visibility_loss(goals, claimed, self.sensor_range)
        return s.cluster_cost - self.w_info * info + self.w_prox * prox
