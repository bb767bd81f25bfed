"""Tests for the ray-casting range sensor (``world.sensor``) on small hand-made grids."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from world.grid import FREE, OCCUPIED, UNKNOWN
from world.sensor import Sensor


@cache
def sensor(r: int) -> Sensor:
    """Sensors are immutable once built; share them across tests to keep the suite fast."""
    return Sensor(r)


def scan(truth: np.ndarray, pose: tuple[int, int], r: int) -> tuple[np.ndarray, np.ndarray]:
    flat, states = sensor(r).bind(truth).scan(pose)
    return np.asarray(flat), np.asarray(states)


def visible_mask(truth: np.ndarray, pose: tuple[int, int], r: int) -> np.ndarray:
    flat, _ = scan(truth, pose, r)
    m = np.zeros(truth.size, dtype=bool)
    m[flat] = True
    return m.reshape(truth.shape)


def distances(shape: tuple[int, int], pose: tuple[int, int]) -> np.ndarray:
    ys, xs = np.mgrid[: shape[0], : shape[1]]
    return np.hypot(ys - pose[0], xs - pose[1])


def assert_scan_invariants(truth: np.ndarray, pose: tuple[int, int], r: int) -> None:
    """Properties every scan must satisfy, whatever the map."""
    flat, states = scan(truth, pose, r)
    assert flat.ndim == 1 and states.shape == flat.shape
    assert np.all((flat >= 0) & (flat < truth.size)), "flat index outside the map"
    assert len(np.unique(flat)) == len(flat), "a cell is reported twice"
    own = pose[0] * truth.shape[1] + pose[1]
    assert own in flat.tolist(), "the robot's own cell is not reported"
    np.testing.assert_array_equal(states, truth.ravel()[flat])
    assert not np.any(states == UNKNOWN), "an outside (UNKNOWN) cell was revealed"
    ys, xs = np.divmod(flat, truth.shape[1])
    d = np.hypot(ys - pose[0], xs - pose[1])
    assert d.max() <= r + 1e-12
    # Rays are 8-connected and see past free cells only: every visible cell other than the
    # robot's own has a visible FREE 8-neighbour strictly closer to the robot.
    vis = np.zeros(truth.shape, dtype=bool)
    vis[ys, xs] = True
    h, w = truth.shape
    for y, x, dd in zip(ys.tolist(), xs.tolist(), d.tolist(), strict=True):
        if (y, x) == tuple(pose):
            continue
        ok = False
        for yy in range(max(y - 1, 0), min(y + 2, h)):
            for xx in range(max(x - 1, 0), min(x + 2, w)):
                if vis[yy, xx] and truth[yy, xx] == FREE and np.hypot(yy - pose[0], xx - pose[1]) < dd:
                    ok = True
        assert ok, f"cell {(y, x)} is visible without a visible free cell in front of it"


# ---------------------------------------------------------------- range


@pytest.mark.parametrize("r", [1, 2, 3, 5, 8, 13, 35])
def test_range_on_all_free_map(r: int) -> None:
    n = 2 * r + 7
    truth = np.zeros((n, n), dtype=np.uint8)
    pose = (n // 2, n // 2)
    vis = visible_mask(truth, pose, r)
    d = distances(truth.shape, pose)
    assert not np.any(vis & (d > r)), "a cell beyond the range is visible"
    assert np.all(vis[d <= r - 1]), "a cell within range - 1 is not visible on a free map"
    assert_scan_invariants(truth, pose, r)


def test_range_one_sees_the_four_neighbours() -> None:
    truth = np.zeros((5, 5), dtype=np.uint8)
    vis = visible_mask(truth, (2, 2), 1)
    expected = np.zeros((5, 5), dtype=bool)
    expected[2, 2] = expected[1, 2] = expected[3, 2] = expected[2, 1] = expected[2, 3] = True
    np.testing.assert_array_equal(vis, expected)


@pytest.mark.parametrize("bad", [0, -1, 501])
def test_bad_range_is_rejected(bad: int) -> None:
    with pytest.raises(ValueError):
        Sensor(bad)


# ---------------------------------------------------------------- occlusion


def test_single_obstacle_is_revealed_and_hides_cells_straight_behind() -> None:
    truth = np.zeros((21, 21), dtype=np.uint8)
    truth[10, 8] = OCCUPIED
    flat, states = scan(truth, (10, 5), 15)
    seen = dict(zip(flat.tolist(), states.tolist(), strict=True))
    assert seen.get(10 * 21 + 8) == OCCUPIED, "the first occupied cell on the ray must be revealed as occupied"
    for c in range(9, 21):
        assert 10 * 21 + c not in seen, f"cell (10, {c}) straight behind the obstacle is visible"
    # The free cells in front of it are seen.
    for c in range(5, 8):
        assert seen.get(10 * 21 + c) == FREE


def test_full_wall_blocks_everything_behind_it() -> None:
    truth = np.zeros((21, 21), dtype=np.uint8)
    truth[:, 12] = OCCUPIED
    pose = (10, 5)
    vis = visible_mask(truth, pose, 15)
    assert not vis[:, 13:].any(), "a cell behind a full-height wall is visible"
    assert vis[10, 12] and truth[10, 12] == OCCUPIED
    # Every wall cell within range is reachable by a clear ray, hence revealed.
    d = distances(truth.shape, pose)
    assert vis[:, 12][d[:, 12] <= 14].all()
    assert_scan_invariants(truth, pose, 15)


def test_long_wall_shadow() -> None:
    truth = np.zeros((21, 21), dtype=np.uint8)
    truth[3:18, 12] = OCCUPIED
    pose = (10, 5)
    flat, states = scan(truth, pose, 15)
    vis = visible_mask(truth, pose, 15)
    assert not vis[3:18, 13:].any(), "cells straight behind the long wall are visible"
    assert vis[3:18, 12].all(), "the wall's own cells facing the robot must be revealed"
    seen = dict(zip(flat.tolist(), states.tolist(), strict=True))
    assert all(seen[r * 21 + 12] == OCCUPIED for r in range(3, 18))
    # Around the ends of the wall the sensor does see past column 12.
    assert vis[0:3, 13].any() and vis[18:21, 13].any()
    assert_scan_invariants(truth, pose, 15)


def test_thick_wall_only_front_face_is_seen() -> None:
    truth = np.zeros((15, 15), dtype=np.uint8)
    truth[:, 7:9] = OCCUPIED
    vis = visible_mask(truth, (7, 3), 10)
    assert vis[7, 7]
    assert not vis[:, 8].any(), "a wall cell behind another wall cell is visible"
    assert not vis[:, 9:].any()


def test_robot_enclosed_by_walls_sees_only_the_walls() -> None:
    truth = np.zeros((9, 9), dtype=np.uint8)
    truth[3:6, 3:6] = OCCUPIED
    truth[4, 4] = FREE
    flat, states = scan(truth, (4, 4), 4)
    got = sorted(zip(*np.divmod(flat, 9), strict=True))
    expected = sorted((y, x) for y in range(3, 6) for x in range(3, 6))
    assert [(int(y), int(x)) for y, x in got] == expected
    assert sorted(states.tolist()) == [FREE] + [OCCUPIED] * 8


# ---------------------------------------------------------------- outside of the building


def test_outside_is_never_returned_and_blocks_rays() -> None:
    truth = np.zeros((21, 21), dtype=np.uint8)
    truth[:, 12] = UNKNOWN  # a strip of "outside" cutting the map
    truth[0:2, :] = UNKNOWN
    pose = (10, 5)
    flat, states = scan(truth, pose, 15)
    assert not np.any(truth.ravel()[flat] == UNKNOWN)
    assert not np.any(states == UNKNOWN)
    vis = visible_mask(truth, pose, 15)
    assert not vis[:, 12:].any(), "outside cells block the sensor: nothing beyond them is visible"
    assert_scan_invariants(truth, pose, 15)


def test_room_inside_outside_region() -> None:
    truth = np.full((15, 15), UNKNOWN, dtype=np.uint8)
    truth[3:12, 3:12] = OCCUPIED
    truth[4:11, 4:11] = FREE
    pose = (7, 7)
    flat, states = scan(truth, pose, 35)
    expected = np.flatnonzero(truth.ravel() != UNKNOWN)
    np.testing.assert_array_equal(np.sort(flat), expected)
    np.testing.assert_array_equal(states, truth.ravel()[flat])


# ---------------------------------------------------------------- map borders


@pytest.mark.parametrize("shape", [(7, 9), (1, 6), (3, 3), (1, 1)])
@pytest.mark.parametrize("r", [1, 3, 35])
def test_scans_at_every_cell_of_small_maps(shape: tuple[int, int], r: int) -> None:
    truth = np.zeros(shape, dtype=np.uint8)
    for y in range(shape[0]):
        for x in range(shape[1]):
            assert_scan_invariants(truth, (y, x), r)
            vis = visible_mask(truth, (y, x), r)
            d = distances(shape, (y, x))
            np.testing.assert_array_equal(vis[d <= r - 1], True)
            assert not (vis & (d > r)).any()


def test_robot_in_corner_of_walled_map() -> None:
    truth = np.zeros((12, 12), dtype=np.uint8)
    truth[0, :] = truth[:, 0] = OCCUPIED
    truth[5, 1:8] = OCCUPIED
    for pose in [(1, 1), (1, 11), (11, 11), (11, 1), (4, 11)]:
        assert_scan_invariants(truth, pose, 6)
    vis = visible_mask(truth, (1, 1), 20)
    assert not vis[6:, 1:7].any(), "the wall at row 5 must hide the cells below it from (1, 1)"


def test_one_scanner_serves_many_poses() -> None:
    rng = np.random.default_rng(5)
    truth = rng.choice(np.array([FREE, OCCUPIED, UNKNOWN], dtype=np.uint8), size=(30, 40), p=[0.75, 0.15, 0.1])
    scanner = Sensor(9).bind(truth)
    free = np.argwhere(truth == FREE)
    for y, x in free[rng.choice(len(free), size=40, replace=False)].tolist():
        flat, states = scanner.scan((y, x))
        ref_flat, ref_states = Sensor(9).bind(truth).scan((y, x))
        np.testing.assert_array_equal(np.sort(flat), np.sort(ref_flat))
        assert_scan_invariants(truth, (y, x), 9)


# ---------------------------------------------------------------- random maps


@pytest.mark.parametrize("seed", range(8))
def test_invariants_on_random_maps(seed: int) -> None:
    rng = np.random.default_rng(seed)
    h, w = rng.integers(5, 25, size=2)
    truth = rng.choice(np.array([FREE, OCCUPIED, UNKNOWN], dtype=np.uint8), size=(h, w), p=[0.6, 0.3, 0.1])
    r = int(rng.integers(1, 12))
    free = np.argwhere(truth == FREE)
    if len(free) == 0:
        pytest.skip("no free cell")
    for y, x in free[rng.choice(len(free), size=min(10, len(free)), replace=False)].tolist():
        assert_scan_invariants(truth, (y, x), r)


def test_scan_does_not_modify_the_truth() -> None:
    truth = np.zeros((10, 10), dtype=np.uint8)
    truth[4, 2:8] = OCCUPIED
    truth[0, :] = UNKNOWN
    before = truth.copy()
    scanner = Sensor(5).bind(truth)
    scanner.scan((7, 5))
    scanner.scan((1, 1))
    np.testing.assert_array_equal(truth, before)


def reference_scan(truth: np.ndarray, pose: tuple[int, int], r: int) -> list[int]:
    """The sensor's rule walked cell by cell in Python: each ray sees up to its first non-free cell."""
    s = sensor(r)
    h, w = truth.shape
    seen: set[int] = set()
    for ray, n in zip(s._rays, s._lengths, strict=True):
        for dy, dx in ray[:n]:
            y, x = pose[0] + int(dy), pose[1] + int(dx)
            if not (0 <= y < h and 0 <= x < w) or truth[y, x] == UNKNOWN:
                break  # the outside blocks rays and is never revealed
            seen.add(y * w + x)
            if truth[y, x] != FREE:
                break
    return sorted(seen)


@pytest.mark.parametrize("seed", range(4))
def test_kernel_matches_a_cell_by_cell_walk(seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = rng.choice([FREE, OCCUPIED, UNKNOWN], size=(60, 70), p=[0.8, 0.15, 0.05]).astype(np.uint8)
    for r in (1, 7, 35):
        for pose in [(0, 0), (59, 69), (30, 35)] + [tuple(p) for p in rng.integers(0, 60, (5, 2))]:
            flat, states = scan(truth, pose, r)
            assert flat.tolist() == reference_scan(truth, pose, r)
            np.testing.assert_array_equal(states, truth.ravel()[flat])


def test_a_pose_outside_the_map_is_an_error() -> None:
    scanner = sensor(5).bind(np.zeros((10, 10), dtype=np.uint8))
    for pose in [(-1, 0), (0, 10), (10, 3)]:
        with pytest.raises(ValueError, match="outside the map"):
            scanner.scan(pose)


def test_a_deep_copied_world_senses_on_its_own() -> None:
    import copy

    from world.maps import GroundTruth
    from world.sim import World

    cells = np.zeros((40, 40), np.uint8)
    cells[0, :] = cells[-1, :] = cells[:, 0] = cells[:, -1] = 1
    world = World(GroundTruth(cells, 0.1, "box"), [(5, 5)])
    twin = copy.deepcopy(world)
    twin.move(0, (6, 6))
    twin.end_step()
    assert twin.poses[0] == (6, 6) and world.poses[0] == (5, 5)
    fresh = World(GroundTruth(cells, 0.1, "box"), [(5, 5)])
    fresh.move(0, (6, 6))
    fresh.end_step()
    assert np.array_equal(twin.local, fresh.local) and twin.metrics.known == fresh.metrics.known
