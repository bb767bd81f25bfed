"""The one small interface every exploration policy implements.

A policy maps an :class:`Observation` (the robot's local map, its own pose, and
optionally what teammates shared: their poses and current goals) to a
:class:`Decision` (a goal cell and the path to it), or to ``None`` when no frontier
is reachable. Policies are deterministic: the same observation gives the same decision.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from agents.navigation import Survey, Surveyor, path_to
from world.grid import Cell


@dataclass(frozen=True)
class Observation:
    """What a robot knows when it decides."""

    robot: int
    pose: Cell
    known: np.ndarray
    teammates: dict[int, Cell] = field(default_factory=dict)
    claimed: dict[int, Cell] = field(default_factory=dict)


@dataclass(frozen=True)
class Decision:
    """A goal cell, the path to it (first row = current pose) and its cost in cells; ``stay``: keep still
    this step and decide again at the next (goal = pose; teammates see no claimed goal)."""

    goal: Cell
    path: np.ndarray
    cost: float
    stay: bool = False

    @staticmethod
    def stay_at(pose: Cell) -> Decision:
        """The decision to stay at ``pose`` for one step."""
        cell = (int(pose[0]), int(pose[1]))
        return Decision(cell, np.asarray([cell], dtype=np.int64), 0.0, stay=True)


class Policy(ABC):
    """Chooses a frontier goal for one robot."""

    name: str = "policy"
    #: Whether the policy reads teammates' poses and goals (a fleet shares them only then).
    uses_shared: bool = False

    def __init__(self, min_frontier_size: int = 5) -> None:
        self.min_frontier_size = min_frontier_size

    @abstractmethod
    def decide(self, obs: Observation) -> Decision | None:
        """The robot's next goal, or ``None`` when it cannot reach any frontier."""

    @staticmethod
    def go_to(s: Survey, goal: Cell) -> Decision | None:
        """The :class:`Decision` for ``goal`` on survey ``s``."""
        path = path_to(s, goal)
        if len(path) == 0:
            return None
        return Decision((int(goal[0]), int(goal[1])), path, float(s.dist[goal]))

    @staticmethod
    def go_along(sv: Surveyor, goal: Cell) -> Decision | None:
        """The :class:`Decision` for ``goal``, its path from the search of ``sv``."""
        path, cost = sv.path(goal)
        if len(path) == 0:
            return None
        return Decision((int(goal[0]), int(goal[1])), path, cost)
