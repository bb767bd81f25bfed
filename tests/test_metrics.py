"""Tests for the exploration metrics (``world.metrics``) and the world simulator (``world.sim``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from world.grid import FREE, OCCUPIED, SQRT2, UNKNOWN, path_length
from world.maps import GroundTruth, MapError
from world.metrics import MetricsTracker
from world.sim import InvalidMove, World, WorldConfig

# ---------------------------------------------------------------- MetricsTracker, by hand


def test_two_robot_coverage_and_overlap() -> None:
    m = MetricsTracker(2, 10, 10)
    m.observe(0, np.arange(0, 6))
    m.observe(1, np.arange(4, 10))
    assert m.coverage == 1.0
    assert m.known == 10
    assert m.cells_observed.tolist() == [6, 6]
    assert m.overlap == pytest.approx((6 + 6 - 10) / 10)
    assert m.overlap == pytest.approx(0.2)
    np.testing.assert_array_equal(np.flatnonzero(m.observed_mask(0)), np.arange(6))
    np.testing.assert_array_equal(np.flatnonzero(m.observed_mask(1)), np.arange(4, 10))


def test_repeated_observations_count_once() -> None:
    m = MetricsTracker(2, 10, 10)
    m.observe(0, np.arange(0, 6))
    m.observe(0, np.arange(3, 8))  # 3 of these are new to robot 0
    m.observe(1, np.array([0, 1]))
    m.observe(1, np.array([1, 2]))
    assert m.cells_observed.tolist() == [8, 3]
    assert m.known == 8
    assert m.coverage == pytest.approx(0.8)
    assert m.overlap == pytest.approx((8 + 3 - 8) / 8)


def test_partial_coverage_and_no_overlap() -> None:
    m = MetricsTracker(2, 10, 16)  # 16 map cells, 10 of them explorable
    m.observe(0, np.array([0, 1, 2]))
    m.observe(1, np.array([7, 8]))
    assert m.coverage == pytest.approx(0.5)
    assert m.overlap == 0.0


def test_overlap_with_nothing_known_is_zero() -> None:
    m = MetricsTracker(3, 5, 5)
    assert m.overlap == 0.0
    assert m.coverage == 0.0
    assert m.total_distance == 0.0


def test_needs_an_explorable_cell() -> None:
    with pytest.raises(ValueError):
        MetricsTracker(1, 0, 10)


def test_distance_and_moves() -> None:
    m = MetricsTracker(2, 10, 10)
    m.add_distance(0, 1.0)
    m.add_distance(0, SQRT2)
    m.add_distance(1, 1.0)
    assert m.distance.tolist() == pytest.approx([1 + SQRT2, 1.0])
    assert m.moves.tolist() == [2, 1]
    assert m.total_distance == pytest.approx(2 + SQRT2)


def test_d90_d98_recorded_at_first_crossing() -> None:
    m = MetricsTracker(2, 50, 50, resolution=0.1)
    m.record(0)
    m.add_distance(0, 1.0)
    m.observe(0, np.arange(0, 40))  # 0.80
    m.record(1)
    assert m.reached == {}
    m.add_distance(1, SQRT2)
    m.observe(1, np.arange(40, 45))  # exactly 0.90: "reaches" counts
    m.record(2)
    assert set(m.reached) == {0.90}
    assert m.reached[0.90]["distance"] == pytest.approx(1 + SQRT2)
    assert m.reached[0.90]["step"] == 2
    assert m.reached[0.90]["robot0_moves"] == 1
    m.add_distance(0, 1.0)
    m.add_distance(0, 1.0)
    m.record(3)  # no new cell: still 0.90, D90 unchanged
    m.observe(0, np.arange(45, 48))  # 0.96
    m.add_distance(1, 1.0)
    m.record(4)
    assert 0.98 not in m.reached
    m.observe(0, np.array([48]))  # 0.98 exactly
    m.add_distance(0, SQRT2)  # distance added before the record counts
    m.record(5)
    assert m.reached[0.98]["distance"] == pytest.approx(4 + 2 * SQRT2)
    assert m.reached[0.98]["step"] == 5
    assert m.reached[0.98]["robot0_moves"] == 4
    m.add_distance(0, 10.0)
    m.observe(1, np.array([49]))
    m.record(6)
    s = m.summary()
    assert s["coverage"] == 1.0
    assert s["d90"] == pytest.approx(1 + SQRT2)
    assert s["d98"] == pytest.approx(4 + 2 * SQRT2)
    assert s["d90_m"] == pytest.approx(0.1 * (1 + SQRT2))
    assert s["d98_m"] == pytest.approx(0.1 * (4 + 2 * SQRT2))
    assert s["steps_to_90"] == 2 and s["steps_to_98"] == 5
    assert s["explore_bench_robot0_moves_90"] == 1
    assert s["explore_bench_robot0_moves_98"] == 4
    assert s["distance"] == pytest.approx(14 + 2 * SQRT2)
    assert [p[0] for p in m.curve] == [0, 1, 2, 3, 4, 5, 6]
    assert [p[2] for p in m.curve] == pytest.approx([0.0, 0.8, 0.9, 0.9, 0.96, 0.98, 1.0])
    assert m.curve[2][1] == pytest.approx(1 + SQRT2)


def test_just_below_threshold_does_not_count() -> None:
    m = MetricsTracker(1, 1000, 1000)
    m.observe(0, np.arange(899))
    m.record(1)
    assert 0.90 not in m.reached
    m.observe(0, np.array([899]))
    m.record(2)
    assert m.reached[0.90]["step"] == 2


def test_both_thresholds_at_one_record() -> None:
    m = MetricsTracker(1, 10, 10)
    m.record(0)
    m.add_distance(0, 3.0)
    m.observe(0, np.arange(10))
    m.record(1)
    s = m.summary()
    assert s["d90"] == s["d98"] == pytest.approx(3.0)
    assert s["steps_to_90"] == s["steps_to_98"] == 1


def test_coverage_crossing_without_record_is_not_seen_until_record() -> None:
    m = MetricsTracker(1, 10, 10)
    m.observe(0, np.arange(10))
    m.add_distance(0, 1.0)
    assert m.reached == {}
    m.add_distance(0, 1.0)
    m.record(7)
    assert m.reached[0.90]["distance"] == pytest.approx(2.0)
    assert m.reached[0.90]["robot0_moves"] == 2


def test_summary_before_thresholds() -> None:
    m = MetricsTracker(2, 10, 10, resolution=0.05)
    m.observe(0, np.arange(3))
    m.add_distance(1, 2.0)
    m.record(1)
    s = m.summary()
    for key in ("d90", "d98", "d90_m", "d98_m", "steps_to_90", "steps_to_98", "overlap_at_98",
                "explore_bench_robot0_moves_90", "explore_bench_robot0_moves_98"):
        assert s[key] is None, key
    assert s["coverage"] == pytest.approx(0.3)
    assert s["distance_m"] == pytest.approx(0.1)


def test_summary_keys_and_robots() -> None:
    m = MetricsTracker(2, 10, 10, resolution=0.1)
    m.observe(0, np.arange(0, 6))
    m.observe(1, np.arange(4, 10))
    m.add_distance(0, 1.0)
    m.add_distance(0, SQRT2)
    m.add_distance(1, 1.0)
    m.record(1)
    s = m.summary()
    for key in ("coverage", "d90", "d98", "overlap", "robots", "distance", "explorable_cells", "known_cells"):
        assert key in s, key
    assert s["coverage"] == 1.0
    assert s["overlap"] == pytest.approx(0.2)
    assert s["overlap_at_98"] == pytest.approx(0.2)
    assert s["d90"] == s["d98"] == pytest.approx(2 + SQRT2)
    assert s["explorable_cells"] == 10 and s["known_cells"] == 10
    assert len(s["robots"]) == 2
    r0, r1 = s["robots"]
    assert r0["id"] == 0 and r1["id"] == 1
    assert r0["path_length"] == pytest.approx(1 + SQRT2)
    assert r1["path_length"] == pytest.approx(1.0)
    assert r0["path_length_m"] == pytest.approx(0.1 * (1 + SQRT2))
    assert r0["moves"] == 2 and r1["moves"] == 1
    assert r0["cells_observed"] == 6 and r1["cells_observed"] == 6
    # JSON-ready: plain Python numbers.
    json.dumps(s)


# ---------------------------------------------------------------- World


def walled(h: int, w: int) -> np.ndarray:
    cells = np.zeros((h, w), dtype=np.uint8)
    cells[0, :] = cells[-1, :] = cells[:, 0] = cells[:, -1] = OCCUPIED
    return cells


def two_rooms() -> np.ndarray:
    """Two rooms of 7x13 joined by a door at the bottom of the wall at column 14."""
    cells = walled(9, 29)
    cells[:, 14] = OCCUPIED
    cells[7, 14] = FREE
    return cells


def world(cells: np.ndarray, starts: list[tuple[int, int]], r: int = 3, period: int = 1) -> World:
    return World(GroundTruth(cells, 0.1, "t"), starts, WorldConfig(sensor_range=r, fusion_period=period))


def known_mask(w: World, u: int) -> np.ndarray:
    return (w.local_map(u) != UNKNOWN).ravel()


def test_move_refusals() -> None:
    cells = walled(8, 8)
    cells[2, 4] = OCCUPIED
    cells[3, 5] = OCCUPIED  # (2, 4) and (3, 5) pinch the diagonal (2, 5)-(3, 4)
    cells[5, 2] = OCCUPIED  # a single wall beside the diagonal (4, 2)-(5, 3)
    w = world(cells, [(3, 3), (2, 5)])
    refused = [
        (0, (3, 5)),  # two cells away
        (0, (5, 5)),  # two diagonally
        (0, (3, 3)),  # staying put is not a move
        (0, (2, 4)),  # into a wall
        (0, (0, 3)),  # into the border wall, non-adjacent as well
        (1, (3, 4)),  # diagonal between the two walls (2, 4) and (3, 5)
        (0, (-1, 3)),
    ]
    for u, target in refused:
        before = (w.poses[u], list(w.trails[u]), w.metrics.distance[u], w.metrics.moves[u])
        with pytest.raises(InvalidMove):
            w.move(u, target)
        assert (w.poses[u], w.trails[u], w.metrics.distance[u], w.metrics.moves[u]) == before
    w.move(0, (4, 3))
    with pytest.raises(InvalidMove):
        w.move(0, (5, 2))  # into a wall diagonally
    w.move(0, (4, 2))
    with pytest.raises(InvalidMove):
        w.move(0, (5, 3))  # diagonal with one orthogonal neighbour (5, 2) a wall: no corner cutting


def test_move_off_the_map_and_into_outside() -> None:
    cells = np.zeros((5, 5), dtype=np.uint8)
    cells[:, 4] = UNKNOWN
    w = world(cells, [(0, 0), (2, 3)])
    for target in [(-1, 0), (0, -1), (-1, -1)]:
        with pytest.raises(InvalidMove):
            w.move(0, target)
    with pytest.raises(InvalidMove):
        w.move(1, (2, 4))  # outside the building
    with pytest.raises(InvalidMove):
        w.move(1, (1, 4))


def test_removed_robot_cannot_move() -> None:
    w = world(walled(6, 6), [(2, 2), (3, 3)])
    w.remove(1)
    with pytest.raises(InvalidMove, match="not alive"):
        w.move(1, (3, 4))
    w.move(0, (2, 3))


def test_invalid_starts_and_config() -> None:
    cells = walled(6, 6)
    with pytest.raises(MapError, match="robot 1"):
        world(cells, [(2, 2), (0, 0)])
    with pytest.raises(ValueError):
        world(cells, [(2, 2)], period=-1)


def test_path_length_accounting() -> None:
    w = world(walled(10, 10), [(1, 1), (8, 8)])
    for cell in [(1, 2), (2, 3), (3, 4), (3, 5), (4, 5)]:  # straight, diagonal, diagonal, straight, straight
        w.move(0, cell)
    w.move(1, (7, 7))
    assert w.metrics.distance[0] == pytest.approx(3 + 2 * SQRT2)
    assert w.metrics.distance[1] == pytest.approx(SQRT2)
    assert w.metrics.moves.tolist() == [5, 1]
    assert w.poses == [(4, 5), (7, 7)]
    assert w.trails[0] == [(1, 1), (1, 2), (2, 3), (3, 4), (3, 5), (4, 5)]
    assert path_length(w.trails[0]) == pytest.approx(w.metrics.distance[0])
    w.end_step()
    s = w.metrics.summary()
    assert s["robots"][0]["path_length"] == pytest.approx(3 + 2 * SQRT2)
    assert s["robots"][1]["path_length"] == pytest.approx(SQRT2)
    assert s["distance"] == pytest.approx(3 + 3 * SQRT2)


def test_move_returns_new_cells_and_local_maps_match_truth() -> None:
    cells = walled(7, 20)
    w = world(cells, [(3, 2)], r=3)
    before = int(np.count_nonzero(known_mask(w, 0)))
    gained = w.move(0, (3, 3))
    assert gained == int(np.count_nonzero(known_mask(w, 0))) - before > 0
    assert w.move(0, (3, 2)) == 0  # stepping back reveals nothing new
    known = known_mask(w, 0)
    np.testing.assert_array_equal(w.local_map(0).ravel()[known], cells.ravel()[known])


def test_fusion_every_step() -> None:
    cells = two_rooms()
    w = world(cells, [(4, 3), (4, 25)], r=3, period=1)
    path0 = [(4, 4), (4, 5), (4, 6), (5, 7)]
    path1 = [(4, 24), (4, 23), (4, 22), (5, 21)]
    for a, b in zip(path0, path1, strict=True):
        w.move(0, a)
        w.move(1, b)
        w.end_step()
        union = w.metrics.observed_mask(0) | w.metrics.observed_mask(1)
        for u in range(2):
            np.testing.assert_array_equal(known_mask(w, u), union)
            np.testing.assert_array_equal(w.local_map(u), w.fused)
        np.testing.assert_array_equal(w.fused.ravel()[union], cells.ravel()[union])
        assert np.all(w.fused.ravel()[~union] == UNKNOWN)
    assert w.metrics.known == int(np.count_nonzero(union))


def test_fusion_period_zero_never_shares_new_observations() -> None:
    cells = two_rooms()
    w = world(cells, [(4, 3), (4, 25)], r=3, period=0)
    start0, start1 = known_mask(w, 0).copy(), known_mask(w, 1).copy()
    for a, b in zip([(4, 4), (4, 5), (4, 6), (4, 7)], [(4, 24), (4, 23), (4, 22), (4, 21)], strict=True):
        w.move(0, a)
        w.move(1, b)
        w.end_step()
    own0, own1 = w.metrics.observed_mask(0), w.metrics.observed_mask(1)
    # Robot 1's observations after the start never reach robot 0's map, and vice versa.
    np.testing.assert_array_equal(known_mask(w, 0), own0 | start0)
    np.testing.assert_array_equal(known_mask(w, 1), own1 | start1)
    assert np.any(w.local_map(0) != w.local_map(1))
    assert not np.any(known_mask(w, 0) & own1 & ~own0 & ~start0)


def test_fusion_period_zero_does_not_share_initial_scans() -> None:
    w = world(two_rooms(), [(4, 3), (4, 25)], r=3, period=0)
    for u in range(2):
        np.testing.assert_array_equal(known_mask(w, u), w.metrics.observed_mask(u))
    assert np.any(w.local_map(0) != w.local_map(1))


def test_fusion_every_third_step() -> None:
    cells = two_rooms()
    w = world(cells, [(4, 3), (4, 25)], r=3, period=3)
    # Right after the start (step 0) the initial scans are shared.
    union = w.metrics.observed_mask(0) | w.metrics.observed_mask(1)
    np.testing.assert_array_equal(known_mask(w, 0), union)
    path0 = [(4, 4), (4, 5), (4, 6), (4, 7), (4, 8), (4, 9), (4, 10)]
    path1 = [(4, 24), (4, 23), (4, 22), (4, 21), (4, 20), (4, 19), (4, 18)]
    shared_at = []
    for step, (a, b) in enumerate(zip(path0, path1, strict=True), start=1):
        w.move(0, a)
        w.move(1, b)
        w.end_step()
        assert w.steps == step
        own0, own1 = w.metrics.observed_mask(0), w.metrics.observed_mask(1)
        union = own0 | own1
        if known_mask(w, 0).sum() == union.sum():
            shared_at.append(step)
            for u in range(2):
                np.testing.assert_array_equal(known_mask(w, u), union)
            np.testing.assert_array_equal(w.local_map(0), w.local_map(1))
            np.testing.assert_array_equal(w.local_map(0), w.fused)
        else:
            assert np.any(own1 & ~own0 & ~known_mask(w, 0)), "robot 0 must miss some of robot 1's new cells"
            assert np.any(w.local_map(0) != w.local_map(1))
    assert shared_at == [3, 6]


def test_map_version_bumps_on_changes() -> None:
    w = world(walled(7, 20), [(3, 2), (3, 17)], r=3, period=1)
    v = w.map_version.copy()
    w.move(0, (3, 3))
    assert w.map_version[0] > v[0] and w.map_version[1] == v[1]
    w.end_step()
    assert np.all(w.map_version > v)


def test_coverage_counts_only_explorable_cells() -> None:
    cells = np.full((15, 15), UNKNOWN, dtype=np.uint8)
    cells[3:12, 3:12] = OCCUPIED
    cells[4:11, 4:11] = FREE
    n_explorable = 81
    w = world(cells, [(7, 7)], r=35)
    assert w.metrics.n_explorable == n_explorable
    assert w.metrics.known == n_explorable
    assert w.coverage == 1.0
    assert not np.any(w.local_map(0)[cells == UNKNOWN] != UNKNOWN), "outside cells were revealed"
    w.end_step()
    assert w.metrics.summary()["d90"] == 0.0


def test_coverage_grows_to_one_on_a_sweep() -> None:
    cells = np.full((7, 30), UNKNOWN, dtype=np.uint8)
    cells[1:6, 1:29] = OCCUPIED
    cells[2:5, 2:28] = FREE
    n_explorable = 5 * 28
    w = world(cells, [(3, 2)], r=3)
    assert w.truth.n_explorable == n_explorable
    covs = [w.coverage]
    for c in range(3, 28):
        w.move(0, (3, c))
        w.end_step()
        covs.append(w.coverage)
        seen = w.metrics.observed_mask(0)
        assert w.metrics.known == int(np.count_nonzero(seen & (cells.ravel() != UNKNOWN)))
        assert not np.any(seen & (cells.ravel() == UNKNOWN))
    assert all(b >= a for a, b in zip(covs, covs[1:], strict=False))
    assert covs[-1] == 1.0
    s = w.metrics.summary()
    assert s["explorable_cells"] == n_explorable
    assert s["d98"] is not None and s["d90"] <= s["d98"] <= 25.0
    assert s["explore_bench_robot0_moves_98"] == round(s["d98"])  # straight moves only
    assert math.isclose(s["distance"], 25.0)


def test_world_state_round_trip_continues_identically(tmp_path) -> None:
    from agents.explore import Explorer
    from agents.policies import make_policy
    from world.maps import load_map, random_starts

    truth = load_map("office")
    w1 = World(truth, random_starts(truth, 3, np.random.default_rng(4)), WorldConfig(35, 2))
    explorer = Explorer(w1, [make_policy("greedy") for _ in range(3)])
    for _ in range(61):  # an odd step with fusion every 2: unfused cells are part of the state
        explorer.step()
    np.savez(tmp_path / "s.npz", **w1.state())
    with np.load(tmp_path / "s.npz", allow_pickle=False) as z:
        w2 = World.restore(truth, {k: z[k] for k in z.files}, WorldConfig(35, 2))
    for _ in range(80):  # the same moves on both: the same maps and metrics
        before = list(w1.poses)
        explorer.step()
        for u in range(3):
            if w1.poses[u] != before[u]:
                w2.move(u, w1.poses[u])
        w2.end_step()
    assert w2.metrics.summary() == w1.metrics.summary()
    assert (w2.fused == w1.fused).all() and (w2.local == w1.local).all() and w2.trails == w1.trails
    assert w2.metrics.curve == w1.metrics.curve
