"""Tests for the procedural indoor map generator (``world.generate``)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from world.generate import generate_indoor
from world.grid import FREE, OCCUPIED


def assert_valid_map(grid: np.ndarray, shape: tuple[int, int]) -> None:
    """Every guarantee of ``generate_indoor`` that holds for any map."""
    assert grid.shape == shape
    assert grid.dtype == np.uint8
    assert set(np.unique(grid).tolist()) <= {FREE, OCCUPIED}
    # The outer boundary is closed: robots can never leave the map.
    assert (grid[0, :] == OCCUPIED).all() and (grid[-1, :] == OCCUPIED).all()
    assert (grid[:, 0] == OCCUPIED).all() and (grid[:, -1] == OCCUPIED).all()
    # All free cells form one 4-connected region (ndimage.label's default is 4-connectivity).
    _, regions = ndimage.label(grid == FREE)
    assert regions == 1
    assert (grid == FREE).mean() >= 0.35


@pytest.mark.parametrize("shape", [(100, 100), (250, 250), (100, 300), (300, 100), (137, 211)])
@pytest.mark.parametrize("seed", [0, 1, 42])
def test_maps_are_valid(shape: tuple[int, int], seed: int) -> None:
    assert_valid_map(generate_indoor(*shape, seed), shape)


def test_largest_map_is_valid() -> None:
    assert_valid_map(generate_indoor(2000, 2000, 3), (2000, 2000))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"clutter": 0.0},
        {"clutter": 0.3, "furniture_size": 8},
        {"wall": 1, "door_width": 2, "corridor_width": 3},
        {"min_room": 8, "max_room": 20, "corridor_span": 40},
        {"corridor_span": 10**6},  # no corridors at all
    ],
)
def test_knobs_keep_guarantees(kwargs: dict) -> None:
    assert_valid_map(generate_indoor(250, 180, 7, **kwargs), (250, 180))


def test_same_arguments_give_same_map() -> None:
    a = generate_indoor(250, 250, 123, clutter=0.05)
    b = generate_indoor(250, 250, 123, clutter=0.05)
    np.testing.assert_array_equal(a, b)


def test_different_seeds_give_different_maps() -> None:
    maps = [generate_indoor(250, 250, seed) for seed in range(4)]
    for i in range(len(maps)):
        for j in range(i + 1, len(maps)):
            assert not np.array_equal(maps[i], maps[j])


def test_layout_has_rooms_and_clutter() -> None:
    """Walls split the floor into many rooms, and clutter adds obstacles inside them."""
    bare = generate_indoor(250, 250, 5, clutter=0.0)
    cluttered = generate_indoor(250, 250, 5, clutter=0.1)
    # Closing every door (by eroding the free space) leaves many separate rooms.
    _, rooms = ndimage.label(ndimage.binary_erosion(bare == FREE, iterations=3))
    assert rooms >= 10
    assert np.count_nonzero(cluttered == OCCUPIED) > np.count_nonzero(bare == OCCUPIED)


@pytest.mark.parametrize("shape", [(50, 50), (3000, 3000), (99, 500), (500, 2001)])
def test_sizes_out_of_range_raise(shape: tuple[int, int]) -> None:
    with pytest.raises(ValueError, match="must be in"):
        generate_indoor(*shape, 0)


@pytest.mark.parametrize(
    "args, kwargs",
    [
        ((250.0, 250, 0), {}),
        ((250, 250, -1), {}),
        ((250, 250, 0), {"clutter": -0.1}),
        ((250, 250, 0), {"clutter": 0.9}),
        ((250, 250, 0), {"wall": 0}),
        ((250, 250, 0), {"min_room": 3}),
        ((250, 250, 0), {"max_room": 10}),
        ((250, 250, 0), {"door_width": 0}),
    ],
)
def test_bad_arguments_raise(args: tuple, kwargs: dict) -> None:
    with pytest.raises(ValueError):
        generate_indoor(*args, **kwargs)
