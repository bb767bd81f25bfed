"""The world process's core: the ground truth, the members, their ticks and actions, the results.

:class:`WorldCore` checks and takes what robots send (hellos, actions, liveliness, stop),
moves robots, builds their ticks and writes the results. It keeps no clock: the clocks of
:mod:`fleet.clocks` decide when robots are asked, moved and when a world step ends, through
the core's public methods, under :attr:`WorldCore.lock`. Membership lives in
:mod:`fleet.membership`, saved states in :mod:`fleet.world_state`.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from threading import RLock

import numpy as np

from agents.explore import default_max_steps
from fleet import messages as msg
from fleet import report
from fleet.membership import Member, Membership, within
from fleet.rosbag import BagError, WorldRecorder, next_bag, open_map
from fleet.settings import WorldSettings
from fleet.transport import Item, Node
from fleet.world_state import StateSaver, read_state
from world.grid import Cell, is_valid_move
from world.maps import MapError, random_starts
from world.sim import InvalidMove, World

log = logging.getLogger(__name__)

VIEW_PERIOD_S = 0.1  # at most ten views a second of wall time (watchers draw ten frames a second)


def check_bag_path(out: Path) -> None:
    """Refuse a bag folder that exists or has no parent folder, before the run starts."""
    if out.exists():
        raise BagError(f"--rosbag {out}: already exists (a bag is written as a new folder)")
    if not out.parent.is_dir():
        raise BagError(f"--rosbag {out}: its folder {out.parent} does not exist")


class WorldCore:
    """One exploration's world for the robot processes that connect to it, without a clock.

    Messages are handled under :attr:`lock`, by :meth:`pump` on the caller's thread or by the
    handler a clock installs with :meth:`set_action_handler` on the action subscription's thread.
    """

    def __init__(self, settings: WorldSettings, node: Node) -> None:
        self.s = settings
        self.node = node
        self.truth = open_map(settings.map, keep_largest=settings.keep_largest)
        self.n_cells = self.truth.cells.size
        self.rng = np.random.default_rng(settings.seed)
        self.starts = settings.starts or random_starts(self.truth, settings.robots, self.rng)
        if len(self.starts) != settings.robots:
            raise MapError(f"{len(self.starts)} start cells for {settings.robots} robots")
        self.roster = Membership(settings.run)
        self.actions: dict[int, msg.Action] = {}  # taken, not yet used by the clock, by robot id
        self.rejected: Counter[str] = Counter()
        self.events: list[dict] = []
        self.world: World | None = None
        self.t0 = time.monotonic()
        self.last_status = 0.0
        self.stop_reason = ""
        self.t_start = self.t0
        self.sent = 0
        self.received = 0
        self.wall_before = 0.0  # wall time of the run before a restart
        self.saver = StateSaver(settings.out / "world_state.npz", settings.state_every, settings.state_interval_s)
        self.max_steps = settings.max_steps
        # The action subscription's thread and the caller's loop both touch the run, under this lock.
        self.lock = RLock()
        self._direct: Callable[[Item], bool] | None = None
        self.recorder: WorldRecorder | None = None
        self.goal_log = report.GoalLog()  # the robots' goals over the run, for goals.csv
        self.bag: dict = {}  # the bag's summary (or why it failed) for the results
        self.action_counts: Counter[int] = Counter()  # actions taken, by robot id (watchers' rates)
        self.views = 0  # views built: only while a watcher subscribes
        self.last_view = -1e9
        self._view_map: np.ndarray | None = None  # the map as the last view left it (flat)
        self._view_trails: dict[int, int] = {}  # trail length per world index at the last view
        if settings.rosbag is not None and settings.resume is None:
            check_bag_path(settings.rosbag)  # before any robot waits on this world
        run = settings.run
        node.subscribe(msg.key(run, "robot", "*", "action"), "action", self._action_direct)
        node.subscribe(msg.key(run, "robot", "*", "hello"), "hello")
        node.subscribe(msg.key(run, "control"), "control")
        node.watch_liveliness(msg.key(run, "alive", "robot", "*"), "alive")
        node.serve(msg.key(run, "world", "map"), self._snapshot)
        node.serve(msg.key(run, "world", "members"), self._members)
        node.token(msg.key(run, "alive", "world"))

    @property
    def members(self) -> dict[int, Member]:
        """The admitted robots by id."""
        return self.roster.members

    # ------------------------------------------------------------------ messages

    def set_action_handler(self, handler: Callable[[Item], bool] | None) -> None:
        """Offer each action to ``handler`` on its subscription's thread first; ``False`` from it queues
        the action for :meth:`pump` (as does no handler)."""
        self._direct = handler

    def _action_direct(self, item: Item) -> bool:
        """An action on its subscription's thread: the clock's handler takes it, or it is queued."""
        handler = self._direct
        return handler is not None and handler(item)

    def wake(self) -> None:
        """Make a :meth:`pump` that is waiting return (a clock ended the run on another thread)."""
        self.node.inbox.push(Item("wake", ""))

    def _snapshot(self) -> bytes:
        with self.lock:  # queries come on Zenoh's threads
            w = self.world
            if w is None:
                raise RuntimeError("the run has not started yet")
            return msg.encode(msg.MapSnapshot(w.shape, w.fused.tobytes(), w.steps))

    def _members(self) -> bytes:
        """Every robot id ever in the run (for ``fleet join`` to pick a new one)."""
        with self.lock:
            ids = self.roster.ids()
            w = self.world
            return msg.encode(msg.Status(w.steps if w else 0, w.coverage if w else 0.0,
                                         w.metrics.total_distance if w else 0.0, ids, time.monotonic() - self.t0))

    def pump(self, timeout: float, after_each: Callable[[], None] | None = None) -> None:
        """Wait up to ``timeout`` seconds for a message, then handle everything queued.

        ``after_each`` runs after every message, under the lock (the real-time clock answers each
        action at once).
        """
        item = self.node.inbox.get(timeout=max(timeout, 0.0))
        while item is not None:
            with self.lock:
                self.handle(item)
                if after_each is not None:
                    after_each()
            item = self.node.inbox.get(timeout=0)

    def handle(self, item: Item) -> None:
        """Take one received item (a hello, an action, a liveliness change, a stop); a bad one is counted."""
        if item.tag == "wake":
            return
        if item.tag == "error":  # a direct handler failed on Zenoh's side: say so, the step times out
            log.error(f"world: handling a message failed:\n{item.payload.decode()}")
            self.rejected["internal error (see the world's log)"] += 1
            return
        self.received += 1
        try:
            if item.tag == "alive":
                self._on_liveliness(item)
            elif item.tag == "hello":
                self._on_hello(msg.decode(item.payload, msg.Hello, shape=self.truth.shape), item.key)
            elif item.tag == "action":
                self._on_action(item)
            elif item.tag == "control":
                c = msg.decode(item.payload, msg.Control)
                if c.command == "stop":
                    self.stop_reason = "stopped"
        except msg.MessageError as exc:
            self.rejected[f"{item.tag}: {exc.code.value}"] += 1  # by code: a bounded set of counters

    def _robot_of_key(self, key: str) -> int:
        try:
            return msg.key_id(key, "robot/hello", "robot/action")
        except msg.MessageError:
            raise msg.MessageError("bad robot key", msg.ErrorCode.BAD_KEY) from None

    def _on_hello(self, hello: msg.Hello, key: str) -> None:
        if hello.robot != self._robot_of_key(key):
            raise msg.MessageError("forged robot id", msg.ErrorCode.FORGED)
        self.roster.hello(hello, self.truth.cells, None if self.world is None else self.world.alive)

    def _on_action(self, item: Item) -> None:
        a = msg.decode(item.payload, msg.Action, n_cells=self.n_cells, shape=self.truth.shape)
        if a.robot != self._robot_of_key(item.key):
            raise msg.MessageError("forged robot id", msg.ErrorCode.FORGED)
        m = self.members.get(a.robot)
        if m is None or self.world is None or not self.world.alive[m.index]:
            raise msg.MessageError("action from a robot that is not in the run", msg.ErrorCode.NOT_IN_RUN)
        if a.seq != m.seq or m.acted:
            raise msg.MessageError("stale or replayed action", msg.ErrorCode.STALE)
        # An illegal move is dropped without using up the tick: robots plan on cells they know
        # are free, so it is forged (e.g. a sniffed action with its move changed, which may
        # arrive before the robot's own), and the robot's real answer must still be accepted.
        if a.move is not None and not is_valid_move(self.truth.free, self.world.poses[m.index], a.move):
            raise msg.MessageError("illegal move: not one step to a free cell", msg.ErrorCode.ILLEGAL_MOVE)
        m.acted = True
        if not within(a.delta.index, m.served):
            self.rejected["action: delta holds cells the world never served"] += 1
        m.last_action = a
        self.actions[a.robot] = a
        self.action_counts[a.robot] += 1

    def _on_liveliness(self, item: Item) -> None:
        try:
            rid = msg.key_id(item.key, "alive/robot")
        except msg.MessageError:
            rid = -1
        m = self.roster.liveliness(rid, bool(item.alive))
        if m is None or self.world is None or not self.world.alive[m.index]:
            return
        self.world.remove(m.index)
        self.actions.pop(rid, None)
        self._event("died", rid)

    def _event(self, kind: str, rid: int) -> None:
        w = self.world
        self.events.append({"event": kind, "robot": rid, "time_s": round(time.monotonic() - self.t0, 4),
                            "step": w.steps if w else 0, "coverage": w.coverage if w else 0.0})
        who = "world:" if rid < 0 else f"world: robot {rid}"
        log.info(f"{who} {kind} at step {w.steps if w else 0}, "
                 f"coverage {100 * (w.coverage if w else 0):.1f}%")

    # ------------------------------------------------------------------ start

    def start(self) -> None:
        """Wait for the first robots and create the world, or continue from ``resume``'s saved state.

        Raises :class:`KeyboardInterrupt` when stopped first, :class:`TimeoutError` when the
        robots do not come up in time.
        """
        if self.s.resume is not None:
            self._load_state(self.s.resume)
            self.t_start = time.monotonic()
            self._await_members()
        else:
            self._wait_for_robots()
            self.t_start = time.monotonic()

    def stopped_before_start(self) -> dict:
        """The results of a run stopped before every robot came up: written and published."""
        metrics = {"reason": "stopped", "completed": False, "coverage": 0.0, "steps": 0, "robots": [],
                   "events": self.events, "rejected": dict(self.rejected), "note": "stopped before every "
                   f"robot came up ({len(self.roster.pending)} of {self.s.robots})"}
        self.s.out.mkdir(parents=True, exist_ok=True)
        report.write_metrics(self.s.out, metrics)
        self.node.put(msg.key(self.s.run, "world", "result"), msg.Result(metrics), must_arrive=True)
        return metrics

    def _wait_for_robots(self) -> None:
        """Block until the first ``robots`` robot processes said hello, then create the world."""
        deadline = time.monotonic() + self.s.startup_timeout_s
        wanted = set(range(self.s.robots))
        while not self.roster.ready(wanted):
            if time.monotonic() > deadline:
                have = sorted(h.robot for h in self.roster.pending)
                raise TimeoutError(f"only robots {have} of {sorted(wanted)} came up within "
                                   f"{self.s.startup_timeout_s:.0f} s")
            if self.stop_reason:
                raise KeyboardInterrupt
            self.pump(0.1)
        hellos = self.roster.take(wanted)
        starts = [h.start or self.starts[h.robot] for h in hellos]
        self.world = World(self.truth, starts, self.s.world_config(), track_changes=True)
        for i, h in enumerate(hellos):
            self.roster.admit(h, i)
        self.max_steps = self.s.max_steps or default_max_steps(self.world)
        self.start_recording()

    def _load_state(self, path: Path) -> None:
        """Continue from a saved state: the world, its members, its events and counters."""
        meta, arrays = read_state(path, self.truth.shape)
        try:
            self.world = World.restore(self.truth, arrays, self.s.world_config(), track_changes=True)
        except (KeyError, ValueError) as exc:
            raise MapError(f"{path}: inconsistent world state ({exc})") from None
        self.roster.restore(meta["members"])
        self.events, self.rejected = meta["events"], Counter(meta["rejected"])
        self.sent, self.received, self.wall_before = meta["sent"], meta["received"], meta["wall_s"]
        self.max_steps = meta["max_steps"]
        try:
            self.goal_log = report.GoalLog.restore(meta.get("goals", []))
        except (TypeError, ValueError, IndexError) as exc:
            raise MapError(f"{path}: inconsistent goal log in the world state ({exc})") from None
        self.saver.saved_step = self.world.steps
        self._event("world restarted", -1)
        self.start_recording()

    def _await_members(self) -> None:
        """After a restart: robots whose liveliness token does not come back in time are gone."""
        deadline = time.monotonic() + self.s.rejoin_grace_s
        while time.monotonic() < deadline and not all(m.robot in self.roster.tokens for m in self.live()):
            self.pump(0.05)
        for m in self.live():
            if m.robot not in self.roster.tokens:
                self.world.remove(m.index)
                self._event("died", m.robot)

    # ------------------------------------------------------------------ membership

    @property
    def joining(self) -> bool:
        """Whether robots said hello after the start and wait to join (or to rejoin)."""
        return bool(self.roster.pending or self.roster.rejoins)

    def admit_joiners(self) -> None:
        """Robots that said hello after the start join here, between steps; gone members that came back rejoin.

        A rejoining robot (its liveliness token vanished, e.g. its link was partitioned past the Zenoh lease,
        and came back) takes its old place: same id, world index, pose and map. Its next tick carries its whole
        local map (what the fused map gained while it was away, and what ticks lost in the partition carried),
        which its process merges into the map it kept.
        """
        w = self.world
        for m in self.roster.take_rejoins():
            w.revive(m.index)
            m.last_action = None  # its old goal was released when it went
            self._event("rejoined", m.robot)
            self.send_tick(m)
        for h in self.roster.take():
            start = h.start
            if start is None or w.truth.cells[start] != 0:
                free = np.flatnonzero(w.truth.free.ravel())
                start = divmod(int(self.rng.choice(free)), w.shape[1])
            m = self.roster.admit(h, w.add_robot(start))
            self._event("joined", h.robot)
            self.send_tick(m)

    def live(self) -> list[Member]:
        """The members whose robot is alive, in world index order."""
        return self.roster.live(self.world.alive)

    # ------------------------------------------------------------------ ticks and moves

    def send_tick(self, m: Member, done: bool = False) -> None:
        """``m``'s next tick."""
        self.send_ticks([m], done)

    def send_ticks(self, members: list[Member], done: bool = False) -> None:
        """Each member's next tick: all are encoded first, then put, so the last robot's tick
        does not wait for the others' puts (each wakes Zenoh's sending thread)."""
        ticks = [self._tick(m, done) for m in members]
        payloads = [msg.encode(t) for t in ticks]
        for m, payload in zip(members, payloads, strict=True):
            self.node.put_raw(m.tick_key, payload, must_arrive=True)
        for m, t in zip(members, ticks, strict=True):
            m.served = np.sort(t.sensed.index)  # after the puts: the robots start on their ticks while the world sorts
        self.sent += len(members)

    def _tick(self, m: Member, done: bool) -> msg.Tick:
        """What ``m`` learned since its last tick (drained from the world: build it once per tick)."""
        w = self.world
        sensed, fused = w.drain_changes(m.index)
        truth = w.truth.cells.ravel()
        mates: dict[int, Cell] = {}
        claimed: dict[int, Cell] = {}
        if m.uses_shared:
            for o in self.live():
                if o.robot != m.robot and w.linked(m.index, o.index):
                    mates[o.robot] = w.poses[o.index]
                    if o.last_action is not None and o.last_action.goal is not None:
                        claimed[o.robot] = o.last_action.goal
        m.seq += 1
        m.acted = False
        return msg.Tick(w.steps, m.seq, m.robot, w.shape, w.poses[m.index], msg.Cells(sensed, truth[sensed]),
                        msg.Cells(fused, truth[fused]), mates, claimed, done)

    def apply(self, m: Member, move: Cell | None) -> bool:
        """Move a robot if the move is legal; ``False`` (and counted) if not."""
        if move is None:
            return False
        try:
            self.world.move(m.index, move)
            return True
        except InvalidMove:
            self.rejected[f"action: {msg.ErrorCode.ILLEGAL_MOVE.value}"] += 1
            return False

    def status(self, force: bool = False, done: bool = False, reason: str = "") -> None:
        """Publish the run's status, at most every 0.2 s unless ``force``."""
        now = time.monotonic()
        if not force and now - self.last_status < 0.2:
            return
        self.last_status = now
        self.node.put(msg.key(self.s.run, "world", "status"), self._status_now(now, done, reason))

    def _status_now(self, now: float, done: bool, reason: str) -> msg.Status:
        """The run's status at monotonic time ``now`` (the status message's, and every view's)."""
        w = self.world
        return msg.Status(w.steps, w.coverage, w.metrics.total_distance, [m.robot for m in self.live()],
                          now - self.t0, done, reason)

    def publish_view(self, force: bool = False, done: bool = False, reason: str = "") -> None:
        """Publish a :class:`~fleet.messages.View` for watchers, at most every ``VIEW_PERIOD_S`` unless ``force``,
        and only while one subscribes: a fleet nobody watches builds none."""
        now = time.monotonic()
        if not force and now - self.last_view < VIEW_PERIOD_S:
            return
        self.last_view = now
        key = msg.key(self.s.run, "world", "view")
        if not self.node.matched(key, must_arrive=force, in_order=True):
            return
        # in order: a forced view (the last one) must not overtake the ordinary views before it, or a watcher
        # would take an older view for the last and miss the end of the run
        self.node.put(key, self.view(now, done, reason), must_arrive=force, in_order=True)

    def view(self, now: float, done: bool = False, reason: str = "") -> msg.View:
        """What changed since the last view: the map's cells (or the whole map if smaller), poses, trails, goals."""
        w = self.world
        flat = (w.fused if w.config.fusion_period else w.known_map()).reshape(-1)
        whole, changed = b"", msg.Cells.empty()
        idx = None if self._view_map is None else np.flatnonzero(flat != self._view_map)
        if idx is None or 5 * idx.size >= flat.size:  # 4 index bytes and 1 state byte a cell
            whole = flat.tobytes()
        elif idx.size:
            changed = msg.Cells(idx, flat[idx])
        self._view_map = flat.copy()
        robots = []
        for rid, m in sorted(self.members.items()):
            trail = w.trails[m.index]
            since = max(self._view_trails.get(m.index, len(trail) - 1), len(trail) - msg.MAX_TRAIL)
            self._view_trails[m.index] = len(trail)
            goal = m.last_action.goal if m.last_action is not None else None
            robots.append(msg.RobotView(rid, w.poses[m.index], goal, trail[since:], self.action_counts[rid]))
        self.views += 1
        return msg.View(shape=w.shape, status=self._status_now(now, done, reason), changed=changed, map=whole,
                        robots=robots)

    def finished(self) -> str:
        """Why the run should end now, or ``""``."""
        w = self.world
        if self.stop_reason:
            return self.stop_reason
        if w.coverage >= self.s.target_coverage:
            return "coverage"
        if not w.alive.any():
            return "no_robots"
        if w.steps >= self.max_steps:
            return "step_limit"
        return ""

    # ------------------------------------------------------------------ persistence

    def save_state(self) -> None:
        """Save the run's state (maps, poses, metrics, members, events) as plain arrays and JSON."""
        self.saver.save(self.world.steps, self._snapshot_state)

    def _snapshot_state(self) -> tuple[dict, dict[str, np.ndarray]]:
        """The header and arrays of the run's state now (the saver copies the arrays)."""
        w = self.world
        meta = {"map_shape": list(w.shape), "seed": self.s.seed, "max_steps": self.max_steps,
                "events": self.events, "rejected": dict(self.rejected), "sent": self.sent,
                "received": self.received, "wall_s": self.wall_before + time.monotonic() - self.t_start,
                "members": self.roster.state(), "goals": self.goal_log.state()}
        return meta, w.state()

    def maybe_save(self) -> None:
        """Save the state if a save is due (see :class:`fleet.world_state.StateSaver`)."""
        if self.saver.due(self.world.steps):
            self.save_state()

    # ------------------------------------------------------------------ recording

    def start_recording(self) -> None:
        """Open the bag once the world exists (a restarted world: the next free ``BAG.<k>``) and record step 0."""
        s = self.s
        if s.rosbag is None:
            return
        path = next_bag(s.rosbag) if s.resume is not None else s.rosbag
        self.recorder = WorldRecorder(path, self.world, self._goals, dt=s.rosbag_dt, every=s.rosbag_every,
                                      path_every=s.rosbag_path_every)
        self.bag = {"bag": str(path)}

    def _goals(self) -> dict[int, Cell | None]:
        """Each live robot's claimed goal by world index (its last action's), ``None`` for none."""
        return {m.index: m.last_action.goal if m.last_action is not None else None for m in self.live()}

    def record(self) -> None:
        """The step just completed into the goal log and the bag, if recording; a failure stops the recording,
        not the run."""
        self.goal_log.update(self.world.steps, self._goals())
        if self.recorder is None:
            return
        try:
            self.recorder.record()
        except Exception as exc:  # noqa: BLE001 - whatever the writer raised: say it, keep exploring
            self._bag_failed(exc)

    def _bag_failed(self, exc: BaseException) -> None:
        rec, self.recorder = self.recorder, None
        self.bag["error"] = f"step {self.world.steps}: {type(exc).__name__}: {exc}"
        log.error(f"world: recording the bag {self.bag.get('bag')} failed at {self.bag['error']}; the run goes on "
                  f"without it (what was written is kept)")
        if rec is not None:
            try:
                rec.bag.abort()
            except Exception as again:  # noqa: BLE001 - the writer is broken; the message above says why
                log.error(f"world: closing the broken bag failed too: {again}")

    def stop_recording(self) -> None:
        """Finish the bag (the final map and paths, ``metadata.yaml``); its summary goes into the results."""
        if self.recorder is None:
            return
        try:
            self.bag.update(self.recorder.close())
            self.recorder = None
            log.info(f"world: recorded {self.bag['messages']} messages to {self.bag['bag']}")
        except Exception as exc:  # noqa: BLE001
            self._bag_failed(exc)

    def terminate(self, signum: int, frame: object) -> None:
        """SIGTERM while recording: end the run as ``fleet stop`` does, so that the bag is finished."""
        self.stop_reason = "stopped"

    # ------------------------------------------------------------------ results

    def finish(self, reason: str) -> dict:
        """End the run (the clock has stopped): tell everyone, finish the bag, write and publish the results."""
        w = self.world
        w.flush()  # realtime: moves since the last world step are in no fused map yet
        if not w.metrics.curve or w.metrics.curve[-1][1:] != (w.metrics.total_distance, w.coverage):
            w.metrics.record(w.steps)  # realtime: moves since the last world step count too
        self.status(force=True, done=True, reason=reason)
        self.publish_view(force=True, done=True, reason=reason)
        self.send_ticks(self.live(), done=True)
        self.node.put(msg.key(self.s.run, "control"), msg.Control("stop"), must_arrive=True)
        self.stop_recording()
        metrics = self.results(reason)
        self.saver.wait()
        self.write(metrics)
        self.node.put(msg.key(self.s.run, "world", "result"), msg.Result(report._jsonable(metrics)), must_arrive=True)
        return metrics

    def results(self, reason: str) -> dict:
        """The run's metrics: the simulator's summary, the settings, members, events and counters."""
        w = self.world
        metrics = w.metrics.summary()
        now = time.monotonic()
        metrics.update({"reason": reason, "completed": reason == "coverage", "steps": w.steps,
                        "wall_s": self.wall_before + now - self.t_start, "startup_s": self.t_start - self.t0,
                        "clock": self.s.clock,
                        "map": self.s.map,
                        "map_name": self.truth.name, "map_shape": list(self.truth.shape), "seed": self.s.seed,
                        "policy": self.s.policy or ",".join(sorted({m.policy for m in self.members.values()})),
                        "starts": [list(t[0]) for t in w.trails], "sensor_range": self.s.sensor_range,
                        "fusion_period": self.s.fusion_period, "comm_range": self.s.comm_range,
                        "drop_rate": self.s.drop_rate, "resolution": self.truth.resolution,
                        "origin": list(self.truth.origin),
                        "events": self.events, "rejected": dict(self.rejected),
                        "rejected_total": sum(self.rejected.values()), "early_hellos": self.roster.early_hellos,
                        "inbox_dropped": self.node.inbox.dropped,
                        "messages_sent": self.sent, "messages_received": self.received, "views": self.views})
        if self.bag:
            metrics["rosbag"] = dict(self.bag)
        decisions = stays = 0
        for r in metrics["robots"]:
            m = self.roster.by_index[r["id"]]
            r.update({"robot": m.robot, "pid": m.pid, "policy": m.policy, "alive": bool(w.alive[m.index]),
                      "decisions": m.last_action.decisions if m.last_action else 0,
                      "stays": m.last_action.stays if m.last_action else 0})
            decisions += r["decisions"]
            stays += r["stays"]
        metrics["decisions"], metrics["stays"] = decisions, stays
        return metrics

    def write(self, metrics: dict) -> None:
        """The run's outputs into the run's folder (:func:`fleet.report.write_run`)."""
        w = self.world
        report.write_run(self.s.out, metrics, w.trails, list(w.metrics.curve), w.fused,
                         w.known_map() if self.s.plot else None, clock=self.s.clock, goals=self.goal_log.rows)
