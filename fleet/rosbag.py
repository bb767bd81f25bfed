"""ROS 2 bags: runs written as rosbag2 folders (MCAP storage), and maps read from bags (``--map bag:PATH[:TOPIC]``).

Bags are written with ``rosbags`` (``rosbags.rosbag2.Writer``, bag format version 9, MCAP storage with zstd chunk
compression) using the ROS 2 **Jazzy** typestore (``Stores.ROS2_JAZZY``): ``metadata.yaml`` carries each topic's
RIHS01 type hash of that distro. Stamps come from the run's step clock: step k is ``k * dt`` seconds after time 0
(``dt`` 0.1 s by default: one cell per step at 1 m/s on 0.1 m cells). Topics:

- ``/map`` (``nav_msgs/msg/OccupancyGrid``, frame ``map``, offered transient-local so players latch it): ROS values
  -1 unknown, 0 free, 100 occupied; row 0 of ``data`` is the bottom of the map (the PGM's last row: the project's
  cells keep the image's top-down order, so rows are flipped), ``info.origin`` the map's YAML origin (0 when the
  map had no YAML), ``info.resolution`` its resolution (1.0 when the run does not say).
- ``/robot_<i>/pose`` (``geometry_msgs/msg/PoseStamped``): the centre of the robot's cell, heading along its
  last move; ``/robot_<i>/path`` (``nav_msgs/msg/Path``): every pose so far, each with its own stamp.
- ``/tf`` (``tf2_msgs/msg/TFMessage``): ``map`` -> ``robot_<i>/base_link`` for every robot with a pose that step.
- ``/exploration/coverage`` (``std_msgs/msg/Float32``): known explorable cells / explorable cells, 0..1;
  ``/exploration/distance`` (``std_msgs/msg/Float32``): the summed travel distance D in cells.
- ``/exploration/goals`` (``visualization_msgs/msg/MarkerArray``): one sphere per robot at its claimed goal
  (marker id = robot id, deleted while it has none), at step 0 and whenever a goal changes.

:func:`export_run` turns a finished run folder into a bag. A run folder holds the final fused map only, so that
bag's ``/map`` is rebuilt by re-sensing along the trajectories (when the run's map can be opened here) and ends with
the fused map at the last step; poses come from ``trajectories.csv`` (pose k of a robot is its k-th cell, stamped
at step k: the world step in lock-step runs where every robot moves every step; a robot that waited, or joined
late, is stamped by its own cell count), coverage and distance from ``coverage.csv``, goals from ``goals.csv`` (world
steps; a run folder without one, from before it was written, exports without ``/exploration/goals``).
:class:`ExploreRecorder` records a ``fleet explore`` run live instead: the fused map every N steps (10), paths every
M (100), every robot's pose and coverage every step, goals when they change, all on the true step clock;
it is a :class:`WorldRecorder`, which the fleet's world process (``fleet up --rosbag``) uses the same way.
"""

from __future__ import annotations

import abc
import csv
import functools
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fleet.options import DT
from world.grid import FREE, OCCUPIED, UNKNOWN, Cell
from world.maps import MAX_SIDE, GroundTruth, MapError, check_connected, load_map

if TYPE_CHECKING:
    from rosbags.rosbag2 import Writer
    from rosbags.typesys.store import Typestore

    from agents.explore import Explorer
    from world.sim import World

DISTRO = "ros2_jazzy"  # rosbags.typesys.Stores.ROS2_JAZZY: the types and RIHS01 hashes the bags carry
BAG_PREFIX = "bag:"
MAP_TOPIC = "/map"
GRID = "nav_msgs/msg/OccupancyGrid"
FRAME = "map"
FREE_MAX = 19  # ROS cell values 0..19 are free (probability < map_server's free_thresh 0.196)
OCCUPIED_MIN = 65  # 65..100 are occupied (>= occupied_thresh 0.65); -1 and 20..64 are unknown (state 2)
FRONTIER_TOPIC = "/exploration/frontiers"
GOAL_TOPIC = "/exploration/goals"
MARKERS = "visualization_msgs/msg/MarkerArray"
POSE = "geometry_msgs/msg/PoseStamped"
FRONTIER_POINTS = 4000  # cells drawn per frontier message at most (a 1000 x 1000 map can have tens of thousands)
PATHS_PER_RUN = 50  # export's default: about this many path messages per robot over a run


class BagError(ValueError):
    """A bag cannot be written or a run folder cannot be exported; the message says why (the CLI exits 2)."""


@functools.cache
def typestore() -> Typestore:
    """The Jazzy typestore (built once: it is every message class and hash)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores(DISTRO))


def to_ros(cells: np.ndarray) -> np.ndarray:
    """Cell states (rows top-down) -> OccupancyGrid ``data`` (int8, -1/0/100, row 0 at the bottom)."""
    ros = np.full(cells.shape, -1, dtype=np.int8)
    ros[cells == FREE] = 0
    ros[cells == OCCUPIED] = 100
    return np.ascontiguousarray(ros[::-1]).reshape(-1)


def from_ros(data: np.ndarray, height: int, width: int) -> np.ndarray:
    """OccupancyGrid ``data`` -> cell states (rows top-down), with :data:`FREE_MAX` / :data:`OCCUPIED_MIN`."""
    values = np.asarray(data, dtype=np.int16).reshape(height, width)[::-1]
    cells = np.full(values.shape, UNKNOWN, dtype=np.uint8)
    cells[(values >= 0) & (values <= FREE_MAX)] = FREE
    cells[values >= OCCUPIED_MIN] = OCCUPIED
    return cells


def _stamp(ns: int) -> Any:
    return typestore().types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _quaternion(yaw: float) -> Any:
    return typestore().types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _yaw(q: Any) -> float:
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


class RosMessages(abc.ABC):
    """The run's ROS 2 messages built from cells and steps; :meth:`emit` says where each goes (a bag, a live link)."""

    def __init__(self, shape: tuple[int, int], resolution: float, origin: Sequence[float], dt: float = DT) -> None:
        self.shape, self.resolution, self.dt = shape, float(resolution), float(dt)
        self.origin = (float(origin[0]), float(origin[1]), float(origin[2]))
        self.ts = typestore()
        self.trails: dict[int, list[Any]] = {}  # robot -> its PoseStamped messages (the path so far)
        self.last: dict[int, tuple[Cell, float]] = {}  # robot -> last cell and heading

    @abc.abstractmethod
    def emit(self, topic: str, msgtype: str, step: int, message: Any, latched: bool = False) -> None:
        """Deliver one built message (``latched``: transient-local, the map)."""

    def wanted(self, topic: str, msgtype: str) -> bool:
        """Whether a message on ``topic`` would go anywhere now (a bag takes all; live links may have no
        subscriber): builders skip the work of unwanted ones, keeping only the state later messages need."""
        return True

    def ns(self, step: int) -> int:
        """The stamp of ``step`` in nanoseconds: ``step * dt`` seconds."""
        return round(step * self.dt * 1e9)

    def _header(self, step: int) -> Any:
        return self.ts.types["std_msgs/msg/Header"](stamp=_stamp(self.ns(step)), frame_id=FRAME)

    def position(self, cell: Cell) -> tuple[float, float]:
        """The centre of ``cell`` (row, col; row 0 at the top) in the ``map`` frame, metres."""
        lx = (cell[1] + 0.5) * self.resolution
        ly = (self.shape[0] - cell[0] - 0.5) * self.resolution
        x0, y0, yaw = self.origin
        return x0 + lx * math.cos(yaw) - ly * math.sin(yaw), y0 + lx * math.sin(yaw) + ly * math.cos(yaw)

    def map(self, step: int, cells: np.ndarray) -> None:
        """``/map``: ``cells`` (project states) as an OccupancyGrid, then its frontiers (each if wanted)."""
        if self.wanted(MAP_TOPIC, GRID):
            t = self.ts.types
            x0, y0, yaw = self.origin
            info = t["nav_msgs/msg/MapMetaData"](
                map_load_time=_stamp(self.ns(step)), resolution=self.resolution, width=cells.shape[1],
                height=cells.shape[0], origin=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=x0, y=y0, z=0.0), orientation=_quaternion(yaw)))
            self.emit(MAP_TOPIC, GRID, step, t[GRID](header=self._header(step), info=info, data=to_ros(cells)),
                      latched=True)
        if self.wanted(FRONTIER_TOPIC, MARKERS):
            self.frontiers(step, cells)

    def frontiers(self, step: int, cells: np.ndarray) -> None:
        """``/exploration/frontiers``: the map's frontier clusters (``agents.frontiers``), one POINTS marker each
        (at most :data:`FRONTIER_POINTS` cells in all, evenly thinned), after a DELETEALL of the previous ones."""
        from agents.frontiers import detect_frontiers

        t = self.ts.types
        marker = t["visualization_msgs/msg/Marker"]
        fr = detect_frontiers(cells)
        keep = np.arange(len(fr.cells))[:: max(1, -(-len(fr.cells) // FRONTIER_POINTS))]
        markers = [self._marker(step, "frontiers", 0, marker.DELETEALL, marker.POINTS, [], (0.0, 0.0, 0.0))]
        w = self.shape[1]
        for c in range(len(fr)):
            mine = keep[fr.cluster[keep] == c]
            points = [t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0) for x, y in (
                self.position((int(i // w), int(i % w))) for i in fr.cells[mine])]
            markers.append(self._marker(step, "frontiers", c + 1, marker.ADD, marker.POINTS, points,
                                        (1.0, 0.55, 0.0)))
        self.emit(FRONTIER_TOPIC, MARKERS, step, t[MARKERS](markers=markers))

    def track(self, step: int, u: int, cell: Cell) -> tuple[Any, Any]:
        """Robot ``u`` is on ``cell`` at ``step``: its heading and path follow; (PoseStamped, its transform)."""
        t = self.ts.types
        prev = self.last.get(u)
        heading = self.origin[2] if prev is None else prev[1]
        if prev is not None and prev[0] != cell:
            heading = self.origin[2] + math.atan2(prev[0][0] - cell[0], cell[1] - prev[0][1])
        x, y = self.position(cell)
        q = _quaternion(heading)
        pose = t["geometry_msgs/msg/PoseStamped"](header=self._header(step), pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=q))
        if prev is None or prev[0] != cell:
            self.trails.setdefault(u, []).append(pose)
        self.last[u] = (cell, heading)
        return pose, t["geometry_msgs/msg/TransformStamped"](
            header=self._header(step), child_frame_id=f"robot_{u}/base_link", transform=t[
                "geometry_msgs/msg/Transform"](translation=t["geometry_msgs/msg/Vector3"](x=x, y=y, z=0.0), rotation=q))

    def pose(self, step: int, u: int, cell: Cell) -> Any:
        """``/robot_<u>/pose`` at ``step``; a new cell also extends the robot's path. Returns the transform."""
        pose, transform = self.track(step, u, cell)
        if self.wanted(topic := f"/robot_{u}/pose", POSE):
            self.emit(topic, POSE, step, pose)
        return transform

    def poses(self, step: int, cells: dict[int, Cell]) -> None:
        """Every robot's pose at ``step``, and one ``/tf`` message with all their transforms."""
        transforms = [self.pose(step, u, cell) for u, cell in cells.items()]
        if transforms and self.wanted("/tf", "tf2_msgs/msg/TFMessage"):
            tf = self.ts.types["tf2_msgs/msg/TFMessage"](transforms=transforms)
            self.emit("/tf", "tf2_msgs/msg/TFMessage", step, tf)

    def path(self, step: int, u: int) -> None:
        """``/robot_<u>/path``: every cell robot ``u`` has been on so far."""
        if not self.wanted(f"/robot_{u}/path", "nav_msgs/msg/Path"):
            return
        msg = self.ts.types["nav_msgs/msg/Path"](header=self._header(step), poses=list(self.trails.get(u, [])))
        self.emit(f"/robot_{u}/path", "nav_msgs/msg/Path", step, msg)

    def progress(self, step: int, coverage: float, distance: float) -> None:
        """``/exploration/coverage`` (fraction) and ``/exploration/distance`` (cells)."""
        f32 = self.ts.types["std_msgs/msg/Float32"]
        for topic, value in (("/exploration/coverage", coverage), ("/exploration/distance", distance)):
            if self.wanted(topic, "std_msgs/msg/Float32"):
                self.emit(topic, "std_msgs/msg/Float32", step, f32(data=float(value)))

    def goals(self, step: int, goals: dict[int, Cell | None]) -> None:
        """``/exploration/goals``: a sphere per robot at its goal (DELETE for a robot without one)."""
        if not self.wanted(GOAL_TOPIC, MARKERS):
            return
        t = self.ts.types
        marker = t["visualization_msgs/msg/Marker"]
        markers = []
        for u, goal in goals.items():
            x, y = self.position(goal) if goal is not None else (0.0, 0.0)
            m = self._marker(step, "goals", u, marker.ADD if goal is not None else marker.DELETE, marker.SPHERE, [],
                             _colour(u), scale=5.0)
            m.pose.position.x, m.pose.position.y = x, y
            markers.append(m)
        self.emit(GOAL_TOPIC, MARKERS, step, t[MARKERS](markers=markers))

    def _marker(self, step: int, ns: str, ident: int, action: int, kind: int, points: list,
                rgb: tuple[float, float, float], scale: float = 1.0) -> Any:
        """One visualization_msgs/Marker at the origin of ``map`` (``scale`` in cells)."""
        t = self.ts.types
        marker = t["visualization_msgs/msg/Marker"]
        size = scale * self.resolution
        return marker(
            header=self._header(step), ns=ns, id=ident, type=kind, action=action,
            pose=t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                                             orientation=_quaternion(0.0)),
            scale=t["geometry_msgs/msg/Vector3"](x=size, y=size, z=size),
            color=t["std_msgs/msg/ColorRGBA"](r=rgb[0], g=rgb[1], b=rgb[2], a=0.9),
            lifetime=t["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False, points=points,
            colors=[], texture_resource="", texture=t["sensor_msgs/msg/CompressedImage"](
                header=self._header(step), format="", data=np.zeros(0, np.uint8)),
            uv_coordinates=[], text="", mesh_resource="",
            mesh_file=t["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
            mesh_use_embedded_materials=False)

class RunBag(RosMessages):
    """A rosbag2 folder being written: one call per topic and step, in step order; ``close`` finishes it."""

    def __init__(self, out: Path, shape: tuple[int, int], resolution: float, origin: Sequence[float],
                 dt: float = DT) -> None:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        if out.exists():
            raise BagError(f"{out}: already exists (a bag is written as a new folder)")
        if not out.parent.is_dir():
            raise BagError(f"{out}: its folder {out.parent} does not exist")
        super().__init__(shape, resolution, origin, dt)
        self.out = out
        self.writer: Writer = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self.writer.open()
        self.connections: dict[str, Any] = {}
        self.counts: dict[str, int] = {}

    def emit(self, topic: str, msgtype: str, step: int, message: Any, latched: bool = False) -> None:
        """Write the message into the bag at the step's stamp (its connection added on first use)."""
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(
                topic, msgtype, typestore=self.ts, offered_qos_profiles=[_qos(latched)])
            self.counts[topic] = 0
        self.writer.write(self.connections[topic], self.ns(step), self.ts.serialize_cdr(message, msgtype))
        self.counts[topic] += 1

    def close(self) -> dict:
        """Finish the bag (metadata.yaml); returns the folder and each topic's message count."""
        self.writer.close()
        return {"bag": str(self.out), "topics": dict(self.counts), "messages": sum(self.counts.values())}

    def abort(self) -> None:
        """Close a bag that failed half-way (what was written stays readable)."""
        self.writer.close()


def _qos(latched: bool) -> Any:
    """A reliable keep-last QoS profile; transient-local (latched) for the map."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    never = QosTime(9223372036, 854775807)  # RMW_DURATION_INFINITE as Jazzy writes it
    return Qos(QosHistory.KEEP_LAST, 1 if latched else 10, QosReliability.RELIABLE,
               QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE, never, never,
               QosLiveliness.AUTOMATIC, never, False)


def _colour(u: int) -> tuple[float, float, float]:
    from fleet.report import colour

    h = colour(u)
    return tuple(int(h[i: i + 2], 16) / 255 for i in (1, 3, 5))  # type: ignore[return-value]


def _read_curve(path: Path) -> dict[int, tuple[float, float]]:
    """``coverage.csv`` as step -> (distance, coverage)."""
    with path.open() as f:
        return {int(r["step"]): (float(r["distance"]), float(r["coverage"])) for r in csv.DictReader(f)}


def run_origin(metrics: dict) -> tuple[float, float, float]:
    """The run's map origin: recorded in metrics.json, else from its map's YAML if still there, else 0."""
    if "origin" in metrics:
        return tuple(float(v) for v in metrics["origin"])  # type: ignore[return-value]
    try:
        return open_map(str(metrics["map"])).origin
    except (MapError, KeyError):
        return 0.0, 0.0, 0.0


def rebuild_maps(metrics: dict, trails: list[list[Cell]], steps: int | None = None
                 ) -> Callable[[int], np.ndarray] | None:
    """A function that, called with steps 0, 1, 2, ... in order, returns the known map after that step, re-sensed
    along the trajectories with the run's sensor on its map (:func:`world.sensor.resense`, as ``fleet replay``
    does); ``None`` when the run's map cannot be opened here."""
    from world.sensor import DEFAULT_RANGE, resense

    try:
        truth = open_map(metrics["map"])
    except (MapError, KeyError, OSError):
        return None
    maps = resense(truth.cells, trails, int(metrics.get("sensor_range", DEFAULT_RANGE)), steps)
    return lambda step: next(maps)


def export_run(run_dir: Path, out: Path, *, dt: float = DT, every: int = 0, map_every: int = 0,
               rebuild: bool = True) -> dict:
    """Write the run folder ``run_dir`` as the bag ``out`` (see the module docstring); paths every ``every`` steps
    (0: about :data:`PATHS_PER_RUN` per robot); with ``rebuild``, ``/map`` every ``map_every`` steps (0: about
    :data:`PATHS_PER_RUN` over the run), rebuilt by re-sensing along the trajectories (a map that cannot be
    opened here: none); and the run's fused map at its last step. Returns the bag's topics and message counts."""
    from fleet.report import read_goals, read_trajectories

    try:
        metrics = json.loads((run_dir / "metrics.json").read_text())
        trails = read_trajectories(run_dir / "trajectories.csv")
        curve = _read_curve(run_dir / "coverage.csv")
        fused = np.load(run_dir / "fused_map.npy", allow_pickle=False)
        goal_file = run_dir / "goals.csv"
        changes = read_goals(goal_file) if goal_file.exists() else None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BagError(f"{run_dir}: not a run's output folder (metrics.json, trajectories.csv, coverage.csv, "
                       f"fused_map.npy, goals.csv): {exc}") from None
    if fused.ndim != 2 or not trails:
        raise BagError(f"{run_dir}: fused_map.npy is not a 2-D map, or trajectories.csv is empty")
    last = max(max(len(t) for t in trails) - 1, max(curve, default=0))
    goals_at = _goal_steps(changes, len(trails), last) if changes is not None else {}
    every = every or max(1, math.ceil(last / PATHS_PER_RUN))
    map_every = map_every or max(1, math.ceil(last / PATHS_PER_RUN))
    rebuilt = rebuild_maps(metrics, trails, last + 1) if rebuild else None
    first = rebuilt(0) if rebuilt is not None else None
    if first is not None and first.shape != fused.shape:
        rebuilt = None  # not the map this run explored
    bag = RunBag(out, fused.shape, float(metrics.get("resolution", 1.0)), run_origin(metrics), dt)
    try:
        for k in range(last + 1):
            if rebuilt is not None:
                known = first if k == 0 else rebuilt(k)
                if k % map_every == 0 and k < last:
                    bag.map(k, known)
            bag.poses(k, {u: t[k] for u, t in enumerate(trails) if k < len(t)})
            for u, t in enumerate(trails):
                if k < len(t) and (k % every == 0 or k == len(t) - 1):
                    bag.path(k, u)
            if k in curve:
                bag.progress(k, curve[k][1], curve[k][0])
            if k in goals_at:
                bag.goals(k, goals_at[k])
        bag.map(last, fused)
    except BaseException:
        bag.abort()
        raise
    return {**bag.close(), "steps": last, "dt": dt, "path_every": every}


def _goal_steps(changes: list[tuple[int, int, Cell | None]], robots: int, last: int
                ) -> dict[int, dict[int, Cell | None]]:
    """``goals.csv``'s changes as step -> every robot's goal then, at step 0 (none yet, as a live recording starts)
    and at each step where one changed (a change past ``last`` counts at ``last``)."""
    goals: dict[int, Cell | None] = dict.fromkeys(range(robots))
    out = {0: dict(goals)}
    for step, u, goal in sorted(changes, key=lambda c: c[0]):
        goals[u] = goal
        out[min(step, last)] = dict(goals)
    return out


class WorldRecorder:
    """Records a :class:`world.sim.World` into a bag as it runs: call :meth:`record` after every step.

    ``goals`` says each robot's claimed goal now (robot index -> cell or ``None``); topics use the world's robot
    indexes (``/robot_<index>/...``, the rows of ``trajectories.csv``), as :func:`export_run` does."""

    def __init__(self, out: Path, world: World, goals: Callable[[], dict[int, Cell | None]] | None = None, *,
                 dt: float = DT, every: int = 10, path_every: int = 100) -> None:
        self.world, self.every, self.path_every = world, every, path_every
        self.goals_of = goals
        self.bag = RunBag(out, world.shape, world.truth.resolution, world.truth.origin, dt)
        self.goals: dict[int, Cell | None] = {}
        self.step = -1  # the step last recorded
        self.last_poses: dict[int, Cell] = {}
        self.last_map: np.ndarray | None = None
        self.record()

    def _poses(self) -> dict[int, Cell]:
        w = self.world
        return {u: w.poses[u] for u in range(w.n) if w.alive[u]}

    def record(self) -> None:
        """The world as it is now, stamped at its step: poses, tf, coverage, goals that changed; the map every
        ``every`` steps, paths every ``path_every`` (a path holds every pose so far: frequent ones grow the bag
        quadratically)."""
        w = self.world
        k = w.steps
        self.step, self.last_poses = k, self._poses()
        self.bag.poses(k, self.last_poses)
        self.bag.progress(k, w.coverage, w.metrics.total_distance)
        if self.goals_of is not None:
            goals = self.goals_of()
            if goals != self.goals:
                self.bag.goals(k, goals)
                self.goals = goals
        if k % self.every == 0:
            self._map(k)
        if k % self.path_every == 0:
            self._paths(k)

    def _map(self, k: int) -> None:
        self.bag.map(k, self.world.fused)
        self.last_map = self.world.fused.copy()

    def _paths(self, k: int) -> None:
        for u in range(self.world.n):
            self.bag.path(k, u)

    def close(self) -> dict:
        """The world as it ends (again at the last step if robots moved or maps fused after it was recorded, as a
        free-running world's last moves do), the final map and paths unless just written; then finish the bag."""
        w = self.world
        if w.steps != self.step or self._poses() != self.last_poses:
            self.record()
        if self.last_map is None or not np.array_equal(self.last_map, w.fused):
            self._map(w.steps)
        if w.steps % self.path_every:
            self._paths(w.steps)
        return self.bag.close()


class ExploreRecorder(WorldRecorder):
    """Records a ``fleet explore`` run into a bag as it runs (goals from its brains): call :meth:`record` after
    every step."""

    def __init__(self, out: Path, explorer: Explorer, *, dt: float = DT, every: int = 10,
                 path_every: int = 100) -> None:
        self.explorer = explorer
        super().__init__(out, explorer.world, lambda: {u: b.goal for u, b in enumerate(explorer.brains)}, dt=dt,
                         every=every, path_every=path_every)


def next_bag(out: Path) -> Path:
    """``out`` if it does not exist yet, else the first free ``out.1``, ``out.2``, ... (a restarted world's bag)."""
    k = 0
    path = out
    while path.exists():
        k += 1
        path = out.with_name(f"{out.name}.{k}")
    return path


def parse_bag_spec(spec: str) -> tuple[Path, str]:
    """``bag:PATH[:TOPIC]`` -> (PATH, TOPIC); the topic defaults to ``/map``, a leading ``/`` is added."""
    rest = spec[len(BAG_PREFIX):]
    if not rest:
        raise MapError(f"map {spec!r}: say which bag: bag:PATH or bag:PATH:TOPIC")
    if ":" not in rest or Path(rest).exists():
        return Path(rest), MAP_TOPIC
    path, topic = rest.rsplit(":", 1)
    return Path(path), topic if topic.startswith("/") else "/" + topic


def load_bag_map(spec: str, *, keep_largest: bool = False) -> GroundTruth:
    """The last ``nav_msgs/msg/OccupancyGrid`` on the topic of a rosbag2 folder (MCAP or sqlite3), as a map."""
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError

    path, topic = parse_bag_spec(spec)
    if not path.is_dir():
        raise MapError(f"{path}: no such rosbag2 folder" + (" (a bag is a folder with metadata.yaml)"
                                                           if path.exists() else ""))
    try:
        with Reader(path) as reader:
            on_topic = [c for c in reader.connections if c.topic == topic]
            grids = [c for c in on_topic if c.msgtype == GRID]
            if not grids:
                if on_topic:
                    raise MapError(f"{path}: topic {topic} carries {on_topic[0].msgtype}, not {GRID}")
                topics = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
                raise MapError(f"{path}: no topic {topic} in the bag (its topics: {topics})")
            latest: tuple[int, bytes] | None = None
            for _, stamp, raw in reader.messages(connections=grids):
                if latest is None or stamp >= latest[0]:
                    latest = (stamp, raw)
            if latest is None:
                raise MapError(f"{path}: topic {topic} has no messages")
            grid = typestore().deserialize_cdr(latest[1], GRID)
    except MapError:
        raise
    except (ReaderError, OSError, ValueError, KeyError, IndexError, AssertionError, EOFError) as exc:
        raise MapError(f"{path}: not a readable rosbag2 folder ({type(exc).__name__}: {exc})") from None
    return _grid_to_truth(grid, path, topic, keep_largest)


def _grid_to_truth(grid: Any, path: Path, topic: str, keep_largest: bool) -> GroundTruth:
    """Validate an OccupancyGrid and turn it into a :class:`GroundTruth` (the checks of ``world.maps``)."""
    info = grid.info
    h, w = int(info.height), int(info.width)
    where = f"{path} {topic}"
    if min(h, w) < 3 or max(h, w) > MAX_SIDE:
        raise MapError(f"{where}: a {h}x{w} grid; need 3 to {MAX_SIDE} cells a side")
    if grid.data.size != h * w:
        raise MapError(f"{where}: {grid.data.size} cell values for a {h}x{w} grid")
    if grid.data.size and (grid.data.min() < -1 or grid.data.max() > 100):
        raise MapError(f"{where}: cell values must lie in -1..100, got {grid.data.min()}..{grid.data.max()}")
    resolution = float(info.resolution)
    if not (math.isfinite(resolution) and resolution > 0):
        raise MapError(f"{where}: resolution must be a positive number, got {resolution}")
    cells = from_ros(grid.data, h, w)
    if not np.any(cells == FREE):
        raise MapError(f"{where}: the map has no free cell (free: values 0..{FREE_MAX})")
    cells = check_connected(cells, keep_largest=keep_largest, source=where)
    pos = info.origin.position
    return GroundTruth(cells, resolution, path.name, (float(pos.x), float(pos.y), _yaw(info.origin.orientation)))


def open_map(spec: str | Path, *, keep_largest: bool = False) -> GroundTruth:
    """What ``--map`` takes: ``world.maps.load_map``'s files and bundled names, plus ``bag:PATH[:TOPIC]``."""
    if str(spec).startswith(BAG_PREFIX):
        return load_bag_map(str(spec), keep_largest=keep_largest)
    return load_map(spec, keep_largest=keep_largest)
