"""How a robot acts while the frontier scorer trains, numpy only: shared by in-process training
(:class:`agents.scorer.Slot`) and the torch-free robot and arena processes of distributed training
(:mod:`fleet.train_robot`, :mod:`fleet.arena`), so that both make the same choices and rewards."""

from __future__ import annotations

import numpy as np

from agents.candidates import Candidates
from agents.frontiers import is_frontier
from agents.scorer_numpy import MASKED
from world.grid import Cell


def sample_choice(scores: np.ndarray, mask: np.ndarray, temperature: float, rng: np.random.Generator) -> np.ndarray:
    """Candidate indices (...,) sampled from softmax(scores / T) over the real candidates (Gumbel-max); a set
    without candidates gets index 0 (unused)."""
    s = np.asarray(scores, np.float64)
    return np.argmax(np.where(mask, s / temperature + rng.gumbel(size=s.shape), MASKED), axis=-1)


def rest_of_path(path: np.ndarray, pose: Cell) -> np.ndarray | None:
    """What is left of ``path`` from ``pose`` on (``None`` if the robot left it: a rejected move)."""
    at = np.flatnonzero((path == np.asarray(pose)).all(axis=1))
    return path[int(at[0]):] if at.size else None


def needs_decision(path: np.ndarray | None, known: np.ndarray, goal: Cell | None) -> bool:
    """Whether a robot keeping its goal must choose again: it reached the goal, lost its path, or the goal is
    no longer a frontier of its map (``ScorerConfig.decide == "goal"``)."""
    return path is None or len(path) < 2 or goal is None or not is_frontier(known, goal)


def kept_choice(c: Candidates, goal: Cell) -> int:
    """A robot that keeps its goal acts as if it chose the candidate whose goal is nearest it (-1: none)."""
    if not c.count:
        return -1
    return int(np.argmin(np.abs(c.goals[: c.count] - np.asarray(goal)).sum(axis=1)))


def settle_stays(stay: list[bool], holds_after: list[bool], holds_before: list[bool]) -> list[bool]:
    """Which robots' chosen stays stand, taken in id order: robot u may stay only while another robot holds a
    goal at its turn, those before it as they chose this step (``holds_after``, for the robots that did not
    stay), those after it as at the last step (``holds_before``). A stay that does not stand becomes the nearest
    frontier (a goal held), so some robot always explores (see :func:`agents.candidates.stay_row`)."""
    holds = list(holds_before)
    stands = []
    for u, s in enumerate(stay):
        ok = bool(s) and any(h for v, h in enumerate(holds) if v != u)
        stands.append(ok)
        holds[u] = not ok if s else bool(holds_after[u])
    return stands


def team_reward(distance_gained: float, n: int, max_moves: int, coverage_before: float, coverage_after: float,
                gamma: float, progress_weight: float) -> float:
    """``reward="team"``: minus the team's travel this step (in robot-steps of ``max_moves`` cells) plus the
    potential-based shaping ``k (gamma cov' - cov)`` on the coverage."""
    return progress_weight * (gamma * coverage_after - coverage_before) - distance_gained / (n * max_moves)
