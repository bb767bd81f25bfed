"""One whole exploration in one process: policies decide, the world moves and senses.

Each step every live robot that needs a goal decides (in id order, so later robots
see the goals earlier ones just claimed), then every robot with a path moves one
cell and senses, then the world fuses maps and records metrics. When a robot
re-decides is the :class:`~agents.brain.Brain`'s rule, shared with the fleet's
robot processes. The run ends at the target coverage (98%), when no robot can
reach a frontier, at the step limit, or on Ctrl-C; the result says which.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from agents.brain import Brain
from agents.policies.base import Observation, Policy
from world.grid import Cell
from world.sim import InvalidMove, World


@dataclass(frozen=True)
class ExploreConfig:
    """When a run ends and when robots re-decide."""

    target_coverage: float = 0.98
    max_steps: int = 0  # 0: a generous limit derived from the map size
    redecide_distance: float = 0.0  # 0: only on reaching the goal or losing it as a frontier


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
    stays: list[int] = field(default_factory=list)
    decision_s: float = 0.0

    def to_dict(self) -> dict:
        out = dict(self.metrics)
        out.update({"reason": self.reason, "completed": self.reason == "coverage", "steps": self.steps,
                    "wall_s": self.wall_s, "decisions": int(sum(self.decisions)), "stays": int(sum(self.stays)),
                    "decision_s": self.decision_s})
        for r, n, k in zip(out["robots"], self.decisions, self.stays, strict=True):
            r["decisions"], r["stays"] = n, k
        return out


class Explorer:
    """Drives a :class:`World` with one policy (wrapped in a :class:`Brain`) per robot."""

    def __init__(self, world: World, policies: Sequence[Policy], config: ExploreConfig | None = None) -> None:
        if len(policies) != world.n:
            raise ValueError(f"{world.n} robots but {len(policies)} policies")
        self.world = world
        self.config = config or ExploreConfig()
        self.brains = [Brain(p, self.config.redecide_distance) for p in policies]
        self.max_steps = self.config.max_steps or default_max_steps(world)

    def observation(self, u: int) -> Observation:
        """Robot ``u``'s observation; teammates' data only for policies that use it."""
        w = self.world
        if not self.brains[u].policy.uses_shared:
            return Observation(u, w.poses[u], w.local_map(u))
        heard = [v for v in range(w.n) if v != u and w.alive[v] and w.linked(u, v)]
        mates = {v: w.poses[v] for v in heard}
        claimed = {v: self.brains[v].goal for v in heard if self.brains[v].goal is not None}
        return Observation(u, w.poses[u], w.local_map(u), mates, claimed)

    def step(self) -> bool:
        """Advance one step; ``False`` when no robot has anywhere to go."""
        w = self.world
        moves = {}
        for u in np.flatnonzero(w.alive):
            cell = self.brains[u].plan(self.observation(u), int(w.map_version[u]))
            if cell is not None:
                moves[int(u)] = cell
        if not moves and not any(self.brains[u].staying for u in np.flatnonzero(w.alive)):
            return False  # (a robot that stayed decides again next step, when no teammate holds a goal)
        before = list(w.poses)
        sensed = w.move_all([moves.get(u) for u in range(w.n)])  # one kernel call, as moving them in turn
        for u, cell in moves.items():
            if sensed[u] is None:
                raise InvalidMove(f"robot {u} cannot move from {before[u]} to {cell} in one step")
            self.brains[u].moved(before[u], cell)
        w.end_step()
        return True

    def run(self, progress: Callable[[float, int], None] | None = None, *,
            stop_on_interrupt: bool = False) -> ExplorationResult:
        """Explore until done; ``progress(coverage, step)`` is called after every step.

        Ctrl-C propagates as ``KeyboardInterrupt`` (a run inside a training, an evaluation or a sweep must stop
        the whole job), unless ``stop_on_interrupt``: then it ends this run with the reason "interrupted" and
        what was explored so far (a user's single run, as ``fleet explore`` does)."""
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
            if not stop_on_interrupt:
                raise
            reason = "interrupted"
        if reason == "step_limit" and w.coverage >= self.config.target_coverage:
            reason = "coverage"
        return ExplorationResult(
            reason=reason, steps=w.steps, wall_s=time.perf_counter() - t0, metrics=w.metrics.summary(),
            trails=[list(t) for t in w.trails], curve=list(w.metrics.curve),
            decisions=[b.decisions for b in self.brains], stays=[b.stays for b in self.brains],
            decision_s=sum(b.decision_s for b in self.brains))


def default_max_steps(world: World) -> int:
    """A step limit no sane exploration reaches: a safety net, not a target."""
    h, w = world.shape
    return 20 * (h + w) + 4 * world.truth.n_explorable // max(world.n, 1)


RunMap = Callable[[Callable[[int], dict], int], list[dict]]
"""How a learner runs its ``n`` independent evaluation runs: ``run_map(run, n)`` is ``[run(0), ..., run(n - 1)]``,
in that order, however they are spread (``fleet.workers.fork_map`` runs them on worker processes)."""


def run_in_turn(run: Callable[[int], dict], n: int) -> list[dict]:
    """The runs one after another, here (the default :data:`RunMap`)."""
    return [run(i) for i in range(n)]
