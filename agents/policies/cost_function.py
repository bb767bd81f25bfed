"""Cost function: the frontier cluster with the least travel-minus-information cost (the paper's baseline)."""

from __future__ import annotations

import numpy as np

from agents.frontiers import unknown_within
from agents.navigation import survey
from agents.policies.base import Decision, Observation, Policy
from agents.policies.coordinated import goal_cells, visibility_loss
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
        s = survey(obs.known, obs.pose, self.min_frontier_size)
        if len(s) == 0:
            return None
        goals = goal_cells(s)
        info = unknown_within(obs.known, goals, self.sensor_range)
        prox = visibility_loss(goals, list(obs.claimed.values()), self.sensor_range)
        best = int(np.argmin(s.cluster_cost - self.w_info * info + self.w_prox * prox))
        return self.go_to(s, tuple(goals[best]))
