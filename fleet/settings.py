"""The settings of the fleet's processes, each option written once: its default, help text and value type.

A world process (:mod:`fleet.world_node`) and a robot process (:mod:`fleet.robot_node`) build these from
their command lines (:func:`fleet.options.settings_from`); ``fleet up``, ``fleet join`` and the launcher
build them from theirs and write the child's command line back from them
(:func:`fleet.options.settings_argv`); ``fleet explore`` and ``fleet up`` declare the same run and policy
options from the same fields. Only what crosses a process boundary is here; the training settings that a
trainer and its arenas share are :class:`fleet.arena.TrainingSettings`, a link relay's
:class:`fleet.link.LinkSettings`.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from agents.policies import DEFAULT_POLICY, POLICIES
from fleet.options import (
    DEFAULT_MAP,
    DT,
    FOXGLOVE_PORT,
    TOKEN_ENV,
    add_endpoints_argument,
    add_options,
    add_zenoh_arguments,
    like,
    nonnegative_float,
    nonnegative_int,
    opt,
    parse_cell,
    positive_float,
    positive_int,
    probability,
)
from fleet.options import port as tcp_port  # a field below is called port
from world.grid import Cell
from world.sensor import DEFAULT_RANGE

if TYPE_CHECKING:
    from world.sim import WorldConfig

ROSBAG_HELP = "also record {} live as a ROS 2 bag folder (MCAP; see fleet/rosbag.py for the topics)"

# The options of every command that runs an exploration (fleet explore, fleet up, fleet world), in help order.
RUN_OPTIONS = ("map", "robots", "starts", "seed", "out", "sensor_range", "fusion_period", "comm_range", "drop_rate",
               "target_coverage", "max_steps", "keep_largest", "plot")
ROSBAG_OPTIONS = ("rosbag", "rosbag_every", "rosbag_path_every", "rosbag_dt")
# How a robot decides (fleet explore, fleet up, fleet join, fleet robot).
POLICY_OPTIONS = ("policy", "min_frontier", "redecide_distance", "weights")


@dataclass
class WorldSettings:
    """Everything the world process needs to know about a run (``fleet world``'s options, and a few without)."""

    run: str = field(default="", metadata=opt("run name (the key-expression prefix fleet/<run>/)", required=True))
    map: str = field(default=DEFAULT_MAP, metadata=opt(
        "a map file (.yaml map_server, .pgm, .png) or a bundled map name (see 'fleet maps')"))
    robots: int = field(default=2, metadata=opt("number of robots", type=positive_int))
    out: Path | None = field(default=None, metadata=opt("output folder (default runs/<run>)"))
    starts: list[Cell] | None = field(default=None, metadata=opt(
        "start cells (row,col), one per robot; default: drawn from the free cells by the seed", type=parse_cell,
        metavar="R,C"))
    seed: int = field(default=0, metadata=opt("seed for the start cells", type=nonnegative_int))
    clock: str = field(default="lockstep", metadata=opt(
        "lockstep: deterministic, same result as 'fleet explore'; realtime: robots run free",
        choices=["lockstep", "realtime"]))
    sensor_range: int = field(default=DEFAULT_RANGE, metadata=opt("sensor range in cells", type=positive_int))
    fusion_period: int = field(default=1, metadata=opt("steps between map fusions (0: never)", type=nonnegative_int))
    comm_range: float = field(default=0.0, metadata=opt(
        "degraded links: robots farther apart (cells) exchange no maps (0: unlimited)", type=nonnegative_float))
    drop_rate: float = field(default=0.0, metadata=opt(
        "degraded links: probability that a robot's link fails for one fusion round", type=probability))
    target_coverage: float = field(default=0.98, metadata=opt("coverage that ends the run", type=positive_float))
    max_steps: int = field(default=0, metadata=opt("step limit (0: derived from the map size)", type=nonnegative_int))
    tick_s: float = field(default=0.02, metadata=opt("realtime: seconds per world step", flag="--tick",
                                                     type=positive_float))
    startup_timeout_s: float = field(default=120.0, metadata=opt(
        "seconds to wait for the robots", flag="--startup-timeout", type=positive_float))
    action_timeout_s: float = 30.0
    keep_largest: bool = field(default=False, metadata=opt(
        "if free space is not connected, keep its largest component"))
    plot: bool = field(default=True, metadata=opt("skip map.png and coverage.png", flag="--no-plot", negate=True))
    policy: str = field(default="", metadata=opt("policy name for the results (informational)", flag="--policy-name"))
    state_every: int = field(default=25, metadata=opt(
        "steps between saves of the world's state to OUT/world_state.npz (0: never)", type=nonnegative_int))
    state_interval_s: float = field(default=0.5, metadata=opt(
        "and at least this many seconds between two saves (the first comes after --state-every steps)",
        flag="--state-interval", type=nonnegative_float))
    resume: Path | None = field(default=None, metadata=opt(
        "continue a run from a saved world state (after the world process died)"))
    rejoin_grace_s: float = 10.0  # after a restart: how long robots have to show they are still alive
    rosbag: Path | None = field(default=None, metadata=opt(
        ROSBAG_HELP.format("what the world completes each step (a resumed world: BAG.1, BAG.2, ...)"),
        metavar="BAG"))  # fleet.rosbag.WorldRecorder
    rosbag_every: int = field(default=10, metadata=opt(
        "with --rosbag: steps between /map messages (poses, tf, coverage every step)", type=positive_int,
        metavar="N"))
    rosbag_path_every: int = field(default=100, metadata=opt(
        "with --rosbag: steps between path messages (each holds the whole path so far)", type=positive_int,
        metavar="N"))
    rosbag_dt: float = field(default=DT, metadata=opt(
        "with --rosbag: seconds per step (step k is stamped k * dt)", type=positive_float, metavar="SECONDS"))

    def __post_init__(self) -> None:
        if self.out is None:
            self.out = Path("runs") / self.run

    def world_config(self) -> WorldConfig:
        """The simulator's settings for this run (imported here: robot processes read this module and
        need neither the simulator nor scipy, which it loads)."""
        from world.sim import WorldConfig

        return WorldConfig(self.sensor_range, self.fusion_period, self.comm_range, self.drop_rate, self.seed)


@dataclass
class RobotSettings:
    """What one robot process needs (``fleet robot``'s options; ``fleet up`` and ``fleet join`` write them)."""

    run: str = like(WorldSettings, "run")
    robot: int = field(default=0, metadata=opt("this robot's id", type=nonnegative_int, required=True))
    policy: str = field(default=DEFAULT_POLICY, metadata=opt(f"exploration policy (default {DEFAULT_POLICY})",
                                                            choices=sorted(POLICIES)))
    start: Cell | None = field(default=None, metadata=opt("start cell R,C", type=parse_cell))
    speed: float = field(default=0.0, metadata=opt("cells per second (0: as fast as the world allows)",
                                                   type=nonnegative_float))
    min_frontier: int = field(default=5, metadata=opt("minimum frontier cluster size", type=positive_int))
    redecide_distance: float = field(default=0.0, metadata=opt(
        "also re-decide after this many cells of travel (0: off)", type=nonnegative_float))
    world_timeout_s: float = field(default=60.0, metadata=opt(
        "seconds to wait for a vanished world", flag="--world-timeout", type=positive_float))
    join: bool = field(default=False, metadata=opt("join a running fleet: fetch the fused map first"))
    seed: int = field(default=0, metadata=opt("seed for a joining robot's start cell", type=nonnegative_int))
    weights: str | None = field(default=None, metadata=opt(
        "learned policies: a folder of actor_<u>.npz files (or one file)"))


def add_run_arguments(p: argparse.ArgumentParser, out_help: str = "output folder (default runs/<map>-<policy>-s<seed>)"
                      ) -> None:
    """Options shared by every command that runs an exploration (``out_help``: where this command writes)."""
    add_options(p, WorldSettings, RUN_OPTIONS, out={"help": out_help})


def add_rosbag_arguments(p: argparse.ArgumentParser, what: str = "the run") -> None:
    """``--rosbag`` and its periods (``fleet explore``, ``fleet up``; ``what``: what this command records)."""
    add_options(p, WorldSettings, ROSBAG_OPTIONS, rosbag={"help": ROSBAG_HELP.format(what)})


def add_world_arguments(p: argparse.ArgumentParser) -> None:
    """Options of the world-simulator process (``fleet world``)."""
    add_options(p, WorldSettings, RUN_OPTIONS)
    add_options(p, WorldSettings, ["run"])
    add_zenoh_arguments(p)
    add_options(p, WorldSettings, ["clock", "tick_s", "startup_timeout_s", "policy", "state_every", "state_interval_s",
                                   "resume", *ROSBAG_OPTIONS])


def add_policy_arguments(p: argparse.ArgumentParser) -> None:
    """How the robots decide (``fleet explore``, ``fleet up``, ``fleet join``)."""
    add_options(p, RobotSettings, POLICY_OPTIONS)


def add_robot_arguments(p: argparse.ArgumentParser) -> None:
    """Options of one robot process (``fleet robot``; ``fleet up`` and ``fleet join`` write them)."""
    add_options(p, RobotSettings, ["run", "robot", "policy"])
    add_zenoh_arguments(p)
    add_options(p, RobotSettings, ["start", "speed", "min_frontier", "redecide_distance", "world_timeout_s", "join",
                                   "seed", "weights"])


@dataclass
class TrainRobotSettings:
    """What one robot process of a training arena needs (:mod:`fleet.train_robot`; its arena writes them)."""

    run: str = field(default="", metadata=opt("the training run's name", required=True))
    arena_run: str = field(default="", metadata=opt("the arena's own run name", required=True))
    robot: int = field(default=0, metadata=opt(None, type=nonnegative_int, required=True))
    seed: int = field(default=0, metadata=opt(None, type=nonnegative_int))
    world_timeout_s: float = field(default=30.0, metadata=opt(None, flag="--world-timeout", type=positive_float))


def add_train_robot_arguments(p: argparse.ArgumentParser) -> None:
    """Options of a training arena's robot process; its Zenoh endpoints are the arena's router."""
    add_options(p, TrainRobotSettings, ["run", "arena_run", "robot"])
    add_endpoints_argument(p, "--connect", "Zenoh endpoints of the arena", required=True)
    add_options(p, TrainRobotSettings, ["seed", "world_timeout_s"])


@dataclass
class WatchSettings:
    """A dashboard process's options (``fleet watch``; ``fleet up --dashboard`` writes them)."""

    run: str = field(default="", metadata=opt("the fleet's run name", required=True))
    connect: list[str] = field(default_factory=list, metadata=opt("the fleet's Zenoh endpoints", required=True))
    host: str = field(default="127.0.0.1", metadata=opt("address to serve on (loopback by default)"))
    port: int = field(default=8765, metadata=opt(None, type=tcp_port))
    token: str | None = field(default=None, metadata=opt(
        f"the kill/add token (default: ${TOKEN_ENV}, which keeps it out of ps listings, else a fresh random one)"))
    foxglove: int | None = field(default=None, metadata=opt(
        f"also serve the run live to Foxglove (WebSocket, ROS 2 CDR) on HOST:PORT (default {FOXGLOVE_PORT})",
        type=tcp_port, nargs="?", const=FOXGLOVE_PORT, metavar="PORT"))
    map: str | None = field(default=None, metadata=opt("with --foxglove: the run's map, for its resolution and origin"))


def add_watch_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``fleet watch`` (the dashboard process)."""
    add_options(p, WatchSettings)


@dataclass
class LiveSettings:
    """A live bridge process's options (:mod:`fleet.live`; ``fleet up --foxglove`` and ``fleet ros2`` write them)."""

    run: str = like(WatchSettings, "run")
    connect: list[str] = like(WatchSettings, "connect")
    map: str | None = field(default=None, metadata=opt("the run's map (for its resolution and origin only)"))
    foxglove: int | None = field(default=None, metadata=opt("serve Foxglove on this port", type=tcp_port,
                                                            metavar="PORT"))
    host: str = field(default="127.0.0.1", metadata=opt("the Foxglove server's address (loopback by default)"))
    ros2: list[str] = field(default_factory=list, metadata=opt(
        "publish rmw_zenoh topics through this Zenoh router (rmw_zenohd), e.g. tcp/HOST:7447", metavar="ENDPOINT"))
    domain: int = field(default=0, metadata=opt("the ROS domain id of the rmw_zenoh topics", type=nonnegative_int))
    dt: float = field(default=DT, metadata=opt("seconds per step (step k is stamped k * dt)", type=positive_float))
    until_done: bool = field(default=False, metadata=opt("exit once the run has ended"))
