"""Greedy: go to the nearest reachable frontier cell, ignoring teammates (the paper's baseline)."""

from __future__ import annotations

from agents.gridsearch import nearest_frontier
from agents.policies.base import Decision, Observation, Policy


class Greedy(Policy):
    """Nearest frontier cell by path cost, in a cluster of at least ``min_frontier_size`` cells.

    The distance search stops at that cell, so a decision costs only the area
    within the nearest frontier's distance. Ties are broken by the search order.
    """

    name = "greedy"

    def decide(self, obs: Observation) -> Decision | None:
        found = nearest_frontier(obs.known, obs.pose, self.min_frontier_size)
        return None if found is None else Decision(*found)
