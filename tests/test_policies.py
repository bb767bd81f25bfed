"""Exploration policies: decisions on a hand-made map, coordination, and whole explorations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agents.explore import Explorer
from agents.frontiers import is_frontier
from agents.policies import CLASSICAL, Decision, Observation, make_policy
from agents.policies.base import Policy
from world.grid import FREE, OCCUPIED, UNKNOWN, Cell, is_valid_move, path_length
from world.maps import GroundTruth, load_map, random_starts
from world.sim import InvalidMove, World

from .conftest import EXPLORE_BENCH, explore_bench_maps

BENCH_MAPS = explore_bench_maps()

LEFT_GOAL: Cell = (10, 10)
RIGHT_GOAL: Cell = (10, 30)


def corridor_map() -> np.ndarray:
    """A 21 x 41 hall, known in columns 10..30 only: two equal frontier clusters at columns 10 and 30.

    Walls (rows 4 and 16) bound the hall; everything left of column 10 and right of
    column 30 is unknown, so the free cells of columns 10 and 30 (rows 5..15) are
    the two frontier clusters, 11 cells each, mirror images of each other.
    """
    known = np.full((21, 41), UNKNOWN, dtype=np.uint8)
    known[4:17, 10:31] = OCCUPIED
    known[5:16, 10:31] = FREE
    return known


def check_decision(known: np.ndarray, pose: Cell, d: Decision | None) -> Decision:
    """``d`` is a path from ``pose`` over free cells to a frontier cell; returns it."""
    assert d is not None
    path = np.asarray(d.path)
    assert tuple(path[0]) == pose
    assert tuple(path[-1]) == d.goal
    free = known == FREE
    assert all(is_valid_move(free, tuple(a), tuple(b)) for a, b in zip(path[:-1], path[1:], strict=True))
    assert is_frontier(known, d.goal)
    assert d.cost == pytest.approx(path_length(path))
    return d


@pytest.mark.parametrize("name", sorted(CLASSICAL))
def test_decision_is_a_valid_path_to_a_frontier(name: str) -> None:
    known = corridor_map()
    for pose in [(10, 20), (6, 13), (14, 28)]:
        check_decision(known, pose, make_policy(name).decide(Observation(0, pose, known)))


@pytest.mark.parametrize("name", sorted(CLASSICAL))
def test_decision_with_a_teammate_is_valid(name: str) -> None:
    known = corridor_map()
    obs = Observation(0, (10, 20), known, teammates={1: (8, 14)}, claimed={1: LEFT_GOAL})
    check_decision(known, obs.pose, make_policy(name).decide(obs))


@pytest.mark.parametrize("name", sorted(CLASSICAL))
def test_no_reachable_frontier_gives_none(name: str) -> None:
    fully_known = np.where(corridor_map() == UNKNOWN, OCCUPIED, corridor_map()).astype(np.uint8)
    assert make_policy(name).decide(Observation(0, (10, 20), fully_known, teammates={1: (8, 14)})) is None
    # Frontiers exist, but the robot is walled in away from them.
    walled = corridor_map()
    walled[5:16, 18] = OCCUPIED
    walled[5:16, 22] = OCCUPIED
    assert make_policy(name).decide(Observation(0, (10, 20), walled)) is None


@pytest.mark.parametrize("name", sorted(CLASSICAL))
def test_same_observation_same_decision(name: str) -> None:
    known = corridor_map()
    obs = Observation(0, (9, 19), known, teammates={1: (12, 24)}, claimed={1: RIGHT_GOAL})
    a, b = make_policy(name).decide(obs), make_policy(name).decide(obs)
    assert a is not None and b is not None
    assert a.goal == b.goal and a.cost == b.cost
    np.testing.assert_array_equal(a.path, b.path)


@pytest.mark.parametrize("name", ["coordinated", "cost_function"])
@pytest.mark.parametrize(("claimed", "side"), [(LEFT_GOAL, "right"), (RIGHT_GOAL, "left")])
def test_avoids_the_cluster_a_teammate_claimed(name: str, claimed: Cell, side: str) -> None:
    known = corridor_map()
    obs = Observation(0, (10, 20), known, teammates={1: (10, 19)}, claimed={1: claimed})
    d = check_decision(known, obs.pose, make_policy(name).decide(obs))
    assert d.goal[1] == (30 if side == "right" else 10)


def test_greedy_ignores_the_teammate() -> None:
    """Greedy reads no shared data: both robots head for the same (nearer) cluster."""
    known = corridor_map()
    a = make_policy("greedy").decide(Observation(0, (10, 12), known))
    b = make_policy("greedy").decide(Observation(1, (10, 16), known))
    assert a is not None and b is not None
    assert a.goal[1] == b.goal[1] == 10


@pytest.mark.parametrize("claims", [False, True])
def test_assignment_splits_two_robots(claims: bool) -> None:
    """Both robots are nearer the left cluster; the assignment still sends them to different ones."""
    known = corridor_map()
    poses = {0: (10, 12), 1: (10, 16)}
    policy = make_policy("coordinated_assignment")
    first = policy.decide(Observation(0, poses[0], known, teammates={1: poses[1]}))
    claimed = {0: first.goal} if claims else {}
    second = policy.decide(Observation(1, poses[1], known, teammates={0: poses[0]}, claimed=claimed))
    check_decision(known, poses[0], first)
    check_decision(known, poses[1], second)
    assert (first.goal[1], second.goal[1]) == (10, 30)


def test_assignment_with_more_robots_than_clusters() -> None:
    """Two teammates take the two clusters; the left-over robot goes to its nearest one."""
    known = corridor_map()
    obs = Observation(0, (10, 19), known, teammates={1: (10, 12), 2: (10, 28)})
    assert check_decision(known, obs.pose, make_policy("coordinated_assignment").decide(obs)).goal[1] == 10


@pytest.mark.parametrize("name", ["coordinated_assignment", "mmpf"])
def test_teammate_off_the_map_is_skipped(name: str) -> None:
    known = corridor_map()
    obs = Observation(0, (10, 12), known, teammates={1: (0, 0)})  # (0, 0) is unknown to robot 0
    assert check_decision(known, obs.pose, make_policy(name).decide(obs)).goal[1] == 10


def test_mmpf_is_pushed_away_from_a_teammate() -> None:
    known = corridor_map()
    alone = make_policy("mmpf").decide(Observation(0, (10, 18), known))
    pushed = make_policy("mmpf").decide(Observation(0, (10, 18), known, teammates={1: (10, 14)}))
    assert alone is not None and alone.goal[1] == 10
    check_decision(known, (10, 18), pushed)
    assert pushed.goal[1] == 30


@pytest.mark.skipif(not BENCH_MAPS, reason=f"Explore-Bench maps not found in {EXPLORE_BENCH}")
@pytest.mark.parametrize("map_path", BENCH_MAPS, ids=lambda p: p.stem)
@pytest.mark.parametrize("name", sorted(CLASSICAL))
@pytest.mark.slow
def test_explores_explore_bench_maps(name: str, map_path: Path) -> None:
    truth = load_map(map_path)
    world = World(truth, random_starts(truth, 2, np.random.default_rng(0)))
    result = Explorer(world, [make_policy(name), make_policy(name)]).run()
    assert result.reason == "coverage"
    assert world.coverage >= 0.98


def test_a_policy_path_that_jumps_is_refused_with_a_clear_error() -> None:
    """The explorer moves every robot of a step in one call; a path that is not one legal step a cell is still
    an InvalidMove naming the robot and the cells."""
    class Jumper(Policy):
        name = "jumper"

        def decide(self, obs: Observation) -> Decision:
            r, c = obs.pose
            return Decision((r, c + 3), np.array([[r, c], [r, c + 3]]), 3.0)

    known = np.zeros((9, 9), dtype=np.uint8)
    known[0, :] = known[-1, :] = known[:, 0] = known[:, -1] = OCCUPIED
    world = World(GroundTruth(known), [(4, 2), (6, 2)])
    with pytest.raises(InvalidMove, match=r"robot 0 cannot move from \(4, 2\) to \(4, 5\)"):
        Explorer(world, [Jumper(), Jumper()]).step()
