"""Tests for ground-truth map loading, saving and validation (``world.maps``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from world.grid import FREE, OCCUPIED, UNKNOWN
from world.maps import (
    GroundTruth,
    MapError,
    bundled_maps,
    check_connected,
    check_starts,
    free_components,
    load_map,
    random_starts,
    save_map,
)

from .conftest import EXPLORE_BENCH, explore_bench_maps

EXPLORE_BENCH_YAMLS = explore_bench_maps()
needs_explore_bench = pytest.mark.skipif(
    not EXPLORE_BENCH_YAMLS, reason=f"Explore-Bench maps not found in {EXPLORE_BENCH} (shared/ folder absent)")

# Cell counts from shared/maps/explore-bench/README.md: free, occupied, outside (205).
EXPLORE_BENCH_COUNTS = {
    "corner": (27948, 2305, 32247),
    "corridor": (27262, 1298, 33940),
    "loop": (19041, 1360, 42099),
    "loop_with_corridor": (30240, 1760, 30500),
    "room": (37830, 1980, 22690),
    "room_with_corner": (36694, 3026, 22780),
}


def room_map(h: int = 12, w: int = 15) -> np.ndarray:
    """A walled room with a pillar, surrounded by outside cells: all three states, connected free space."""
    cells = np.full((h, w), UNKNOWN, dtype=np.uint8)
    cells[1:-1, 2:-1] = OCCUPIED
    cells[2:-2, 3:-2] = FREE
    cells[5, 6:8] = OCCUPIED
    return cells


def write_pgm(path: Path, gray: np.ndarray) -> Path:
    Image.fromarray(np.asarray(gray, dtype=np.uint8), mode="L").save(path)
    return path


def write_yaml(path: Path, meta: object) -> Path:
    path.write_text(yaml.safe_dump(meta) if not isinstance(meta, str) else meta)
    return path


def to_gray(cells: np.ndarray) -> np.ndarray:
    gray = np.full(cells.shape, 205, dtype=np.uint8)
    gray[cells == FREE] = 254
    gray[cells == OCCUPIED] = 0
    return gray


# ---------------------------------------------------------------- Explore-Bench maps


@needs_explore_bench
@pytest.mark.parametrize("yaml_path", EXPLORE_BENCH_YAMLS, ids=lambda p: p.stem)
def test_explore_bench_map_loads(yaml_path: Path) -> None:
    truth = load_map(yaml_path)
    meta = yaml.safe_load(yaml_path.read_text())
    raw = np.asarray(Image.open(yaml_path.parent / meta["image"]))
    assert truth.shape == raw.shape == (250, 250)
    assert truth.cells.dtype == np.uint8
    assert truth.name == yaml_path.stem
    assert truth.resolution == pytest.approx(float(meta["resolution"]))
    assert set(np.unique(raw).tolist()) <= {0, 205, 254}
    np.testing.assert_array_equal(truth.cells == FREE, raw == 254)
    np.testing.assert_array_equal(truth.cells == OCCUPIED, raw == 0)
    np.testing.assert_array_equal(truth.cells == UNKNOWN, raw == 205)
    assert truth.n_explorable == int(np.count_nonzero(raw != 205))
    np.testing.assert_array_equal(truth.explorable, raw != 205)
    np.testing.assert_array_equal(truth.free, raw == 254)
    if yaml_path.stem in EXPLORE_BENCH_COUNTS:
        n_free, n_occ, n_out = EXPLORE_BENCH_COUNTS[yaml_path.stem]
        assert (np.count_nonzero(truth.cells == FREE), np.count_nonzero(truth.cells == OCCUPIED),
                np.count_nonzero(truth.cells == UNKNOWN)) == (n_free, n_occ, n_out)
        assert truth.n_explorable == n_free + n_occ
    _, sizes = free_components(truth.cells)
    assert len(sizes) == 1


@needs_explore_bench
def test_explore_bench_has_all_six_maps() -> None:
    assert {p.stem for p in EXPLORE_BENCH_YAMLS} >= set(EXPLORE_BENCH_COUNTS)


@needs_explore_bench
def test_explore_bench_paper_starts() -> None:
    """README: the paper's starts (60, 60), (150, 150) are free on room maps, not on corner."""
    room = load_map(EXPLORE_BENCH / "room.yaml")
    check_starts(room, [(60, 60), (150, 150)])
    corner = load_map(EXPLORE_BENCH / "corner.yaml")
    with pytest.raises(MapError, match=r"robot 1.*outside the building"):
        check_starts(corner, [(60, 60), (150, 150)])


# ---------------------------------------------------------------- bundled maps


def test_bundled_maps_exist() -> None:
    maps = bundled_maps()
    assert maps, "no bundled map"
    for name, path in maps.items():
        assert path.exists() and path.suffix == ".yaml" and path.stem == name


@pytest.mark.parametrize("name", sorted(bundled_maps()))
def test_bundled_map_loads(name: str) -> None:
    truth = load_map(bundled_maps()[name])
    assert truth.name == name
    assert truth.cells.dtype == np.uint8 and truth.cells.ndim == 2
    assert set(np.unique(truth.cells).tolist()) <= {FREE, OCCUPIED, UNKNOWN}
    assert np.count_nonzero(truth.cells == FREE) > 0
    assert truth.resolution > 0
    assert truth.n_explorable == np.count_nonzero(truth.cells != UNKNOWN)
    by_name = load_map(name)  # a bundled map can be named without a path
    np.testing.assert_array_equal(by_name.cells, truth.cells)


# ---------------------------------------------------------------- value interpretation


def test_pixel_values_map_to_states(tmp_path: Path) -> None:
    gray = np.array([[254, 255, 230, 210, 254, 205],
                     [0, 50, 80, 89, 254, 254],
                     [254, 254, 254, 254, 254, 254],
                     [100, 205, 254, 254, 254, 254]], dtype=np.uint8)
    truth = load_map(write_pgm(tmp_path / "v.pgm", gray))
    # p = (255 - v) / 255: free below 0.196, occupied above 0.65, unknown in between.
    expected = np.array([[FREE, FREE, FREE, FREE, FREE, UNKNOWN],
                         [OCCUPIED, OCCUPIED, OCCUPIED, OCCUPIED, FREE, FREE],
                         [FREE] * 6,
                         [UNKNOWN, UNKNOWN, FREE, FREE, FREE, FREE]], dtype=np.uint8)
    np.testing.assert_array_equal(truth.cells, expected)


def test_yaml_thresholds_and_negate_are_honoured(tmp_path: Path) -> None:
    gray = np.array([[254, 254, 254], [254, 128, 0], [254, 254, 254]], dtype=np.uint8)
    write_pgm(tmp_path / "t.pgm", gray)
    write_yaml(tmp_path / "a.yaml", {"image": "t.pgm", "resolution": 0.05, "occupied_thresh": 0.4,
                                      "free_thresh": 0.1})
    a = load_map(tmp_path / "a.yaml")
    assert a.cells[1, 1] == OCCUPIED  # p = 0.498 > 0.4
    assert a.resolution == pytest.approx(0.05)
    # negate: p = v / 255, so 254 is occupied and 0 is free.
    g2 = np.array([[0, 0, 0], [0, 254, 0], [0, 0, 0]], dtype=np.uint8)
    write_pgm(tmp_path / "n.pgm", g2)
    write_yaml(tmp_path / "n.yaml", {"image": "n.pgm", "resolution": 0.1, "negate": 1})
    n = load_map(tmp_path / "n.yaml")
    expected = np.zeros((3, 3), dtype=np.uint8)
    expected[1, 1] = OCCUPIED
    np.testing.assert_array_equal(n.cells, expected)


def test_image_path_relative_to_yaml(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sub = tmp_path / "maps"
    sub.mkdir()
    write_pgm(sub / "r.pgm", to_gray(room_map()))
    write_yaml(sub / "r.yaml", {"image": "r.pgm", "resolution": 0.1})
    monkeypatch.chdir(tmp_path)
    truth = load_map(Path("maps") / "r.yaml")
    np.testing.assert_array_equal(truth.cells, room_map())


# ---------------------------------------------------------------- round trip


@pytest.mark.parametrize("fmt", ["pgm", "png"])
def test_save_load_round_trip(tmp_path: Path, fmt: str) -> None:
    cells = room_map()
    truth = GroundTruth(cells, 0.05, "roomy")
    out = save_map(truth, tmp_path / "roomy.yaml", image_format=fmt)
    assert out == tmp_path / "roomy.yaml"
    image = tmp_path / f"roomy.{fmt}"
    assert image.exists()
    meta = yaml.safe_load(out.read_text())
    assert meta["image"] == image.name
    assert float(meta["resolution"]) == pytest.approx(0.05)
    assert set(np.unique(np.asarray(Image.open(image))).tolist()) == {0, 205, 254}
    back = load_map(out)
    np.testing.assert_array_equal(back.cells, cells)
    assert back.cells.dtype == np.uint8
    assert back.resolution == pytest.approx(0.05)
    assert back.name == "roomy"
    assert back.n_explorable == truth.n_explorable
    # The image alone loads to the same cells too.
    np.testing.assert_array_equal(load_map(image).cells, cells)


def test_save_rejects_unknown_format(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="image_format"):
        save_map(GroundTruth(room_map()), tmp_path / "x.yaml", image_format="bmp")


# ---------------------------------------------------------------- errors


def test_missing_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.yaml"
    with pytest.raises(MapError, match="no such file") as exc:
        load_map(missing)
    assert "nope.yaml" in str(exc.value)
    with pytest.raises(MapError, match="no such file"):
        load_map(tmp_path / "nope.pgm")
    with pytest.raises(MapError, match="no such file"):
        load_map("surely_not_a_bundled_map_name")


def test_garbage_pgm(tmp_path: Path) -> None:
    p = tmp_path / "junk.pgm"
    p.write_bytes(b"\x00\x01garbage bytes\xff" * 20)
    with pytest.raises(MapError, match="not a readable image") as exc:
        load_map(p)
    assert "junk.pgm" in str(exc.value)


def test_empty_pgm(tmp_path: Path) -> None:
    p = tmp_path / "empty.pgm"
    p.write_bytes(b"")
    with pytest.raises(MapError, match="empty.pgm"):
        load_map(p)


def test_truncated_pgm(tmp_path: Path) -> None:
    p = tmp_path / "cut.pgm"
    p.write_bytes(b"P5\n10 10\n255\n" + bytes([254]) * 50)  # header promises 100 pixels
    with pytest.raises(MapError, match="cut.pgm") as exc:
        load_map(p)
    assert "not a readable image" in str(exc.value)


def test_truncated_pgm_behind_yaml(tmp_path: Path) -> None:
    (tmp_path / "cut.pgm").write_bytes(b"P5\n10 10\n255\n" + bytes([254]) * 50)
    write_yaml(tmp_path / "cut.yaml", {"image": "cut.pgm", "resolution": 0.1})
    with pytest.raises(MapError, match="cut.pgm"):
        load_map(tmp_path / "cut.yaml")


def test_tiny_image_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(MapError, match="too small"):
        load_map(write_pgm(tmp_path / "tiny.pgm", np.full((2, 5), 254)))


def test_image_without_free_cells(tmp_path: Path) -> None:
    with pytest.raises(MapError, match="no free cell"):
        load_map(write_pgm(tmp_path / "walls.pgm", np.zeros((5, 5))))


@pytest.mark.parametrize("text", ["- a\n- b\n", "just a string\n", "42\n", ""])
def test_yaml_not_a_mapping(tmp_path: Path, text: str) -> None:
    p = tmp_path / "m.yaml"
    p.write_text(text)
    with pytest.raises(MapError, match="mapping") as exc:
        load_map(p)
    assert "m.yaml" in str(exc.value)


def test_invalid_yaml_syntax(tmp_path: Path) -> None:
    p = tmp_path / "broken.yaml"
    p.write_text("image: [r.pgm\nresolution: 0.1\n")
    with pytest.raises(MapError, match="not valid YAML"):
        load_map(p)


def test_binary_yaml(tmp_path: Path) -> None:
    p = tmp_path / "bin.yaml"
    p.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(MapError, match="bin.yaml"):
        load_map(p)


def test_yaml_missing_image(tmp_path: Path) -> None:
    p = write_yaml(tmp_path / "noimg.yaml", {"resolution": 0.1})
    with pytest.raises(MapError, match="missing key.*image") as exc:
        load_map(p)
    assert "noimg.yaml" in str(exc.value)


def test_yaml_missing_resolution(tmp_path: Path) -> None:
    write_pgm(tmp_path / "r.pgm", to_gray(room_map()))
    p = write_yaml(tmp_path / "nores.yaml", {"image": "r.pgm"})
    with pytest.raises(MapError, match="resolution"):
        load_map(p)


def test_yaml_image_does_not_exist(tmp_path: Path) -> None:
    p = write_yaml(tmp_path / "ghost.yaml", {"image": "ghost_image.pgm", "resolution": 0.1})
    with pytest.raises(MapError, match="does not exist") as exc:
        load_map(p)
    assert "ghost_image.pgm" in str(exc.value) and "ghost.yaml" in str(exc.value)


@pytest.mark.parametrize(("occ", "free"), [(0.1, 0.5), (0.3, 0.3), (1.5, 0.1), (0.65, -0.1)])
def test_bad_thresholds(tmp_path: Path, occ: float, free: float) -> None:
    write_pgm(tmp_path / "r.pgm", to_gray(room_map()))
    p = write_yaml(tmp_path / "th.yaml", {"image": "r.pgm", "resolution": 0.1, "occupied_thresh": occ,
                                           "free_thresh": free})
    with pytest.raises(MapError, match="free_thresh < occupied_thresh") as exc:
        load_map(p)
    assert "th.yaml" in str(exc.value)


def test_non_numeric_threshold(tmp_path: Path) -> None:
    write_pgm(tmp_path / "r.pgm", to_gray(room_map()))
    p = write_yaml(tmp_path / "th.yaml", {"image": "r.pgm", "resolution": 0.1, "occupied_thresh": "high"})
    with pytest.raises(MapError, match="numeric.*high"):
        load_map(p)


@pytest.mark.parametrize("res", ["fast", [0.1], {"a": 1}, None])
def test_non_numeric_resolution(tmp_path: Path, res: object) -> None:
    write_pgm(tmp_path / "r.pgm", to_gray(room_map()))
    p = write_yaml(tmp_path / "res.yaml", {"image": "r.pgm", "resolution": res})
    with pytest.raises(MapError, match="numeric") as exc:
        load_map(p)
    assert "res.yaml" in str(exc.value)


@pytest.mark.parametrize("res", [0, -0.1, ".nan"])
def test_non_positive_resolution(tmp_path: Path, res: object) -> None:
    write_pgm(tmp_path / "r.pgm", to_gray(room_map()))
    p = write_yaml(tmp_path / "res.yaml", f"image: r.pgm\nresolution: {res}\n")
    with pytest.raises(MapError, match="resolution must be positive"):
        load_map(p)


def test_unsupported_mode(tmp_path: Path) -> None:
    write_pgm(tmp_path / "r.pgm", to_gray(room_map()))
    p = write_yaml(tmp_path / "mode.yaml", {"image": "r.pgm", "resolution": 0.1, "mode": "scale"})
    with pytest.raises(MapError, match="trinary"):
        load_map(p)


# ---------------------------------------------------------------- connectivity


def split_room() -> np.ndarray:
    """Free space in two parts of 16 and 8 cells, cut by a wall; outside cells around."""
    cells = np.full((8, 12), UNKNOWN, dtype=np.uint8)
    cells[1:7, 1:11] = OCCUPIED
    cells[2:6, 2:6] = FREE    # 16 cells
    cells[2:6, 7:9] = FREE    # 8 cells
    return cells


def test_disconnected_free_space_is_an_error(tmp_path: Path) -> None:
    p = write_pgm(tmp_path / "split.pgm", to_gray(split_room()))
    with pytest.raises(MapError) as exc:
        load_map(p)
    msg = str(exc.value)
    assert "split.pgm" in msg
    assert "not connected" in msg
    assert "2 components" in msg
    assert "16, 8" in msg
    assert "keep_largest" in msg


def test_many_components_are_listed_largest_first() -> None:
    cells = np.full((5, 21), OCCUPIED, dtype=np.uint8)
    sizes = [1, 3, 2, 4, 1]
    c = 1
    for s in sizes:
        cells[2, c: c + s] = FREE
        c += s + 1
    with pytest.raises(MapError, match=r"5 components of sizes 4, 3, 2, 1, 1 cells"):
        check_connected(cells, source="row")


def test_keep_largest(tmp_path: Path) -> None:
    p = write_pgm(tmp_path / "split.pgm", to_gray(split_room()))
    truth = load_map(p, keep_largest=True)
    expected = split_room()
    expected[2:6, 7:9] = OCCUPIED
    np.testing.assert_array_equal(truth.cells, expected)
    _, sizes = free_components(truth.cells)
    assert sizes.tolist() == [16]
    # Outside cells are left alone; only the small component became occupied.
    np.testing.assert_array_equal(truth.cells == UNKNOWN, split_room() == UNKNOWN)


def test_keep_largest_when_largest_is_not_first_in_raster_order() -> None:
    cells = split_room()
    cells[2:6, 2:6] = OCCUPIED
    cells[2:4, 2:4] = FREE        # 4 cells, first in raster order
    cells[2:6, 7:10] = FREE       # 12 cells
    out = check_connected(cells, keep_largest=True)
    assert np.count_nonzero(out == FREE) == 12
    assert (out[2:6, 7:10] == FREE).all()
    assert (out[2:4, 2:4] == OCCUPIED).all()
    np.testing.assert_array_equal(check_connected(out), out)


def test_connected_map_is_returned_unchanged() -> None:
    cells = room_map()
    np.testing.assert_array_equal(check_connected(cells), cells)
    np.testing.assert_array_equal(check_connected(cells, keep_largest=True), cells)


def test_straight_neighbours_connect_free_space() -> None:
    cells = np.full((5, 5), OCCUPIED, dtype=np.uint8)
    cells[1, 1:4] = FREE
    cells[1:4, 3] = FREE
    _, sizes = free_components(cells)
    assert sizes.tolist() == [5]


def test_diagonal_pinch_is_not_connected_for_robots(tmp_path: Path) -> None:
    cells = np.full((7, 7), OCCUPIED, dtype=np.uint8)
    cells[1:3, 1:3] = FREE
    cells[3:6, 3:6] = FREE   # touches the first room only at (2, 2)-(3, 3)
    from world.grid import is_valid_move
    assert not is_valid_move(cells == FREE, (2, 2), (3, 3))  # robots cannot pass the pinch
    p = write_pgm(tmp_path / "pinch.pgm", to_gray(cells))
    with pytest.raises(MapError, match="not connected"):
        load_map(p)


# ---------------------------------------------------------------- starts


def test_check_starts_accepts_free_cells() -> None:
    truth = GroundTruth(room_map())
    check_starts(truth, [(2, 3), (9, 11), (5, 5)])
    check_starts(truth, [])


@pytest.mark.parametrize("start", [(-1, 4), (4, -1), (12, 4), (4, 15), (100, 100)])
def test_check_starts_outside_the_map(start: tuple[int, int]) -> None:
    truth = GroundTruth(room_map())
    with pytest.raises(MapError, match=r"robot 1 .*outside the 12x15 map"):
        check_starts(truth, [(2, 3), start])


def test_check_starts_on_occupied_cell() -> None:
    truth = GroundTruth(room_map())
    with pytest.raises(MapError, match=r"robot 2 at \(5, 6\).*occupied"):
        check_starts(truth, [(2, 3), (3, 3), (5, 6)])


def test_check_starts_on_outside_cell() -> None:
    truth = GroundTruth(room_map())
    with pytest.raises(MapError, match=r"robot 0 at \(0, 0\).*outside the building"):
        check_starts(truth, [(0, 0), (2, 3)])


def test_check_starts_rejects_duplicate_starts() -> None:
    truth = GroundTruth(room_map())
    with pytest.raises(MapError, match="robot 1"):
        check_starts(truth, [(2, 3), (2, 3)])


def test_random_starts_deterministic_and_free() -> None:
    truth = GroundTruth(room_map())
    a = random_starts(truth, 5, np.random.default_rng(7))
    b = random_starts(truth, 5, np.random.default_rng(7))
    assert a == b
    assert len(a) == 5 and len(set(a)) == 5
    for r, c in a:
        assert isinstance(r, int) and isinstance(c, int)
        assert truth.cells[r, c] == FREE
    check_starts(truth, a)
    others = {tuple(random_starts(truth, 5, np.random.default_rng(s))) for s in range(10)}
    assert len(others) > 1, "different seeds should give different starts"


def test_random_starts_can_fill_every_free_cell() -> None:
    truth = GroundTruth(room_map())
    n_free = int(np.count_nonzero(truth.cells == FREE))
    starts = random_starts(truth, n_free, np.random.default_rng(0))
    assert set(starts) == {tuple(int(v) for v in rc) for rc in np.argwhere(truth.cells == FREE)}
    with pytest.raises(MapError, match=f"{n_free + 1} robots on {n_free} free cells"):
        random_starts(truth, n_free + 1, np.random.default_rng(0))


@needs_explore_bench
def test_random_starts_on_explore_bench_room() -> None:
    truth = load_map(EXPLORE_BENCH / "room.yaml")
    starts = random_starts(truth, 8, np.random.default_rng(123))
    assert starts == random_starts(truth, 8, np.random.default_rng(123))
    assert all(truth.cells[s] == FREE for s in starts)
    check_starts(truth, starts)
