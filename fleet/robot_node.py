"""A robot process: its own policy and local map, nothing else.

Loop: receive a tick from the world (what its map gained: its own sensing and the
fused cells of the others) -> merge it into the local map -> decide a goal if needed
(the same :class:`~agents.brain.Brain` as the in-process explorer) -> send the next
move and its map delta. The robot reads nothing of another process except Zenoh
messages, and imports no torch: a learned actor runs from exported numpy weights.

While the world's liveliness token is gone the robot waits, and says hello again until a tick
comes (a healed partition: it rejoins as itself); it gives up after ``--world-timeout`` seconds.
A ``kill`` control message for this robot makes it SIGKILL itself, exactly as ``kill -9`` would.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from agents.brain import Brain
from agents.policies import Observation, make_policy
from fleet import messages as msg
from fleet.options import settings_from
from fleet.settings import RobotSettings, add_robot_arguments
from fleet.transport import Item, Node, config_from_args
from world.grid import UNKNOWN, Cell

log = logging.getLogger(__name__)


def peak_rss_mb() -> float:
    """This process's peak resident memory, MB: ``VmHWM`` where Linux has it.

    Not ``ru_maxrss``: Linux carries it across ``exec``, so a process spawned by a large
    parent (the launcher) reports the parent's size.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class RobotNode:
    """One robot: a Zenoh node, a brain, and a local map built only from messages."""

    def __init__(self, node: Node, run: str, robot: int, policy: str, *, start: Cell | None = None,
                 speed: float = 0.0, min_frontier: int = 5, redecide_distance: float = 0.0,
                 world_timeout_s: float = 60.0, join: bool = False, seed: int = 0,
                 weights: str | None = None) -> None:
        self.node, self.run, self.robot = node, run, robot
        self.brain = Brain(make_policy(policy, min_frontier_size=min_frontier, robot=robot, weights=weights),
                           redecide_distance)
        self.speed = speed
        self.start = start
        self.join = join
        self.seed = seed
        self.world_timeout_s = world_timeout_s
        self.local: np.ndarray | None = None
        self.version = 0
        self.pose: Cell | None = None
        self.step: int | None = None  # the world step of the last tick
        self.requested: Cell | None = None
        self.rejected = 0
        self.sent_at: float | None = None
        self.rtts: list[float] = []  # action sent -> next tick received, seconds
        self.away = False  # the world's token vanished and no tick has come since
        self.returns = 0  # ticks that ended such an absence (a healed partition, a restarted world)
        self.merged_on_return = 0  # cells those ticks added to the map this robot kept while away
        self.action_key = msg.key(run, "robot", robot, "action")
        # Ticks are handled on the tick subscription's own callback thread, not handed on to the
        # main loop: one thread wake-up less per step. In real time the pacing sleep happens there
        # too (zenoh-python runs each subscription's callbacks on a thread of its own, so control
        # messages and liveliness are not held up); the main loop only says hello and watches.
        self.lock = threading.Lock()
        self.exit_code: int | None = None  # set by a done tick
        self.got_tick = False
        self.next_move = 0.0  # real time: when the next move is due
        node.subscribe(msg.key(run, "robot", robot, "tick"), "tick", self._tick_direct)
        node.subscribe(msg.key(run, "control"), "control")
        node.watch_liveliness(msg.key(run, "alive", "world"), "world")
        node.token(msg.key(run, "alive", "robot", robot))

    def fetch_map(self) -> None:
        """A joining robot first fetches the fused map (the world's queryable) and picks a start on it."""
        deadline = time.monotonic() + self.world_timeout_s
        while True:
            raw = self.node.query(msg.key(self.run, "world", "map"), timeout=2.0)
            if raw is not None:
                snap = msg.decode(raw, msg.MapSnapshot)
                break
            if time.monotonic() > deadline:
                raise TimeoutError("no world answered the map query")
        self.local = np.frombuffer(snap.cells, dtype=np.uint8).reshape(snap.shape).copy()
        if self.start is None:
            free = np.flatnonzero(self.local.ravel() == 0)
            if free.size:
                pick = int(np.random.default_rng(self.seed).choice(free))
                self.start = divmod(pick, snap.shape[1])

    def warm_up(self) -> None:
        """Decide once on a tiny map so buffers and imports are ready before the run starts."""
        tiny = np.full((8, 8), UNKNOWN, dtype=np.uint8)
        tiny[2:6, 2:6] = 0
        Brain(self.brain.policy).plan(Observation(self.robot, (3, 3), tiny, {}, {}), 0)

    def hello(self) -> None:
        p = self.brain.policy
        self.node.put(msg.key(self.run, "robot", self.robot, "hello"),
                      msg.Hello(self.robot, p.name, p.uses_shared, self.start, os.getpid()), must_arrive=True)

    def merge(self, cells: msg.Cells) -> np.ndarray:
        """Write cells into the local map; the indices that were unknown before."""
        flat = self.local.reshape(-1)
        new = cells.index[flat[cells.index] == UNKNOWN]
        flat[cells.index] = cells.state
        return new

    def receive_tick(self, item: Item) -> msg.Tick:
        """Decode and check a tick (raises :class:`~fleet.messages.MessageError`); times the round trip."""
        if self.sent_at is not None:
            self.rtts.append(time.perf_counter() - self.sent_at)
            self.sent_at = None
        t = msg.decode(item.payload, msg.Tick, shape=None if self.local is None else self.local.shape)
        if t.robot != self.robot:
            raise msg.MessageError("tick for another robot", msg.ErrorCode.FORGED)
        self.got_tick = True
        return t

    def _tick_direct(self, item: Item) -> bool:
        """A tick, on its subscription's thread: answer it (in real time at the next move's time);
        a done tick is queued to wake the loop, which then returns."""
        with self.lock:
            if self.exit_code is not None:
                return True
            try:
                t = self.receive_tick(item)
            except msg.MessageError:
                self.rejected += 1
                return True
            if t.done:
                self.exit_code = 0
                return False
        if self.speed > 0:  # real time: one move every 1/speed seconds
            time.sleep(max(0.0, self.next_move - time.monotonic()))
            self.next_move = max(self.next_move + 1.0 / self.speed, time.monotonic())
        with self.lock:
            if self.exit_code is None:
                self.on_tick(t)
        return True

    def on_tick(self, t: msg.Tick) -> None:
        if self.local is None or self.local.shape != t.shape:
            self.local = np.full(t.shape, UNKNOWN, dtype=np.uint8)
        if self.step is not None and t.step < self.step:
            # The world restarted from an older saved state and serves this robot its whole map
            # again: start from exactly that map, or cells the world lost would never be explored.
            self.local.fill(UNKNOWN)
            self.brain.reset()
        self.step = t.step
        sensed_new = self.merge(t.sensed)
        fused_new = self.merge(t.fused)
        self.version += bool(sensed_new.size or fused_new.size)
        if self.away:
            self.away = False
            self.returns += 1
            self.merged_on_return += int(sensed_new.size + fused_new.size)
        if self.requested is not None:
            if t.pose == self.requested:
                self.brain.moved(self.pose, t.pose)
            else:
                self.brain.reset()  # the world refused the move: plan afresh
        self.pose = t.pose
        obs = Observation(self.robot, t.pose, self.local, t.mates, t.claimed)
        move = self.brain.plan(obs, self.version)
        self.requested = move
        delta = msg.Cells(sensed_new, self.local.reshape(-1)[sensed_new])
        action = msg.Action(t.seq, self.robot, move, self.brain.goal, delta, self.brain.decisions,
                            self.brain.staying, self.brain.stays)
        self.node.put(self.action_key, action, must_arrive=True)
        self.sent_at = time.perf_counter()

    def stats(self, warmup: int = 10) -> dict:
        """What this process did, for benchmarks: ticks, decisions, round trips, peak memory.

        Round-trip percentiles leave out the first ``warmup`` ticks: the first ticks
        after the start carry every other robot's initial scan and measure the start,
        not the steady state (``rtt_ms_max`` includes them). ``rtt_ms`` lists the steady
        round trips themselves (the last 10000), so a benchmark can pool every robot's.
        """
        rtt = np.asarray(self.rtts) * 1e3
        steady = rtt[warmup:]
        return {"robot": self.robot, "pid": os.getpid(), "ticks": len(self.rtts), "decisions": self.brain.decisions,
                "rejected": self.rejected, "rtt_ms_p50": float(np.percentile(steady, 50)) if steady.size else None,
                "rtt_ms_p99": float(np.percentile(steady, 99)) if steady.size else None,
                "rtt_ms_max": float(rtt.max()) if rtt.size else None,
                "rtt_ms": [round(float(v), 3) for v in steady[-10000:]], "returns": self.returns,
                "merged_on_return": self.merged_on_return,
                "max_rss_mb": peak_rss_mb()}

    def loop(self) -> int:
        """Run until the world says done or stop; the exit code. No tick is handled after it returns."""
        try:
            return self._loop()
        finally:
            with self.lock:
                self.exit_code = 0 if self.exit_code is None else self.exit_code

    def lost_world(self) -> None:
        """The world's token vanished (it died, or this robot's link was cut past the lease): say hello again.

        A restarted world or one that took this robot out of the run while it was away answers the hello
        with a tick (rejoined as itself); the local map is kept and merged with what that tick carries.
        """
        with self.lock:
            self.got_tick = False
            self.away = True
            self.sent_at = None  # a round trip across the outage measures the outage, not the link

    def _loop(self) -> int:
        self.warm_up()
        if self.join:
            self.fetch_map()
        next_hello = 0.0
        world_seen_at = time.monotonic()
        world_alive = True
        # Real time: robots are not synchronised. Each starts its move schedule at its own
        # phase of the period (golden-ratio spacing by id), so a fleet does not decide, move
        # and sense in lock-step bursts that the world and the CPUs must absorb at once.
        phase = (self.robot * 0.6180339887) % 1.0 / self.speed if self.speed > 0 else 0.0
        self.next_move = time.monotonic() + phase
        while True:
            if self.exit_code is not None:
                return self.exit_code
            now = time.monotonic()
            if not self.got_tick and now >= next_hello:
                self.hello()
                next_hello = now + 0.5
            if not world_alive and now - world_seen_at > self.world_timeout_s:
                log.warning(f"robot {self.robot}: world gone for {self.world_timeout_s:.0f} s, stopping")
                return 3
            item = self.node.inbox.get(timeout=0.1)
            if item is None:
                continue
            try:
                if item.tag == "world":
                    if world_alive and not item.alive:
                        self.lost_world()
                    world_alive = bool(item.alive)
                    world_seen_at = time.monotonic()
                elif item.tag == "control":
                    c = msg.decode(item.payload, msg.Control)
                    if c.command == "stop":
                        return 0
                    if c.command == "kill" and c.robot == self.robot:
                        os.kill(os.getpid(), signal.SIGKILL)
                elif item.tag == "error":
                    raise RuntimeError(f"robot {self.robot}: handling a tick failed:\n{item.payload.decode()}")
            except msg.MessageError:
                with self.lock:
                    self.rejected += 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fleet-robot", description="One robot process of a fleet.")
    add_robot_arguments(p)
    a = p.parse_args(argv)
    s = settings_from(RobotSettings, a)
    msg.check_run_name(s.run)
    try:
        node = Node(config_from_args(a, "client" if a.connect else "peer"))
    except ConnectionError as exc:
        log.error(f"robot {a.robot}: {exc}")
        return 3
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM leaves like Ctrl-C
    with node:
        try:
            robot = RobotNode(node, s.run, s.robot, s.policy, start=s.start, speed=s.speed,
                              min_frontier=s.min_frontier, redecide_distance=s.redecide_distance,
                              world_timeout_s=s.world_timeout_s, join=s.join, seed=s.seed, weights=s.weights)
            code = robot.loop()
            print(json.dumps({"robot_stats": robot.stats()}), flush=True)
            return code
        except KeyboardInterrupt:
            return 130
        except TimeoutError as exc:
            log.error(f"robot {a.robot}: {exc}")
            return 3


if __name__ == "__main__":
    from fleet.options import setup_logging

    setup_logging()
    sys.exit(main())
