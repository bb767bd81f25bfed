"""One whole exploration in one process: policies decide, the world moves and senses.

Each step every live robot that needs a goal decides (in id order, so later robots
see the goals earlier ones just claimed), then every robot with a path moves one
cell and senses, then the world fuses maps and records metrics. A robot re-decides
when it reaches its goal, when its goal stops being a frontier in its own map, or
after ``redecide_distance`` cells of travel. A robot with no reachable frontier idles
until its map changes. The run ends at the target coverage (98%), when no robot can
reach a frontier, at the step limit, or on Ctrl-C; the result says which.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from agents.frontiers import is_frontier
from agents.policies.base import Decision, Observation, Policy
from world.grid import Cell
from world.sim import World


@dataclass(frozen=True)
class ExploreConfig:
    """When a run ends and when robots re-decide."""

    target_coverage: float = 0.98
    max_steps: int = 0  # 0: a generous limit derived from the map size
    redecide_distance: float = 0.0  # 0: only on reaching the goal or losing it as a frontier


@dataclass
class RobotState:
    """A robot's current plan, as the explorer tracks it."""

    decision: Decision | None = None
    next_index: int = 1
    travelled_since_decision: float = 0.0
    idle_version: int = -1
    decisions: int = 0
    decision_s: float = 0.0


@dataclass
class ExplorationResult:
    """How a run ended, with the world's metrics summary and per-robot records."""

    reason: str
    steps: int
    wall_s: float
    metrics: dict
    trails: list[list[Cell]]
    curve: list[tuple[int, float, float]]
    decisions: list[int] = field(default_factory=list)
    decision_s: float = 0.0

    def to_dict(self) -> dict:
        out = dict(self.metrics)
        out.update({"reason": self.reason, "completed": self.reason == "coverage", "steps": self.steps,
                    "wall_s": self.wall_s, "decisions": int(sum(self.decisions)),
                    "decision_s": self.decision_s})
        for r, n in zip(out["robots"], self.decisions, strict=True):
            r["decisions"] = n
        return out


class Explorer:
    """Drives a :class:`World` with one policy per robot."""

    def __init__(self, world: World, policies: Sequence[Policy], config: ExploreConfig | None = None) -> None:
        if len(policies) != world.n:
            raise ValueError(f"{world.n} robots but {len(policies)} policies")
        self.world = world
        self.policies = list(policies)
        self.config = config or ExploreConfig()
        self.robots = [RobotState() for _ in range(world.n)]
        h, w = world.shape
        self.max_steps = self.config.max_steps or 20 * (h + w) + 4 * world.truth.n_explorable // max(world.n, 1)

    def observation(self, u: int) -> Observation:
        """Robot ``u``'s observation; teammates' data only for policies that use it."""
        w = self.world
        if not self.policies[u].uses_shared:
            return Observation(u, w.poses[u], w.local_map(u))
        mates = {v: w.poses[v] for v in range(w.n) if v != u and w.alive[v]}
        claimed = {v: r.decision.goal for v, r in enumerate(self.robots)
                   if v != u and w.alive[v] and r.decision is not None}
        return Observation(u, w.poses[u], w.local_map(u), mates, claimed)

    def needs_decision(self, u: int) -> bool:
        r = self.robots[u]
        if r.decision is None:
            return r.idle_version != self.world.map_version[u]
        if r.next_index >= len(r.decision.path):
            return True
        if not is_frontier(self.world.local_map(u), r.decision.goal):
            return True
        limit = self.config.redecide_distance
        return bool(limit and r.travelled_since_decision >= limit)

    def decide(self, u: int) -> None:
        r = self.robots[u]
        t0 = time.perf_counter()
        d = self.policies[u].decide(self.observation(u))
        r.decision_s += time.perf_counter() - t0
        r.decisions += 1
        r.decision, r.next_index, r.travelled_since_decision = d, 1, 0.0
        if d is None:
            r.idle_version = self.world.map_version[u]

    def step(self) -> bool:
        """Advance one step; ``False`` when no robot has anywhere to go."""
        w = self.world
        live = np.flatnonzero(w.alive)
        for u in live:
            if self.needs_decision(u):
                self.decide(u)
        moving = [u for u in live if self.robots[u].decision is not None]
        if not moving:
            return False
        for u in moving:
            r = self.robots[u]
            before = w.metrics.distance[u]
            w.move(u, tuple(r.decision.path[r.next_index]))
            r.next_index += 1
            r.travelled_since_decision += w.metrics.distance[u] - before
        w.end_step()
        return True

    def run(self, progress: Callable[[float, int], None] | None = None) -> ExplorationResult:
        """Explore until done; ``progress(coverage, step)`` is called after every step."""
        t0 = time.perf_counter()
        w = self.world
        reason = "step_limit"
        try:
            while w.steps < self.max_steps:
                if w.coverage >= self.config.target_coverage:
                    reason = "coverage"
                    break
                if not w.alive.any():
                    reason = "no_robots"
                    break
                if not self.step():
                    reason = "no_reachable_frontier"
                    break
                if progress is not None:
                    progress(w.coverage, w.steps)
        except KeyboardInterrupt:
            reason = "interrupted"  # Ctrl-C: stop cleanly and report what was explored so far
        if reason == "step_limit" and w.coverage >= self.config.target_coverage:
            reason = "coverage"
        return ExplorationResult(
            reason=reason, steps=w.steps, wall_s=time.perf_counter() - t0, metrics=w.metrics.summary(),
            trails=[list(t) for t in w.trails], curve=list(w.metrics.curve),
            decisions=[r.decisions for r in self.robots], decision_s=sum(r.decision_s for r in self.robots))
