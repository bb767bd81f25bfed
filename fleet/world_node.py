"""The world-simulator process: owns the ground truth, serves sensing, fuses maps, keeps score.

Robots talk to it only through Zenoh messages (:mod:`fleet.messages`). Each robot
sends an :class:`~fleet.messages.Action` (one move and its goal); the world checks
that the move is one legal 8-connected step (no driving through walls), moves the
robot, senses at its new pose, and answers with a :class:`~fleet.messages.Tick`
holding what the robot's map gained: its own sensing and the fused cells of the others.

Two clocks (:mod:`fleet.clocks`): ``lockstep``, one world step when every live robot has
acted, exactly as the in-process explorer; ``realtime``, every robot at its own pace. This
module is the process's entry point: it reads the settings, builds the core
(:class:`fleet.world_core.WorldCore`), picks the clock and runs it.

Robot processes are tracked with liveliness tokens: a robot that dies is removed
at once (its map contributions stay, its goal is released) and the event is
recorded. Malformed, forged, replayed or illegal messages are counted and dropped.

With ``--rosbag BAG`` the world records what it owns into a ROS 2 bag as it runs (:class:`fleet.rosbag.WorldRecorder`,
the topics of ``fleet explore --rosbag``): every world step it completes (lock-step: every step; real time: every
world tick, i.e. what it fused, not each robot's own moves in between), stamped ``step * dt``. The bag is finished
before the results are written, also when the run is stopped (``fleet stop``, Ctrl-C, SIGTERM: a recording world
ends the run as ``fleet stop`` does). A world restarted from its saved state records into a new bag ``BAG.1``
(``BAG.2``, ...) from the step it resumes at; the bag of a world that was killed is left unfinished (no
``metadata.yaml``). A bag that cannot be written is reported and closed, and the run goes on without it.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time

from fleet.clocks import clock_type
from fleet.options import settings_from
from fleet.settings import WorldSettings, add_world_arguments
from fleet.transport import Node, config_from_args
from fleet.world_core import WorldCore
from world.maps import MapError

log = logging.getLogger(__name__)


def run_world(core: WorldCore) -> dict:
    """The whole run: wait for robots, run the clock, tell everyone, write and publish the results."""
    make_clock = clock_type(core.s.clock)  # an unknown clock fails before any robot waits
    try:
        core.start()
    except KeyboardInterrupt:
        return core.stopped_before_start()
    clock = make_clock(core)
    try:
        reason = clock.run()
    except KeyboardInterrupt:
        reason = "interrupted"
    clock.stop()
    return core.finish(reason)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="fleet-world", description="The world-simulator process of a fleet.")
    add_world_arguments(p)
    return p.parse_args(argv)


def world_settings(args: argparse.Namespace) -> WorldSettings:
    """The settings that :func:`fleet.settings.add_world_arguments`' options give."""
    return settings_from(WorldSettings, args)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    # Listening, the world is a peer that robots connect to directly (one hop per message).
    try:
        node = Node(config_from_args(args, "peer" if args.listen else "client"))
    except ConnectionError as exc:
        log.error(f"fleet world: error: {exc}")
        return 2
    core: WorldCore | None = None
    with node:
        try:
            core = WorldCore(world_settings(args), node)
            if core.s.rosbag is not None:
                signal.signal(signal.SIGTERM, core.terminate)
            metrics = run_world(core)
        except (MapError, TimeoutError, ValueError) as exc:
            log.error(f"fleet world: error: {exc}")
            return 2
        finally:
            if core is not None:
                core.stop_recording()  # an error or Ctrl-C half-way: what was recorded stays readable
            time.sleep(0.2)  # let the last puts leave before the session closes
    return 0 if metrics.get("reason") in ("coverage", "no_reachable_frontier") else 1


if __name__ == "__main__":
    from fleet.options import setup_logging

    setup_logging()
    sys.exit(main())
