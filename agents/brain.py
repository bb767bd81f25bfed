"""A robot's own decision loop: when to re-decide, and which cell to move to next.

The same :class:`Brain` drives a robot in the in-process explorer and in a robot
process of the fleet, so both make identical decisions from identical maps. A robot
re-decides when it has reached its goal, when its goal is no longer a frontier in
its own map, or after ``redecide_distance`` cells of travel; with no reachable
frontier it idles until its map changes; a policy's *stay* decision keeps it still
for one step, then it decides again.
"""

from __future__ import annotations

import time

from agents.frontiers import is_frontier
from agents.policies.base import Decision, Observation, Policy
from world.grid import Cell, step_length


class Brain:
    """One robot's policy plus its current plan."""

    def __init__(self, policy: Policy, redecide_distance: float = 0.0) -> None:
        self.policy = policy
        self.redecide_distance = redecide_distance
        self.decision: Decision | None = None
        self.next_index = 1
        self.travelled = 0.0
        self.idle_version = -1
        self.decisions = 0
        self.stays = 0  # steps it stayed still by its policy's choice
        self.decision_s = 0.0

    @property
    def goal(self) -> Cell | None:
        """The goal teammates see (``None`` while idle or staying)."""
        return None if self.decision is None or self.decision.stay else self.decision.goal

    @property
    def staying(self) -> bool:
        return self.decision is not None and self.decision.stay

    def needs_decision(self, obs: Observation, map_version: int) -> bool:
        if self.decision is None:
            return self.idle_version != map_version
        if self.decision.stay or self.next_index >= len(self.decision.path):
            return True
        if not is_frontier(obs.known, self.decision.goal):
            return True
        return bool(self.redecide_distance and self.travelled >= self.redecide_distance)

    def plan(self, obs: Observation, map_version: int) -> Cell | None:
        """Re-decide if needed; the next cell to move to, or ``None`` to stay (no reachable frontier)."""
        if self.needs_decision(obs, map_version):
            t0 = time.perf_counter()
            self.decision = self.policy.decide(obs)
            self.decision_s += time.perf_counter() - t0
            self.decisions += 1
            self.next_index, self.travelled = 1, 0.0
            if self.decision is None:
                self.idle_version = map_version
            elif self.decision.stay:
                self.stays += 1
        if self.decision is None or self.decision.stay:
            return None
        r, c = self.decision.path[self.next_index]
        return int(r), int(c)

    def moved(self, frm: Cell, to: Cell) -> None:
        """The robot made the move :meth:`plan` asked for."""
        self.next_index += 1
        self.travelled += step_length(frm, to)

    def reset(self) -> None:
        """Forget the plan (the robot re-decides next time)."""
        self.decision = None
        self.idle_version = -1
