"""Tests for shortest paths (``agents.gridsearch``) and frontier detection (``agents.frontiers``).

The distance fields are checked against a plain-Python Dijkstra written from the
movement rules alone: 8-connected moves between free cells, cost 1 or sqrt 2, and a
diagonal only when both orthogonal neighbours are free.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest

from agents.frontiers import detect_frontiers, frontier_mask, is_frontier
from agents.gridsearch import distance_field, extract_path, nearest_frontier
from world.grid import FREE, OCCUPIED, UNKNOWN, is_valid_move, path_length

Cell = tuple[int, int]


# ---------------------------------------------------------------- brute-force references


def ref_distances(known: np.ndarray, start: Cell) -> np.ndarray:
    """Dijkstra over free cells, no corner cutting; inf where unreachable."""
    h, w = known.shape
    free = known == FREE
    dist = np.full((h, w), math.inf)
    dist[start] = 0.0
    heap = [(0.0, start)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if d > dist[r, c]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr == dc == 0:
                    continue
                rr, cc = r + dr, c + dc
                if not (0 <= rr < h and 0 <= cc < w) or not free[rr, cc]:
                    continue
                if dr and dc and not (free[r + dr, c] and free[r, c + dc]):
                    continue
                nd = d + (math.sqrt(2.0) if dr and dc else 1.0)
                if nd < dist[rr, cc]:
                    dist[rr, cc] = nd
                    heapq.heappush(heap, (nd, (rr, cc)))
    return dist


def ref_frontier_mask(known: np.ndarray) -> np.ndarray:
    """Free cells with an UNKNOWN 8-neighbour inside the map."""
    h, w = known.shape
    out = np.zeros((h, w), dtype=bool)
    for r in range(h):
        for c in range(w):
            if known[r, c] != FREE:
                continue
            out[r, c] = any(known[rr, cc] == UNKNOWN
                            for rr in range(max(r - 1, 0), min(r + 2, h))
                            for cc in range(max(c - 1, 0), min(c + 2, w)))
    return out


def ref_clusters(mask: np.ndarray) -> list[set[Cell]]:
    """8-connected components of ``mask`` by flood fill, in raster order of their first cell."""
    h, w = mask.shape
    seen: set[Cell] = set()
    out = []
    for r in range(h):
        for c in range(w):
            if not mask[r, c] or (r, c) in seen:
                continue
            comp = {(r, c)}
            stack = [(r, c)]
            seen.add((r, c))
            while stack:
                y, x = stack.pop()
                for yy in range(max(y - 1, 0), min(y + 2, h)):
                    for xx in range(max(x - 1, 0), min(x + 2, w)):
                        if mask[yy, xx] and (yy, xx) not in seen:
                            seen.add((yy, xx))
                            comp.add((yy, xx))
                            stack.append((yy, xx))
            out.append(comp)
    return out


def random_known(seed: int, *, unknown: float = 0.08) -> np.ndarray:
    rng = np.random.default_rng(seed)
    h, w = (int(v) for v in rng.integers(8, 21, size=2))
    return rng.choice(np.array([FREE, OCCUPIED, UNKNOWN], dtype=np.uint8), size=(h, w),
                      p=[0.7 - unknown, 0.3, unknown])


def random_free_cell(known: np.ndarray, seed: int) -> Cell:
    free = np.argwhere(known == FREE)
    r, c = free[np.random.default_rng(seed + 1000).integers(len(free))]
    return int(r), int(c)


def assert_valid_path(known: np.ndarray, path: np.ndarray, start: Cell, goal: Cell) -> None:
    free = known == FREE
    assert path.ndim == 2 and path.shape[1] == 2 and len(path) >= 1
    assert tuple(int(v) for v in path[0]) == tuple(start)
    assert tuple(int(v) for v in path[-1]) == tuple(goal)
    for a, b in zip(path[:-1].tolist(), path[1:].tolist(), strict=True):
        assert is_valid_move(free, tuple(a), tuple(b)), f"invalid step {a} -> {b}"
    assert all(free[r, c] for r, c in path.tolist())


SEEDS = range(30)


# ---------------------------------------------------------------- distance fields and paths


@pytest.mark.parametrize("seed", SEEDS)
def test_distance_field_matches_reference(seed: int) -> None:
    known = random_known(seed)
    if not (known == FREE).any():
        pytest.skip("no free cell")
    for k in range(3):
        start = random_free_cell(known, seed * 10 + k)
        got = distance_field(known, start)
        ref = ref_distances(known, start)
        assert got.shape == known.shape
        np.testing.assert_array_equal(np.isinf(got), np.isinf(ref))
        fin = np.isfinite(ref)
        np.testing.assert_allclose(got[fin], ref[fin], rtol=0, atol=1e-9)
        assert got[start] == 0.0
        assert np.all(np.isinf(got[known != FREE])), "a non-free cell got a finite distance"


@pytest.mark.parametrize("seed", SEEDS)
def test_extract_path_is_valid_and_optimal(seed: int) -> None:
    known = random_known(seed)
    if not (known == FREE).any():
        pytest.skip("no free cell")
    start = random_free_cell(known, seed)
    dist = distance_field(known, start)
    for r in range(known.shape[0]):
        for c in range(known.shape[1]):
            path = extract_path(dist, known, (r, c))
            if np.isinf(dist[r, c]):
                assert path.shape == (0, 2), f"path to unreachable {(r, c)}"
                continue
            assert_valid_path(known, path, start, (r, c))
            assert path_length(path) == pytest.approx(dist[r, c], abs=1e-9)


def test_distance_field_does_not_leak_between_calls() -> None:
    """Workspaces are reused: a second search on a different map must not see the first one's state."""
    a = np.zeros((10, 10), dtype=np.uint8)
    b = np.zeros((10, 10), dtype=np.uint8)
    b[:, 5] = OCCUPIED
    da = distance_field(a, (0, 0))
    db = distance_field(b, (0, 0))
    np.testing.assert_array_equal(np.isinf(db), np.isinf(ref_distances(b, (0, 0))))
    np.testing.assert_array_equal(distance_field(a, (0, 0)), da)
    c = a.copy()
    c[0, 9] = c[9, 9] = c[9, 0] = UNKNOWN
    nearest_frontier(c, (0, 0), min_cluster=5)  # drops small clusters inside the shared workspace
    np.testing.assert_array_equal(distance_field(b, (0, 0)), db)


def test_distance_field_hand_checked() -> None:
    known = np.zeros((3, 4), dtype=np.uint8)
    known[1, 1] = OCCUPIED
    d = distance_field(known, (0, 0))
    s = math.sqrt(2.0)
    inf = math.inf
    # (1, 2): the diagonal from (0, 1) would cut the wall's corner, so it is reached via (0, 2);
    # (2, 1) likewise via (2, 0); (1, 3) diagonally from (0, 2); (2, 3) diagonally from (1, 2).
    expected = np.array([[0, 1, 2, 3],
                         [1, inf, 3, 2 + s],
                         [2, 3, 4, 3 + s]], dtype=float)
    np.testing.assert_allclose(d, expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(d, ref_distances(known, (0, 0)), rtol=0, atol=1e-12)


def test_no_corner_cutting_between_diagonal_walls() -> None:
    known = np.full((4, 4), OCCUPIED, dtype=np.uint8)
    known[0:2, 0:2] = FREE
    known[2:4, 2:4] = FREE  # touches the first room only diagonally at (1, 1)-(2, 2)
    d = distance_field(known, (0, 0))
    assert np.isinf(d[2, 2]) and np.isinf(d[3, 3])
    assert extract_path(d, known, (3, 3)).shape == (0, 2)


def test_unknown_cells_are_not_passable() -> None:
    known = np.zeros((3, 7), dtype=np.uint8)
    known[:, 3] = UNKNOWN
    d = distance_field(known, (1, 0))
    assert np.isinf(d[:, 3:]).all()
    known[2, 3] = FREE
    d = distance_field(known, (1, 0))
    assert d[1, 6] == pytest.approx(ref_distances(known, (1, 0))[1, 6])
    assert np.isfinite(d[1, 6])


@pytest.mark.parametrize("start", [(1, 1), (0, 3), (-1, 0), (0, 7), (5, 0)])
def test_start_not_free_is_an_error(start: Cell) -> None:
    known = np.zeros((4, 7), dtype=np.uint8)
    known[1, 1] = OCCUPIED
    known[0, 3] = UNKNOWN
    with pytest.raises(ValueError):
        distance_field(known, start)
    with pytest.raises(ValueError):
        nearest_frontier(known, start)


def test_wrong_map_type_is_an_error() -> None:
    with pytest.raises(TypeError):
        distance_field(np.zeros((4, 4), dtype=np.int64), (0, 0))
    with pytest.raises(TypeError):
        distance_field(np.zeros((4, 4, 1), dtype=np.uint8), (0, 0))


# ---------------------------------------------------------------- nearest_frontier


def expected_nearest(known: np.ndarray, start: Cell, min_cluster: int) -> float:
    """Cost of the nearest acceptable frontier cell by brute force (inf when none)."""
    ref = ref_distances(known, start)
    mask = ref_frontier_mask(known)
    clusters = ref_clusters(mask)
    best_big = best_any = math.inf
    for comp in clusters:
        for cell in comp:
            if cell == tuple(start):
                continue
            best_any = min(best_any, ref[cell])
            if len(comp) >= min_cluster:
                best_big = min(best_big, ref[cell])
    return best_big if math.isfinite(best_big) else best_any


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("min_cluster", [1, 3])
def test_nearest_frontier_matches_reference(seed: int, min_cluster: int) -> None:
    known = random_known(seed, unknown=0.12)
    if not (known == FREE).any():
        pytest.skip("no free cell")
    mask = ref_frontier_mask(known)
    sizes = {cell: len(comp) for comp in ref_clusters(mask) for cell in comp}
    for k in range(3):
        start = random_free_cell(known, seed * 7 + k)
        want = expected_nearest(known, start, min_cluster)
        got = nearest_frontier(known, start, min_cluster=min_cluster)
        if math.isinf(want):
            assert got is None
            continue
        assert got is not None
        goal, path, cost = got
        assert mask[goal], f"goal {goal} is not a frontier cell"
        assert goal != start
        assert cost == pytest.approx(want, abs=1e-9)
        assert_valid_path(known, path, start, goal)
        assert path_length(path) == pytest.approx(cost, abs=1e-9)
        ref = ref_distances(known, start)
        big_reachable = any(s >= min_cluster and np.isfinite(ref[c]) and c != start for c, s in sizes.items())
        if big_reachable:
            assert sizes[goal] >= min_cluster


def frontier_room() -> np.ndarray:
    """A room with a 1-cell frontier niche on the left and a 5-cell frontier on the right."""
    known = np.full((7, 16), OCCUPIED, dtype=np.uint8)
    known[1:6, 1:15] = FREE
    known[3, 0] = UNKNOWN        # niche: its only free neighbour is (3, 1)
    known[2, 1] = known[4, 1] = OCCUPIED
    known[1:6, 15] = UNKNOWN     # open side: frontier cells (1..5, 14)
    return known


def test_frontier_room_layout() -> None:
    fr = detect_frontiers(frontier_room())
    cells = {(int(r), int(c)) for r, c in zip(*np.divmod(fr.cells, 16), strict=True)}
    assert cells == {(3, 1)} | {(r, 14) for r in range(1, 6)}
    assert sorted(fr.sizes.tolist()) == [1, 5]


def test_nearest_frontier_min_cluster_one_takes_the_nearest() -> None:
    goal, path, cost = nearest_frontier(frontier_room(), (3, 5), min_cluster=1)
    assert goal == (3, 1)
    assert cost == pytest.approx(4.0)
    assert_valid_path(frontier_room(), path, (3, 5), (3, 1))


def test_nearest_frontier_skips_small_cluster() -> None:
    for min_cluster in (2, 3, 5):
        goal, path, cost = nearest_frontier(frontier_room(), (3, 5), min_cluster=min_cluster)
        assert goal == (3, 14)
        assert cost == pytest.approx(9.0)
        assert_valid_path(frontier_room(), path, (3, 5), (3, 14))
        assert path_length(path) == pytest.approx(9.0)


def test_nearest_frontier_falls_back_to_small_cluster() -> None:
    goal, _, cost = nearest_frontier(frontier_room(), (3, 5), min_cluster=6)
    assert goal == (3, 1) and cost == pytest.approx(4.0)
    known = frontier_room()
    known[1:6, 15] = OCCUPIED  # no big cluster at all
    goal, path, cost = nearest_frontier(known, (3, 12), min_cluster=3)
    assert goal == (3, 1) and cost == pytest.approx(11.0)
    assert_valid_path(known, path, (3, 12), (3, 1))


def test_nearest_frontier_skips_unreachable_big_cluster() -> None:
    known = frontier_room()
    known[1:6, 10] = OCCUPIED  # wall off the big frontier
    goal, _, cost = nearest_frontier(known, (3, 5), min_cluster=3)
    assert goal == (3, 1) and cost == pytest.approx(4.0)


def test_nearest_frontier_none_without_frontier() -> None:
    known = np.full((6, 6), OCCUPIED, dtype=np.uint8)
    known[1:5, 1:5] = FREE
    assert nearest_frontier(known, (2, 2)) is None
    assert nearest_frontier(known, (2, 2), min_cluster=3) is None
    # A frontier that cannot be reached is no answer either.
    known[0, 0] = UNKNOWN
    known[1:5, 2] = OCCUPIED
    assert frontier_mask(known)[1, 1]
    assert nearest_frontier(known, (2, 3)) is None


def test_nearest_frontier_never_returns_the_start() -> None:
    known = np.zeros((5, 9), dtype=np.uint8)
    known[2, 0] = UNKNOWN  # makes (1, 0), (1, 1), (2, 1), (3, 0), (3, 1) frontier cells, the start among them
    known[:, 8] = UNKNOWN
    assert is_frontier(known, (2, 1))
    goal, _, cost = nearest_frontier(known, (2, 1))
    assert goal != (2, 1)
    assert cost == pytest.approx(1.0)
    assert frontier_mask(known)[goal]


def test_nearest_frontier_leaves_no_state_behind() -> None:
    known = frontier_room()
    first = nearest_frontier(known, (3, 5), min_cluster=3)
    nearest_frontier(known, (3, 12), min_cluster=6)
    again = nearest_frontier(known, (3, 5), min_cluster=3)
    assert first[0] == again[0] and first[2] == again[2]
    np.testing.assert_array_equal(first[1], again[1])
    np.testing.assert_allclose(np.nan_to_num(distance_field(known, (3, 5)), posinf=-1),
                               np.nan_to_num(ref_distances(known, (3, 5)), posinf=-1))


# ---------------------------------------------------------------- frontier detection


def as_cells(fr, shape) -> list[Cell]:
    return [(int(r), int(c)) for r, c in zip(*np.divmod(fr.cells, shape[1]), strict=True)]


def test_two_separate_clusters() -> None:
    known = np.array([
        [1, 1, 1, 1, 1, 1, 1],
        [1, 0, 0, 0, 0, 0, 1],
        [1, 0, 0, 0, 0, 0, 2],
        [1, 0, 0, 0, 0, 0, 1],
        [1, 1, 2, 1, 1, 1, 1],
    ], dtype=np.uint8)
    fr = detect_frontiers(known)
    assert len(fr) == 2
    cells = as_cells(fr, known.shape)
    assert set(cells) == {(1, 5), (2, 5), (3, 5), (3, 1), (3, 2), (3, 3)}
    # Clusters are numbered by their smallest flat index: the right one starts at (1, 5).
    by_cluster = {k: {c for c, lab in zip(cells, fr.cluster.tolist(), strict=True) if lab == k} for k in range(2)}
    assert by_cluster[0] == {(1, 5), (2, 5), (3, 5)}
    assert by_cluster[1] == {(3, 1), (3, 2), (3, 3)}
    assert fr.sizes.tolist() == [3, 3]
    np.testing.assert_allclose(fr.centroids, [[2.0, 5.0], [3.0, 2.0]])
    assert [tuple(r) for r in fr.representatives.tolist()] == [(2, 5), (3, 2)]
    np.testing.assert_array_equal(fr.mask, ref_frontier_mask(known))


def test_diagonal_cells_form_one_cluster() -> None:
    known = np.array([
        [2, 1, 1, 1, 1],
        [1, 0, 1, 1, 1],
        [1, 1, 0, 1, 1],
        [1, 1, 1, 2, 1],
        [1, 1, 1, 1, 1],
    ], dtype=np.uint8)
    fr = detect_frontiers(known)
    assert set(as_cells(fr, known.shape)) == {(1, 1), (2, 2)}
    assert len(fr) == 1
    assert fr.sizes.tolist() == [2]
    np.testing.assert_allclose(fr.centroids, [[1.5, 1.5]])
    assert tuple(fr.representatives[0].tolist()) in {(1, 1), (2, 2)}


def test_l_shaped_cluster_centroid_and_representative() -> None:
    known = np.full((6, 6), OCCUPIED, dtype=np.uint8)
    known[1:5, 1:5] = FREE
    known[0, 1:5] = UNKNOWN   # the top wall is unknown: (1, 1..4) are frontier
    known[1:5, 5] = UNKNOWN   # the right wall too: (1..4, 4) are frontier
    fr = detect_frontiers(known)
    expected = {(1, 1), (1, 2), (1, 3), (1, 4), (2, 4), (3, 4), (4, 4)}
    assert set(as_cells(fr, known.shape)) == expected
    assert len(fr) == 1 and fr.sizes.tolist() == [7]
    cy = sum(r for r, _ in expected) / 7
    cx = sum(c for _, c in expected) / 7
    np.testing.assert_allclose(fr.centroids[0], [cy, cx])
    rep = tuple(fr.representatives[0].tolist())
    assert rep in expected
    d2 = {c: (c[0] - cy) ** 2 + (c[1] - cx) ** 2 for c in expected}
    assert d2[rep] == pytest.approx(min(d2.values()))
    # Centroid (13/7, 22/7): (1, 3) and (2, 4) tie as nearest; either is a valid representative.
    assert rep in {(1, 3), (2, 4)}


def test_no_frontiers() -> None:
    for known in (np.zeros((5, 5), dtype=np.uint8),           # all free: the border counts as known
                  np.full((5, 5), UNKNOWN, dtype=np.uint8),   # nothing known
                  np.full((5, 5), OCCUPIED, dtype=np.uint8)):
        fr = detect_frontiers(known)
        assert len(fr) == 0 and fr.cells.size == 0
        assert not fr.mask.any()
        assert fr.centroids.shape == (0, 2) and fr.representatives.shape == (0, 2)


def test_unknown_separated_by_wall_is_not_a_frontier() -> None:
    known = np.zeros((5, 7), dtype=np.uint8)
    known[:, 3] = OCCUPIED
    known[:, 4:] = UNKNOWN
    # Free cells at column 2 touch only the wall, not the unknown at column 4.
    assert len(detect_frontiers(known)) == 0
    known[2, 3] = FREE  # a door in the wall: the only free cell touching the unknown
    fr = detect_frontiers(known)
    assert as_cells(fr, known.shape) == [(2, 3)]


def test_frontier_at_map_edge() -> None:
    known = np.full((4, 6), UNKNOWN, dtype=np.uint8)
    known[0, 0:3] = FREE
    fr = detect_frontiers(known)
    assert set(as_cells(fr, known.shape)) == {(0, 0), (0, 1), (0, 2)}
    assert fr.sizes.tolist() == [3]
    assert tuple(fr.representatives[0].tolist()) == (0, 1)


@pytest.mark.parametrize("seed", range(20))
def test_detect_frontiers_matches_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    h, w = (int(v) for v in rng.integers(8, 41, size=2))
    known = np.full((h, w), UNKNOWN, dtype=np.uint8)
    # A known window somewhere inside the map (so the bounding-box shortcut is exercised).
    r0, c0 = int(rng.integers(0, h // 2)), int(rng.integers(0, w // 2))
    r1, c1 = int(rng.integers(r0 + 1, h + 1)), int(rng.integers(c0 + 1, w + 1))
    known[r0:r1, c0:c1] = rng.choice(np.array([FREE, OCCUPIED, UNKNOWN], dtype=np.uint8),
                                     size=(r1 - r0, c1 - c0), p=[0.6, 0.25, 0.15])
    fr = detect_frontiers(known)
    ref_mask = ref_frontier_mask(known)
    np.testing.assert_array_equal(fr.mask, ref_mask)
    np.testing.assert_array_equal(frontier_mask(known), ref_mask)
    assert np.all(np.diff(fr.cells) > 0), "frontier cells must be listed once each, in raster order"
    wide = known.astype(np.int16)
    for r in range(h):
        for c in range(w):
            assert is_frontier(known, (r, c)) == ref_mask[r, c], (r, c)
            assert is_frontier(wide, (r, c)) == ref_mask[r, c], (r, c)  # the other dtypes' numpy path
    clusters = ref_clusters(ref_mask)
    assert len(fr) == len(clusters)
    cells = as_cells(fr, known.shape)
    for k, comp in enumerate(clusters):  # ids follow the raster order of each cluster's first cell
        mine = {c for c, lab in zip(cells, fr.cluster.tolist(), strict=True) if lab == k}
        assert mine == comp
        assert fr.sizes[k] == len(comp)
        cy = sum(r for r, _ in comp) / len(comp)
        cx = sum(c for _, c in comp) / len(comp)
        np.testing.assert_allclose(fr.centroids[k], [cy, cx], atol=1e-12)
        rep = tuple(int(v) for v in fr.representatives[k])
        assert rep in comp, "the representative must be a cell of its cluster"
        d2 = min((r - cy) ** 2 + (c - cx) ** 2 for r, c in comp)
        assert (rep[0] - cy) ** 2 + (rep[1] - cx) ** 2 == pytest.approx(d2, abs=1e-12)


def test_keep_selects_and_renumbers_clusters() -> None:
    known = np.array([
        [1, 1, 1, 1, 1, 1, 1],
        [1, 0, 0, 0, 0, 0, 1],
        [1, 0, 0, 0, 0, 0, 2],
        [1, 0, 0, 0, 0, 0, 1],
        [1, 1, 2, 1, 1, 1, 1],
    ], dtype=np.uint8)
    fr = detect_frontiers(known)
    kept = fr.keep(np.array([1]))
    assert len(kept) == 1
    assert set(as_cells(kept, known.shape)) == {(3, 1), (3, 2), (3, 3)}
    assert kept.cluster.tolist() == [0, 0, 0]
    assert tuple(kept.representatives[0].tolist()) == (3, 2)
