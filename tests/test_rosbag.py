"""ROS 2 bags end to end: a real `fleet explore` run exported (and recorded live), read back with rosbags and,
independently, with the mcap reader; maps loaded from bags with `--map bag:`, and broken bags refused clearly."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from fleet import report, rosbag
from fleet.cli import main
from fleet.rosbag import FREE_MAX, OCCUPIED_MIN, open_map, to_ros
from world.grid import FREE, OCCUPIED, UNKNOWN
from world.maps import MapError, load_map

from .conftest import EXPLORE_BENCH, run_fleet

JAZZY = get_typestore(Stores.ROS2_JAZZY)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest) -> dict[str, Path]:
    """A short room run (2 robots, the paper's starts, to 30%), recorded live, then exported by the CLI."""
    room = EXPLORE_BENCH / "room.yaml"
    if not room.exists():
        pytest.skip(f"Explore-Bench maps not found at {room.parent}")
    tmp = tmp_path_factory.mktemp("bag")
    out, live, bag = tmp / "run", tmp / "live", tmp / "bag"
    code = main(["explore", "--map", str(room), "--starts", "60,60", "150,150", "--policy", "cost_function",
                 "--target-coverage", "0.3", "--out", str(out), "--no-plot", "--quiet", "--rosbag", str(live),
                 "--rosbag-every", "7", "--rosbag-path-every", "20"])
    assert code == 0
    p = run_fleet("export", str(out), "--rosbag", str(bag), "--every", "5", "--map-every", "10")
    assert p.returncode == 0, p.stderr
    assert "exported" in p.stdout and "/map: " in p.stdout
    return {"room": room, "out": out, "live": live, "bag": bag}


def rosbags_messages(bag: Path) -> list[tuple[str, str, int, object]]:
    """(topic, type, log time, message) in the order rosbags yields them."""
    with Reader(bag) as reader:
        return [(c.topic, c.msgtype, t, JAZZY.deserialize_cdr(raw, c.msgtype))
                for c, t, raw in reader.messages()]


def cell_of(pose, shape: tuple[int, int], res: float, origin: tuple[float, float]) -> tuple[int, int]:
    """A pose in the map frame back to (row, col), row 0 at the top (the inverse of ROS's bottom-up rows)."""
    col = (pose.position.x - origin[0]) / res - 0.5
    row = shape[0] - 0.5 - (pose.position.y - origin[1]) / res
    assert abs(col - round(col)) < 1e-6 and abs(row - round(row)) < 1e-6
    return round(row), round(col)


def ros_values(cells: np.ndarray) -> np.ndarray:
    """Project states to ROS values, bottom row first (written here independently of fleet.rosbag)."""
    return np.flipud(np.choose(cells, [0, 100, -1])).astype(np.int8).ravel()


def test_export_reads_back_with_rosbags(run: dict[str, Path]) -> None:
    trails = report.read_trajectories(run["out"] / "trajectories.csv")
    fused = np.load(run["out"] / "fused_map.npy")
    curve = (run["out"] / "coverage.csv").read_text().splitlines()[1:]
    msgs = rosbags_messages(run["bag"])
    stamps = [t for _, _, t, _ in msgs]
    assert stamps == sorted(stamps) and stamps[0] == 0
    counts: dict[str, int] = {}
    for topic, _, _, _ in msgs:
        counts[topic] = counts.get(topic, 0) + 1
    steps = max(len(t) for t in trails)
    assert counts["/robot_0/pose"] == len(trails[0]) and counts["/robot_1/pose"] == len(trails[1])
    last = steps - 1
    assert counts["/tf"] == steps and counts["/map"] == len(range(0, last, 10)) + 1  # rebuilt every 10, then fused
    assert counts["/exploration/coverage"] == counts["/exploration/distance"] == len(curve)
    assert counts["/robot_0/path"] == len(range(0, len(trails[0]), 5)) + ((len(trails[0]) - 1) % 5 != 0)
    maps = [m for topic, _, _, m in msgs if topic == "/map"]
    grid = maps[-1]
    known = [np.asarray(m.data) != -1 for m in maps]
    assert all((a <= b).all() for a, b in zip(known, known[1:], strict=False))  # the known map only grows
    assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in maps] == \
           [round(k * 0.1 * 1e9) for k in [*range(0, last, 10), last]]
    fronts = [m for topic, _, _, m in msgs if topic == "/exploration/frontiers"]
    assert len(fronts) == len(maps) and fronts[-1].markers[0].action == 3  # DELETEALL, then one per cluster
    from agents.frontiers import detect_frontiers

    clusters = detect_frontiers(fused)
    drawn = fronts[-1].markers[1:]
    assert len(drawn) == len(clusters) and all(m.ns == "frontiers" and m.type == 8 for m in drawn)  # POINTS
    mask = clusters.mask
    for m in drawn:
        assert m.points and all(mask[cell_of(SimpleNamespace(position=q), fused.shape, 0.1, (-12.5, -12.5))]
                                for q in m.points)
    rebuilt = rosbag.rebuild_maps(json.loads((run["out"] / "metrics.json").read_text()), trails)
    for k in range(steps):
        again = rebuilt(k)
    np.testing.assert_array_equal(again, fused)  # re-sensing along the trajectories gives the run's fused map
    assert grid.header.frame_id == "map" and grid.info.resolution == pytest.approx(0.1)
    assert (grid.info.height, grid.info.width) == fused.shape
    assert (grid.info.origin.position.x, grid.info.origin.position.y) == (-12.5, -12.5)
    np.testing.assert_array_equal(grid.data, ros_values(fused))
    for u, trail in enumerate(trails):
        poses = [m for topic, _, _, m in msgs if topic == f"/robot_{u}/pose"]
        assert [cell_of(p.pose, fused.shape, 0.1, (-12.5, -12.5)) for p in poses] == trail
        assert [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in poses] == \
               [round(k * 0.1 * 1e9) for k in range(len(trail))]
        path = [m for topic, _, _, m in msgs if topic == f"/robot_{u}/path"][-1]
        assert [cell_of(p.pose, fused.shape, 0.1, (-12.5, -12.5)) for p in path.poses] == trail
    tf = [m for topic, _, _, m in msgs if topic == "/tf"][-1]
    assert {t.child_frame_id for t in tf.transforms} <= {"robot_0/base_link", "robot_1/base_link"}
    assert all(t.header.frame_id == "map" for t in tf.transforms)
    coverage = [m.data for topic, _, _, m in msgs if topic == "/exploration/coverage"]
    assert coverage == pytest.approx([float(row.split(",")[2]) for row in curve], abs=1e-6)


def test_export_reads_back_with_the_mcap_reader(run: dict[str, Path]) -> None:
    fused = np.load(run["out"] / "fused_map.npy")
    trails = report.read_trajectories(run["out"] / "trajectories.csv")
    (mcap_file,) = run["bag"].glob("*.mcap")
    with mcap_file.open("rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        per_topic = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        seen: dict[str, list] = {}
        last = -1
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert message.log_time >= last  # written in step order, not only sorted on reading
            last = message.log_time
            ours = JAZZY.deserialize_cdr(message.data, schema.name)
            seen.setdefault(channel.topic, []).append(ours)
            if channel.topic == "/map":  # mcap_ros2 decodes from the schema stored in the file: the same grid
                assert list(decoded.data) == list(ours.data) and decoded.info.width == ours.info.width
    assert per_topic == {t: len(v) for t, v in seen.items()}
    meta = yaml.safe_load((run["bag"] / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]} == per_topic
    np.testing.assert_array_equal(seen["/map"][-1].data, ros_values(fused))
    for u, trail in enumerate(trails):
        got = [cell_of(m.pose, fused.shape, 0.1, (-12.5, -12.5)) for m in seen[f"/robot_{u}/pose"]]
        assert got == trail


def test_metadata_carries_jazzy_type_hashes(run: dict[str, Path]) -> None:
    meta = yaml.safe_load((run["bag"] / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in meta["topics_with_message_count"]}
    assert {"/map", "/tf", "/robot_0/pose", "/robot_1/path", "/exploration/coverage"} <= set(topics)
    for t in topics.values():
        assert t["type_description_hash"] == JAZZY.hash_rihs01(t["type"])
        assert t["type_description_hash"].startswith("RIHS01_")
    assert topics["/map"]["type_description_hash"] == \
        "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7"
    assert topics["/map"]["offered_qos_profiles"][0]["durability"] == "transient_local"


def test_live_recording_matches_the_run(run: dict[str, Path]) -> None:
    metrics = json.loads((run["out"] / "metrics.json").read_text())
    fused = np.load(run["out"] / "fused_map.npy")
    trails = report.read_trajectories(run["out"] / "trajectories.csv")
    msgs = rosbags_messages(run["live"])
    stamps = [t for _, _, t, _ in msgs]
    assert stamps == sorted(stamps)
    maps = [(t, m) for topic, _, t, m in msgs if topic == "/map"]
    steps = metrics["steps"]
    assert [t for t, _ in maps] == [round(k * 0.1 * 1e9) for k in sorted({*range(0, steps + 1, 7), steps})]
    np.testing.assert_array_equal(maps[-1][1].data, ros_values(fused))
    assert np.count_nonzero(maps[0][1].data != -1) < np.count_nonzero(maps[-1][1].data != -1)  # the map grows
    for u, trail in enumerate(trails):
        poses = [cell_of(m.pose, fused.shape, 0.1, (-12.5, -12.5)) for topic, _, _, m in msgs
                 if topic == f"/robot_{u}/pose"]
        assert len(poses) == steps + 1  # one pose per step, on the true step clock
        assert [p for k, p in enumerate(poses) if k == 0 or p != poses[k - 1]] == trail
    for u in range(2):
        paths = [(t, m) for topic, _, t, m in msgs if topic == f"/robot_{u}/path"]
        assert [t for t, _ in paths] == [round(k * 0.1 * 1e9) for k in sorted({*range(0, steps + 1, 20), steps})]
        assert [cell_of(p.pose, fused.shape, 0.1, (-12.5, -12.5)) for p in paths[-1][1].poses] == trails[u]
    goals = [m for topic, _, _, m in msgs if topic == "/exploration/goals"]
    assert goals and {mk.id for mk in goals[-1].markers} == {0, 1}
    coverage = [m.data for topic, _, _, m in msgs if topic == "/exploration/coverage"]
    assert coverage[-1] == pytest.approx(metrics["coverage"], abs=1e-6) and coverage == sorted(coverage)


def recorded_goals(run_dir: Path, robots: int) -> dict[int, dict[int, tuple[int, int] | None]]:
    """``goals.csv`` read with the csv module alone: step -> every robot's goal then (step 0: none yet)."""
    with (run_dir / "goals.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert rows and list(rows[0]) == ["step", "robot", "row", "col"]
    now: dict[int, tuple[int, int] | None] = dict.fromkeys(range(robots))
    out = {0: dict(now)}
    for r in rows:
        now[int(r["robot"])] = None if r["row"] == "" else (int(r["row"]), int(r["col"]))
        out[int(r["step"])] = dict(now)
    return out


def goal_markers(msg, shape: tuple[int, int]) -> dict[int, tuple[int, int] | None]:
    """A goals MarkerArray back to robot -> goal cell (``None`` for a DELETE)."""
    out = {}
    for mk in msg.markers:
        assert mk.ns == "goals" and mk.type == 2 and mk.header.frame_id == "map"  # SPHERE
        out[mk.id] = cell_of(mk.pose, shape, 0.1, (-12.5, -12.5)) if mk.action == 0 else None
        assert mk.action in (0, 2)  # ADD or DELETE
    return out


def test_export_draws_the_recorded_goals(run: dict[str, Path]) -> None:
    """``goals.csv`` holds the brains' goals; the exported bag's goal markers (rosbags and mcap) are exactly
    those, and the same messages as the live recording's."""
    fused = np.load(run["out"] / "fused_map.npy")
    trails = report.read_trajectories(run["out"] / "trajectories.csv")
    expected = recorded_goals(run["out"], len(trails))
    assert len(expected) > 2  # goals changed during the run
    assert all(g is None or fused[g] == FREE for goals in expected.values() for g in goals.values())
    got = {t: goal_markers(m, fused.shape) for topic, _, t, m in rosbags_messages(run["bag"])
           if topic == "/exploration/goals"}
    assert got == {round(k * 0.1 * 1e9): g for k, g in expected.items()}
    live = {t: goal_markers(m, fused.shape) for topic, _, t, m in rosbags_messages(run["live"])
            if topic == "/exploration/goals"}
    assert live == got
    (mcap_file,) = run["bag"].glob("*.mcap")
    with mcap_file.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = {m.log_time: goal_markers(d, fused.shape)
                   for _, _, m, d in reader.iter_decoded_messages(topics=["/exploration/goals"])}
    assert decoded == got


def test_a_run_folder_without_goals_exports_without_them(run: dict[str, Path], tmp_path: Path) -> None:
    """Run folders written before goals.csv existed still export, with no goals topic."""
    old = tmp_path / "old"
    shutil.copytree(run["out"], old)
    (old / "goals.csv").unlink()
    done = rosbag.export_run(old, tmp_path / "bag", rebuild=False)
    assert "/exploration/goals" not in done["topics"] and done["topics"]["/robot_0/pose"] > 0
    with Reader(tmp_path / "bag") as reader:
        assert "/exploration/goals" not in {c.topic for c in reader.connections}


def write_grid_bag(path: Path, data: np.ndarray, width: int, height: int, *, topic: str = "/map",
                   storage: StoragePlugin = StoragePlugin.MCAP, origin: tuple[float, float] = (1.5, -2.0),
                   resolution: float = 0.05) -> Path:
    """A bag with one OccupancyGrid, written with rosbags alone (no fleet code)."""
    t = JAZZY.types
    stamp = t["builtin_interfaces/msg/Time"](sec=3, nanosec=0)
    pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=origin[0], y=origin[1], z=0.0),
                                       orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
    grid = t["nav_msgs/msg/OccupancyGrid"](
        header=t["std_msgs/msg/Header"](stamp=stamp, frame_id="map"),
        info=t["nav_msgs/msg/MapMetaData"](map_load_time=stamp, resolution=resolution, width=width, height=height,
                                           origin=pose),
        data=np.asarray(data, dtype=np.int8))
    with Writer(path, version=9, storage_plugin=storage) as w:
        conn = w.add_connection(topic, "nav_msgs/msg/OccupancyGrid", typestore=JAZZY)
        w.write(conn, 3 * 10**9, JAZZY.serialize_cdr(grid, "nav_msgs/msg/OccupancyGrid"))
    return path


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3], ids=["mcap", "sqlite3"])
def test_a_rosbags_grid_loads_as_the_same_map(tmp_path: Path, room_yaml: Path, storage: StoragePlugin) -> None:
    room = load_map(room_yaml)
    bag = write_grid_bag(tmp_path / "room_bag", ros_values(room.cells), room.shape[1], room.shape[0],
                         topic="/world/map", storage=storage)
    truth = open_map(f"bag:{bag}:/world/map")
    np.testing.assert_array_equal(truth.cells, room.cells)
    assert truth.resolution == pytest.approx(0.05) and truth.origin == (1.5, -2.0, 0.0)
    assert truth.name == "room_bag"


def test_ros_values_map_to_states_by_the_documented_thresholds(tmp_path: Path) -> None:
    values = np.array([0, FREE_MAX, 0, -1, FREE_MAX + 1, OCCUPIED_MIN - 1, OCCUPIED_MIN, 100, 50], np.int8)
    truth = open_map(f"bag:{write_grid_bag(tmp_path / 'b', np.tile(values, 3), 9, 3)}")
    want = [FREE, FREE, FREE, UNKNOWN, UNKNOWN, UNKNOWN, OCCUPIED, OCCUPIED, UNKNOWN]
    assert truth.cells.tolist() == [want] * 3


@pytest.mark.slow
def test_explore_on_a_bag_map_equals_the_yaml_run(tmp_path: Path, room_yaml: Path) -> None:
    room = load_map(room_yaml)
    bag = write_grid_bag(tmp_path / "bag", ros_values(room.cells), room.shape[1], room.shape[0],
                         origin=room.origin[:2], resolution=room.resolution)
    runs = []
    for spec in (str(room_yaml), f"bag:{bag}"):
        p = run_fleet("explore", "--map", spec, "--starts", "60,60", "150,150", "--out", str(tmp_path / "r"),
                      "--no-plot", "--json", "--quiet")
        assert p.returncode == 0, p.stderr
        m = json.loads(p.stdout.splitlines()[-1])
        runs.append({k: m[k] for k in ("d90", "d98", "overlap", "steps", "origin")})
    assert runs[0] == runs[1]


def test_broken_bags_give_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    good = write_grid_bag(tmp_path / "good", np.zeros(25, np.int8), 5, 5)
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "metadata.yaml").write_text((good / "metadata.yaml").read_text())
    (corrupt / "good.mcap").write_bytes((good / "good.mcap").read_bytes()[:200])
    no_meta = tmp_path / "no_meta"
    no_meta.mkdir()
    wrong_type = tmp_path / "wrong"
    with Writer(wrong_type, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/map", "std_msgs/msg/Float32", typestore=JAZZY)
        w.write(conn, 1, JAZZY.serialize_cdr(JAZZY.types["std_msgs/msg/Float32"](data=1.0), "std_msgs/msg/Float32"))
    short = write_grid_bag(tmp_path / "short", np.zeros(20, np.int8), 5, 5)
    walls = write_grid_bag(tmp_path / "walls", np.full(25, 100, np.int8), 5, 5)
    cases = [
        (f"bag:{tmp_path / 'missing'}", "no such rosbag2 folder"),
        (f"bag:{corrupt}", "not a readable rosbag2 folder"),
        (f"bag:{no_meta}", "not a readable rosbag2 folder"),
        (f"bag:{good}:/costmap", "no topic /costmap in the bag (its topics: /map)"),
        (f"bag:{wrong_type}", "carries std_msgs/msg/Float32, not nav_msgs/msg/OccupancyGrid"),
        (f"bag:{short}", "20 cell values for a 5x5 grid"),
        (f"bag:{walls}", "no free cell"),
        ("bag:", "say which bag"),
    ]
    for spec, why in cases:
        with pytest.raises(MapError, match=why.replace("(", r"\(").replace(")", r"\)")):
            open_map(spec)
        assert main(["explore", "--map", spec, "--out", str(tmp_path / "r"), "--no-plot", "--quiet"]) == 2
        assert why in capsys.readouterr().err
    p = run_fleet("explore", "--map", f"bag:{corrupt}", "--out", str(tmp_path / "r"), "--no-plot")
    assert p.returncode == 2 and "not a readable rosbag2 folder" in p.stderr and "Traceback" not in p.stderr


def test_export_refuses_what_it_cannot_write(run: dict[str, Path], tmp_path: Path,
                                             capsys: pytest.CaptureFixture) -> None:
    assert main(["export", str(run["out"]), "--rosbag", str(run["bag"])]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["export", str(tmp_path), "--rosbag", str(tmp_path / "b")]) == 2
    assert "not a run's output folder" in capsys.readouterr().err
    assert main(["export", str(run["out"]), "--rosbag", str(tmp_path / "no" / "b")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_yaw_of_the_origin_rotates_poses(tmp_path: Path) -> None:
    """A map rotated by its YAML origin's yaw puts cell centres where map_server would."""
    from fleet.rosbag import RunBag

    bag = RunBag(tmp_path / "b", (10, 20), 0.5, (1.0, 2.0, math.pi / 2))
    x, y = bag.position((9, 0))  # the bottom-left cell: 0.25 m right and up of the origin, turned by 90 degrees
    bag.close()
    assert (x, y) == pytest.approx((1.0 - 0.25, 2.0 + 0.25))


@pytest.mark.slow
@pytest.mark.e2e
def test_fleet_up_records_a_lockstep_run(tmp_path: Path, room_yaml: Path) -> None:
    """``fleet up --rosbag``: the world process records every lock-step step; the bag ends as the run's files do."""
    out, bag = tmp_path / "up", tmp_path / "bag"
    p = run_fleet("up", "--map", str(room_yaml), "--starts", "60,60", "150,150", "--policy", "cost_function",
                  "--out", str(out), "--no-plot", "--quiet", "--json", "--rosbag", str(bag))
    assert p.returncode == 0, p.stderr
    metrics = json.loads(p.stdout.strip().splitlines()[-1])
    assert metrics["clock"] == "lockstep" and metrics["reason"] == "coverage"
    steps = metrics["steps"]
    trails = report.read_trajectories(out / "trajectories.csv")
    fused = np.load(out / "fused_map.npy")
    curve = (out / "coverage.csv").read_text().splitlines()[1:]
    msgs = rosbags_messages(bag)
    stamps = [t for _, _, t, _ in msgs]
    assert stamps == sorted(stamps) and stamps[0] == 0 and stamps[-1] == round(steps * 0.1 * 1e9)
    counts: dict[str, int] = {}
    for topic, _, _, _ in msgs:
        counts[topic] = counts.get(topic, 0) + 1
    assert metrics["rosbag"]["topics"] == counts and metrics["rosbag"]["messages"] == len(msgs)
    assert counts["/tf"] == counts["/robot_0/pose"] == counts["/robot_1/pose"] == steps + 1
    assert counts["/exploration/coverage"] == counts["/exploration/distance"] == len(curve) == steps + 1
    assert counts["/map"] == len(range(0, steps + 1, 10)) + (steps % 10 != 0)
    assert counts["/robot_0/path"] == len(range(0, steps + 1, 100)) + (steps % 100 != 0)
    goals = {t: goal_markers(m, fused.shape) for topic, _, t, m in msgs if topic == "/exploration/goals"}
    assert goals == {round(k * 0.1 * 1e9): g for k, g in recorded_goals(out, 2).items()} and len(goals) > 2
    grid = [m for topic, _, _, m in msgs if topic == "/map"][-1]
    assert (grid.info.height, grid.info.width) == fused.shape
    np.testing.assert_array_equal(grid.data, to_ros(fused))
    res, origin = metrics["resolution"], tuple(metrics["origin"][:2])
    for u, trail in enumerate(trails):
        poses = [m for topic, _, _, m in msgs if topic == f"/robot_{u}/pose"]
        assert cell_of(poses[-1].pose, fused.shape, res, origin) == trail[-1]
        assert cell_of(poses[0].pose, fused.shape, res, origin) == trail[0]
        path = [m for topic, _, _, m in msgs if topic == f"/robot_{u}/path"][-1]
        assert cell_of(path.poses[-1].pose, fused.shape, res, origin) == trail[-1]
    coverage = [m.data for topic, _, _, m in msgs if topic == "/exploration/coverage"]
    assert coverage[-1] == pytest.approx(metrics["coverage"], abs=1e-6)
    again = run_fleet("up", "--map", str(room_yaml), "--out", str(tmp_path / "again"), "--rosbag", str(bag))
    assert again.returncode == 2 and "already exists" in again.stderr  # refused before anything starts
