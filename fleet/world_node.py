"""The world-simulator process: owns the ground truth, serves sensing, fuses maps, keeps score.

Robots talk to it only through Zenoh messages (:mod:`fleet.messages`). Each robot
sends an :class:`~fleet.messages.Action` (one move and its goal); the world checks
that the move is one legal 8-connected step (no driving through walls), moves the
robot, senses at its new pose, and answers with a :class:`~fleet.messages.Tick`
holding what the robot's map gained: its own sensing and the fused cells of the others.

Two clocks:

- ``lockstep``: one world step when every live robot has acted, exactly as the
  in-process explorer (same map, seed and policy give the same trajectories and
  metrics). Robots whose policy reads teammates' goals act one after another in id
  order, each seeing the goals claimed before it; others act in parallel.
- ``realtime``: every robot moves at its own pace; the world answers each action at
  once and fuses maps every ``fusion_period`` world ticks of ``tick_s`` seconds.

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
import json
import logging
import secrets
import signal
import sys
import threading
import time
import zipfile
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.explore import default_max_steps
from fleet import messages as msg
from fleet import report
from fleet.options import settings_from
from fleet.rosbag import BagError, WorldRecorder, next_bag, open_map
from fleet.settings import WorldSettings, add_world_arguments
from fleet.transport import Item, Node, config_from_args
from world.grid import Cell, is_valid_move
from world.maps import MapError, random_starts
from world.sim import InvalidMove, World

log = logging.getLogger(__name__)


@dataclass
class Member:
    """A robot process as the world sees it."""

    robot: int
    index: int
    policy: str
    uses_shared: bool
    pid: int
    tick_key: str
    served: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    # Sequence number of the last tick sent; the robot answers it once. It starts at a random
    # value so that a third party cannot blindly inject an action that would be accepted.
    seq: int = field(default_factory=lambda: secrets.randbits(48))
    acted: bool = True
    last_action: msg.Action | None = None


def _within(cells: np.ndarray, served: np.ndarray) -> bool:
    """Whether every cell index in ``cells`` is in ``served`` (sorted): a search, not a set operation."""
    if not cells.size:
        return True
    if not served.size:
        return False
    pos = np.minimum(np.searchsorted(served, cells), served.size - 1)
    return bool((served[pos] == cells).all())


class WorldNode:
    """Runs one exploration for the robot processes that connect to it."""

    def __init__(self, settings: WorldSettings, node: Node) -> None:
        if settings.clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be lockstep or realtime, got {settings.clock!r}")
        self.s = settings
        self.node = node
        self.truth = open_map(settings.map, keep_largest=settings.keep_largest)
        self.n_cells = self.truth.cells.size
        self.rng = np.random.default_rng(settings.seed)
        self.starts = settings.starts or random_starts(self.truth, settings.robots, self.rng)
        if len(self.starts) != settings.robots:
            raise MapError(f"{len(self.starts)} start cells for {settings.robots} robots")
        self.members: dict[int, Member] = {}
        self.by_index: dict[int, Member] = {}
        self.pending_joins: list[msg.Hello] = []
        self.tokens: set[int] = set()  # robot ids whose liveliness token is alive
        self.actions: dict[int, msg.Action] = {}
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
        self.saved_step = 0
        self.saved_at = -float("inf")  # monotonic time of the last state save
        self.save_cost_s = 0.0  # how long the last save held up the run (copying its arrays)
        self._saver: threading.Thread | None = None
        self.early_hellos = 0  # hellos that came before their robot's liveliness token (ignored)
        self.max_steps = settings.max_steps
        self.last_move = 0.0  # real time: when a robot last moved (a fleet that stopped moving is done)
        # Lock-step: the step in flight. The action subscription's thread and the main loop both advance
        # it, under the lock.
        self.lock = threading.RLock()
        self.stepping = False
        self.answering = False  # real time: actions are answered on their subscription's thread
        self.end_reason = ""
        self.ordered = False
        self.to_ask: list[int] = []
        self.awaited: set[int] = set()
        self.applied: set[int] = set()
        self.moved = False
        self.deadline = 0.0
        self.recorder: WorldRecorder | None = None
        self.bag: dict = {}  # the bag's summary (or why it failed) for the results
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

    # ------------------------------------------------------------------ messages

    def _snapshot(self) -> bytes:
        with self.lock:  # queries come on Zenoh's threads
            w = self.world
            if w is None:
                raise RuntimeError("the run has not started yet")
            return msg.encode(msg.MapSnapshot(w.shape, w.fused.tobytes(), w.steps))

    def _members(self) -> bytes:
        """Every robot id ever in the run (for ``fleet join`` to pick a new one)."""
        with self.lock:
            ids = sorted(set(self.members) | {h.robot for h in self.pending_joins})
            w = self.world
            return msg.encode(msg.Status(w.steps if w else 0, w.coverage if w else 0.0,
                                         w.metrics.total_distance if w else 0.0, ids, time.monotonic() - self.t0))

    def pump(self, timeout: float, after_each: Callable[[], None] | None = None) -> None:
        """Wait up to ``timeout`` seconds for a message, then handle everything queued.

        ``after_each`` runs after every message (the real-time clock answers each action at once).
        """
        item = self.node.inbox.get(timeout=max(timeout, 0.0))
        while item is not None:
            with self.lock:
                self._handle(item)
                if after_each is not None:
                    after_each()
            item = self.node.inbox.get(timeout=0)

    def _handle(self, item: Item) -> None:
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
        if hello.robot in self.members or any(h.robot == hello.robot for h in self.pending_joins):
            return  # robots repeat their hello until the first tick
        if hello.robot not in self.tokens:
            # A robot declares its liveliness token before it says hello and repeats the hello
            # until its first tick, so a hello without a token is early (the token's news is
            # still on its way: not an error) or not from a robot process. Either way: not yet.
            self.early_hellos += 1
            return
        if hello.start is not None and self.truth.cells[hello.start] != 0:
            raise msg.MessageError("hello with a start cell that is not free", msg.ErrorCode.ILLEGAL_MOVE)
        self.pending_joins.append(hello)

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
        if not _within(a.delta.index, m.served):
            self.rejected["action: delta holds cells the world never served"] += 1
        m.last_action = a
        self.actions[a.robot] = a

    def _on_liveliness(self, item: Item) -> None:
        try:
            rid = msg.key_id(item.key, "alive/robot")
        except msg.MessageError:
            rid = -1
        if item.alive:
            self.tokens.add(rid)
        else:
            self.tokens.discard(rid)
            self.pending_joins = [h for h in self.pending_joins if h.robot != rid]
        m = self.members.get(rid)
        if item.alive or m is None or self.world is None or not self.world.alive[m.index]:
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

    # ------------------------------------------------------------------ persistence

    @property
    def state_path(self) -> Path:
        return self.s.out / "world_state.npz"

    def save_state(self) -> None:
        """Write the run's state (maps, poses, metrics, members, events) atomically, as plain arrays + JSON.

        The arrays are copied here and written by a background thread, so the loop that
        answers robots is not held up by the file (tens of ms for 32 robots on 1000x1000).
        """
        t0 = time.monotonic()
        w = self.world
        meta = {"format": "fleet-world-state-v1", "map_shape": list(w.shape), "seed": self.s.seed,
                "max_steps": self.max_steps, "events": self.events, "rejected": dict(self.rejected),
                "sent": self.sent, "received": self.received, "wall_s": self.wall_before + time.monotonic()
                - self.t_start, "members": [{"robot": m.robot, "index": m.index, "policy": m.policy,
                                             "uses_shared": m.uses_shared, "pid": m.pid}
                                            for m in self.members.values()]}
        arrays = {k: np.array(v, copy=True) for k, v in w.state().items()}
        self.s.out.mkdir(parents=True, exist_ok=True)
        self.wait_saved()
        self._saver = threading.Thread(target=self._write_state, args=(meta, arrays), name="state-saver", daemon=True)
        self._saver.start()
        self.saved_step = w.steps
        self.saved_at = time.monotonic()
        self.save_cost_s = self.saved_at - t0

    def _write_state(self, meta: dict, arrays: dict[str, np.ndarray]) -> None:
        tmp = self.state_path.with_name("world_state.tmp.npz")
        with tmp.open("wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
        tmp.replace(self.state_path)

    def wait_saved(self) -> None:
        """Until the last state save is on disk."""
        if self._saver is not None:
            self._saver.join()
            self._saver = None

    def load_state(self, path: Path) -> None:
        """Continue from a saved state: the world, its members, its events and counters."""
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            meta = json.loads(str(arrays.pop("meta")))
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            raise MapError(f"{path}: not a readable world state ({type(exc).__name__}: {exc})") from None
        if meta.get("format") != "fleet-world-state-v1" or tuple(meta["map_shape"]) != self.truth.shape:
            raise MapError(f"{path}: not a world state for this map {self.truth.shape}")
        try:
            self.world = World.restore(self.truth, arrays, self.s.world_config(), track_changes=True)
        except (KeyError, ValueError) as exc:
            raise MapError(f"{path}: inconsistent world state ({exc})") from None
        for d in meta["members"]:
            self._admit(msg.Hello(d["robot"], d["policy"], d["uses_shared"], None, d["pid"]), d["index"])
        self.events, self.rejected = meta["events"], Counter(meta["rejected"])
        self.sent, self.received, self.wall_before = meta["sent"], meta["received"], meta["wall_s"]
        self.max_steps = meta["max_steps"]
        self.saved_step = self.world.steps
        self._event("world restarted", -1)
        self.start_recording()

    def await_members(self) -> None:
        """After a restart: robots whose liveliness token does not come back in time are gone."""
        deadline = time.monotonic() + self.s.rejoin_grace_s
        while time.monotonic() < deadline and not all(m.robot in self.tokens for m in self.live()):
            self.pump(0.05)
        for m in self.live():
            if m.robot not in self.tokens:
                self.world.remove(m.index)
                self._event("died", m.robot)

    def maybe_save(self) -> None:
        """Save every ``state_every`` steps, at most once per ``state_interval_s``, and never more than 5%
        of the time: the copy is taken while robots wait (tens of ms for 32 robots on 1000x1000), and a
        fast lock-step run would otherwise spend a sixth of its time saving."""
        gap = max(self.s.state_interval_s, 20 * self.save_cost_s)
        if (self.s.state_every and self.world.steps - self.saved_step >= self.s.state_every
                and time.monotonic() - self.saved_at >= gap):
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
        """The step just completed into the bag, if recording; a failure stops the recording, not the run."""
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

    # ------------------------------------------------------------------ membership

    def wait_for_robots(self) -> None:
        """Block until the first ``robots`` robot processes said hello, then create the world."""
        deadline = time.monotonic() + self.s.startup_timeout_s
        wanted = set(range(self.s.robots))
        while not wanted <= {h.robot for h in self.pending_joins}:
            if time.monotonic() > deadline:
                have = sorted(h.robot for h in self.pending_joins)
                raise TimeoutError(f"only robots {have} of {sorted(wanted)} came up within "
                                   f"{self.s.startup_timeout_s:.0f} s")
            if self.stop_reason:
                raise KeyboardInterrupt
            self.pump(0.1)
        hellos = sorted((h for h in self.pending_joins if h.robot in wanted), key=lambda h: h.robot)
        self.pending_joins = [h for h in self.pending_joins if h.robot not in wanted]
        starts = [h.start or self.starts[h.robot] for h in hellos]
        self.world = World(self.truth, starts, self.s.world_config(), track_changes=True)
        for i, h in enumerate(hellos):
            self._admit(h, i)
        self.max_steps = self.s.max_steps or default_max_steps(self.world)
        self.start_recording()

    def _admit(self, h: msg.Hello, index: int) -> None:
        m = Member(h.robot, index, h.policy, h.uses_shared, h.pid, msg.key(self.s.run, "robot", h.robot, "tick"))
        self.members[h.robot] = m
        self.by_index[index] = m

    def admit_joiners(self) -> None:
        """Robots that said hello after the start join here, between steps."""
        w = self.world
        for h in self.pending_joins:
            start = h.start
            if start is None or w.truth.cells[start] != 0:
                free = np.flatnonzero(w.truth.free.ravel())
                start = divmod(int(self.rng.choice(free)), w.shape[1])
            self._admit(h, w.add_robot(start))
            self._event("joined", h.robot)
            self.send_tick(self.members[h.robot])
        self.pending_joins = []

    def live(self) -> list[Member]:
        return [self.by_index[i] for i in np.flatnonzero(self.world.alive)]

    # ------------------------------------------------------------------ ticks

    def send_tick(self, m: Member, done: bool = False) -> None:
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
        now = time.monotonic()
        if not force and now - self.last_status < 0.2:
            return
        self.last_status = now
        w = self.world
        st = msg.Status(w.steps, w.coverage, w.metrics.total_distance, [m.robot for m in self.live()],
                        now - self.t0, done, reason)
        self.node.put(msg.key(self.s.run, "world", "status"), st)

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

    # ------------------------------------------------------------------ clocks

    def run_lockstep(self) -> str:
        """One world step when every live robot has acted; why the run ended.

        Actions are taken on their subscription's thread as they arrive (:meth:`_action_direct`):
        the step that the last action completes ends, and the next one starts, right there,
        without waking this thread. This loop handles everything else (deaths, joins, stop)
        and the action timeout; both hold ``self.lock`` while they touch the run.
        """
        with self.lock:
            self._begin_step()
        while not self.end_reason:
            self.pump(0.05)
            with self.lock:
                self._advance()
        return self.end_reason

    def _action_direct(self, item: Item) -> bool:
        """An action on its subscription's thread: taken at once while a clock runs, else queued."""
        with self.lock:
            if self.answering:  # real time: move the robot and send its next tick now
                self._handle(item)
                self._answer_actions()
                return True
            if not self.stepping:
                return False
            self._handle(item)
            self._advance()
            if self.end_reason:
                self.node.inbox.push(Item("wake", ""))  # the loop returns the reason
        return True

    def _begin_step(self) -> None:
        """Start a step: admit joiners and send the ticks (all at once, or the first of an ordered round)."""
        if reason := self.finished():
            self.end_reason = reason
            return
        self.admit_joiners()
        live = self.live()
        self.actions, self.applied, self.moved = {}, set(), False
        # Robots whose policy reads teammates' goals act one after another in id order, each seeing
        # the goals claimed before it; the others act in parallel.
        self.ordered = any(m.uses_shared for m in live)
        self.to_ask = [m.robot for m in live]
        self.awaited = set()
        self.stepping = True
        self._ask(self.to_ask[:1] if self.ordered else self.to_ask)

    def _ask(self, robots: list[int]) -> None:
        self.to_ask = [r for r in self.to_ask if r not in robots]
        self.awaited |= set(robots)
        self.deadline = time.monotonic() + self.s.action_timeout_s
        self.send_ticks([self.members[r] for r in robots])

    def _advance(self) -> None:
        """Move robots whose actions came; when nobody is awaited any more, end the step and start the next.

        In parallel mode each robot moves as soon as its action comes: a move changes only its
        own robot's pose, map and counts, so the step ends exactly as if the moves were made in
        id order after the last action, while the world works as the others decide.
        """
        if not self.stepping:
            return
        w = self.world
        if not self.ordered:
            for rid, a in self.actions.items():
                m = self.members[rid]
                if rid not in self.applied and w.alive[m.index]:
                    self.applied.add(rid)
                    self.moved |= self.apply(m, a.move)
        waiting = [r for r in self.awaited if r not in self.actions and w.alive[self.members[r].index]]
        if waiting and not self.stop_reason:
            if time.monotonic() <= self.deadline:
                return
            self.rejected["timeout: no action within the limit"] += len(waiting)
        if self.ordered and self.to_ask and not self.stop_reason:
            self._ask(self.to_ask[:1])
            return
        if self.ordered:
            for m in sorted(self.live(), key=lambda m: m.index):
                a = self.actions.get(m.robot)
                self.moved |= self.apply(m, a.move if a else None)
        self.stepping = False
        if not self.moved:
            if self.pending_joins:
                self._begin_step()
            else:
                self.end_reason = self.finished() or "no_reachable_frontier"
            return
        w.end_step()
        self._begin_step()  # the next ticks first: saving, status and the bag can wait while the robots decide
        self.maybe_save()
        self.status()
        self.record()

    def run_realtime(self) -> str:
        """Every robot at its own pace: each action is answered at once on its subscription's thread
        (:meth:`_action_direct`); this loop fuses maps every ``tick_s`` and handles everything else."""
        w = self.world
        with self.lock:
            self.send_ticks(self.live())
            self.answering = True
        next_step = time.monotonic() + self.s.tick_s
        self.last_move = time.monotonic()
        while True:
            with self.lock:
                if reason := self.finished():
                    return reason
            self.pump(max(0.0, next_step - time.monotonic()), self._answer_actions)
            if time.monotonic() < next_step:
                continue
            next_step += self.s.tick_s
            with self.lock:
                w.end_step()
                self.maybe_save()
                self.admit_joiners()
                self.status()
                self.record()
                idle = all(m.last_action is not None and m.last_action.move is None for m in self.live())
                quiet_s = time.monotonic() - self.last_move
                if idle and quiet_s > max(1.0, 20 * self.s.tick_s) and not self.pending_joins:
                    return "no_reachable_frontier"

    def _answer_actions(self) -> None:
        """Real time: move each robot that acted and send it its next tick, at once."""
        while self.actions:
            rid, a = self.actions.popitem()
            m = self.members[rid]
            if not self.world.alive[m.index]:
                continue
            if self.apply(m, a.move):
                self.last_move = time.monotonic()
            self.send_tick(m)

    # ------------------------------------------------------------------ results

    def results(self, reason: str) -> dict:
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
                        "rejected_total": sum(self.rejected.values()), "early_hellos": self.early_hellos,
                        "inbox_dropped": self.node.inbox.dropped,
                        "messages_sent": self.sent, "messages_received": self.received})
        if self.bag:
            metrics["rosbag"] = dict(self.bag)
        decisions = 0
        for r in metrics["robots"]:
            m = self.by_index[r["id"]]
            r.update({"robot": m.robot, "pid": m.pid, "policy": m.policy, "alive": bool(w.alive[m.index]),
                      "decisions": m.last_action.decisions if m.last_action else 0})
            decisions += r["decisions"]
        metrics["decisions"] = decisions
        return metrics

    def write(self, metrics: dict) -> None:
        out = self.s.out
        out.mkdir(parents=True, exist_ok=True)
        report.write_metrics(out, metrics)
        report.write_trajectories(out, self.world.trails)
        report.write_curve(out, list(self.world.metrics.curve))
        report.write_fused_map(out, self.world.fused)
        if self.s.plot:
            title = (f"{self.truth.name}, {metrics['policy']}, {self.world.n} robots ({self.s.clock}): coverage "
                     f"{metrics['coverage']:.1%}, D={metrics['distance']:.0f}, S_o={metrics['overlap']:.1%}")
            report.plot_map(out / "map.png", self.world.known_map(), self.world.trails, title)
            report.plot_curves(out / "coverage.png", {metrics["policy"]: list(self.world.metrics.curve)}, title)

    def run(self) -> dict:
        """The whole run: wait for robots, explore, tell everyone, write and publish results."""
        try:
            if self.s.resume is not None:
                self.load_state(self.s.resume)
                self.t_start = time.monotonic()
                self.await_members()
            else:
                self.wait_for_robots()
        except KeyboardInterrupt:
            metrics = {"reason": "stopped", "completed": False, "coverage": 0.0, "steps": 0, "robots": [],
                       "events": self.events, "rejected": dict(self.rejected), "note": "stopped before every "
                       f"robot came up ({len(self.pending_joins)} of {self.s.robots})"}
            self.s.out.mkdir(parents=True, exist_ok=True)
            report.write_metrics(self.s.out, metrics)
            self.node.put(msg.key(self.s.run, "world", "result"), msg.Result(metrics), must_arrive=True)
            return metrics
        if self.s.resume is None:
            self.t_start = time.monotonic()
        try:
            reason = self.run_lockstep() if self.s.clock == "lockstep" else self.run_realtime()
        except KeyboardInterrupt:
            reason = "interrupted"
        with self.lock:
            self.stepping = self.answering = False  # no action is taken on its subscription's thread now
        w = self.world
        w.flush()  # realtime: moves since the last world step are in no fused map yet
        if not w.metrics.curve or w.metrics.curve[-1][1:] != (w.metrics.total_distance, w.coverage):
            w.metrics.record(w.steps)  # realtime: moves since the last world step count too
        self.status(force=True, done=True, reason=reason)
        self.send_ticks(self.live(), done=True)
        self.node.put(msg.key(self.s.run, "control"), msg.Control("stop"), must_arrive=True)
        self.stop_recording()
        metrics = self.results(reason)
        self.wait_saved()
        self.write(metrics)
        self.node.put(msg.key(self.s.run, "world", "result"), msg.Result(report._jsonable(metrics)), must_arrive=True)
        return metrics


def check_bag_path(out: Path) -> None:
    """Refuse a bag folder that exists or has no parent folder, before the run starts."""
    if out.exists():
        raise BagError(f"--rosbag {out}: already exists (a bag is written as a new folder)")
    if not out.parent.is_dir():
        raise BagError(f"--rosbag {out}: its folder {out.parent} does not exist")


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
    world: WorldNode | None = None
    try:
        world = WorldNode(world_settings(args), node)
        if world.s.rosbag is not None:
            signal.signal(signal.SIGTERM, world.terminate)
        metrics = world.run()
    except (MapError, TimeoutError, ValueError) as exc:
        log.error(f"fleet world: error: {exc}")
        return 2
    finally:
        if world is not None:
            world.stop_recording()  # an error or Ctrl-C half-way: what was recorded stays readable
        time.sleep(0.2)  # let the last puts leave before the session closes
        node.close()
    return 0 if metrics.get("reason") in ("coverage", "no_reachable_frontier") else 1


if __name__ == "__main__":
    from fleet.options import setup_logging

    setup_logging()
    sys.exit(main())
