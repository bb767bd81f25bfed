"""Every message the fleet exchanges over Zenoh, and their key expressions.

Messages are msgpack maps ``{"v": SCHEMA_VERSION, "t": type, ...}``. Cell changes
travel compactly as two byte strings: little-endian uint32 flat indices and uint8
states (never whole maps, except the fused-map snapshot a joining robot fetches).
:func:`decode` enforces size limits and validates every field, raising
:class:`MessageError` on anything malformed, so a receiver can count and drop it;
nothing is ever unpickled.

Key expressions, all under ``fleet/<run>/``:

- ``robot/<id>/tick``    world -> robot: step, sensed and fused cells, teammates
- ``robot/<id>/action``  robot -> world: the move it makes and its map delta
- ``world/map``          queryable: the fused map, for a joining robot
- ``world/members``      queryable: the robots in the run (a :class:`Status`), for ``fleet join``
- ``world/status``       world -> anyone: coverage, step, live robots
- ``world/result``       world -> launcher: final metrics
- ``control``            anyone -> world/robots: stop, kill
- ``alive/robot/<id>``, ``alive/world``  liveliness tokens (and ``alive/live/<pid>``: a live bridge is up)

Distributed training (:mod:`fleet.arena`, :mod:`fleet.trainer`) adds, under the
training run's prefix ``fleet/<run>/``:

- ``train/transition/<arena>``  arena world -> trainer: one (o, s, a, r, o', s') step, and after an
  episode's last step its summary (:class:`EpisodeEnd`). One key for both on purpose: Zenoh keeps
  the order of one key's samples, not across keys (a small sample on one key can overtake a
  large, fragmented one on another).
- ``train/weights/<robot>``     trainer -> robots: versioned actor weights
- ``train/ack``                 trainer -> arenas: the last transition it learned from, per arena
- ``train/control``             trainer -> arenas: stop
- ``alive/trainer``, ``alive/arena/<arena>``  liveliness tokens

and each arena's own world and robots talk under ``fleet/<run>-a<arena>/``:
``robot/<id>/decide`` (world -> robot) and ``robot/<id>/plan`` (robot -> world).

:func:`key` builds them all and :func:`parse_key`, its inverse, splits one into run, kind and id.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import msgpack
import numpy as np

from agents.actor_numpy import weights_digest
from agents.observation import DIRECTION_WEIGHT, ObsSpec
from world.grid import Cell

SCHEMA_VERSION = 1
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_CELLS = 16_000_000  # 4000 x 4000
MAX_ROBOTS = 1024
MAX_SIDE = 4000


class MessageError(ValueError):
    """A message that cannot be accepted; the text says why."""


# ----------------------------------------------------------------------------- keys

def key(run: str, *parts: object) -> str:
    """``fleet/<run>/<parts...>``."""
    return "/".join(["fleet", run, *map(str, parts)])


def check_run_name(run: str) -> str:
    """Run names become key-expression chunks: letters, digits, ``-`` and ``_`` only."""
    if not run or len(run) > 64 or not all(ch.isalnum() or ch in "-_" for ch in run):
        raise ValueError(f"run name must be 1-64 letters, digits, '-' or '_', got {run!r}")
    return run


ID = "<id>"  # where a key's template holds a number: a robot, an arena or a process id
KEY_TEMPLATES: tuple[tuple[str, ...], ...] = (
    ("robot", ID, "tick"), ("robot", ID, "action"), ("robot", ID, "hello"), ("robot", ID, "decide"),
    ("robot", ID, "plan"),
    ("world", "map"), ("world", "members"), ("world", "status"), ("world", "result"),
    ("control",),
    ("alive", "robot", ID), ("alive", "world"), ("alive", "trainer"), ("alive", "arena", ID), ("alive", "live", ID),
    ("train", "transition", ID), ("train", "weights", ID), ("train", "ack"), ("train", "control"),
)
"""Every key the fleet uses, after ``fleet/<run>/``, as :func:`key`'s parts."""


def _kind(template: tuple[str, ...]) -> str:
    """A template's name: its fixed parts, e.g. ``robot/action`` for ``robot/<id>/action``."""
    return "/".join(p for p in template if p != ID)


KINDS: dict[str, tuple[str, ...]] = {_kind(t): t for t in KEY_TEMPLATES}


class ParsedKey(NamedTuple):
    """A key split by :func:`parse_key`: its run, its kind (a name in :data:`KINDS`) and its id, if it has one."""

    run: str
    kind: str
    id: int | None = None

    def key(self) -> str:
        """The key again (:func:`key` of the parts)."""
        return key(self.run, *(self.id if p == ID else p for p in KINDS[self.kind]))


def parse_key(text: str) -> ParsedKey:
    """The inverse of :func:`key` on :data:`KEY_TEMPLATES`; :class:`MessageError` for a key that is not ours.

    Ids are canonical non-negative decimals (``7``, not ``07`` or ``+7``), so that
    ``parse_key(k).key() == k`` for every key accepted.
    """
    parts = text.split("/")
    if len(parts) < 3 or parts[0] != "fleet":
        raise MessageError(f"not a fleet key: {text!r}")
    try:
        run = check_run_name(parts[1])
    except ValueError as exc:
        raise MessageError(f"bad run name in a key: {text!r} ({exc})") from None
    rest = parts[2:]
    for template in KEY_TEMPLATES:
        if len(template) == len(rest) and all(t in (ID, r) for t, r in zip(template, rest, strict=True)):
            ids = [r for t, r in zip(template, rest, strict=True) if t == ID]
            if not all(_canonical_id(v) for v in ids):
                raise MessageError(f"bad id in a key (not a non-negative integer): {text!r}")
            return ParsedKey(run, _kind(template), int(ids[0]) if ids else None)
    raise MessageError(f"not a fleet key: {text!r}")


def key_id(text: str, *kinds: str) -> int:
    """The id of a key of one of ``kinds`` (e.g. ``alive/robot``); :class:`MessageError` for any other key."""
    parsed = parse_key(text)
    if parsed.kind not in kinds or parsed.id is None:
        raise MessageError(f"not a key of {' or '.join(kinds)}: {text!r}")
    return parsed.id


def _canonical_id(text: str) -> bool:
    """Decimal ASCII digits without a leading zero (what ``str`` of a non-negative int writes)."""
    return text.isascii() and text.isdigit() and (text == "0" or text[0] != "0")


# ----------------------------------------------------------------------------- cells

@dataclass(frozen=True)
class Cells:
    """Cell changes: flat indices (uint32) and their states (uint8)."""

    index: np.ndarray
    state: np.ndarray

    @staticmethod
    def empty() -> Cells:
        return Cells(np.zeros(0, np.uint32), np.zeros(0, np.uint8))

    def __len__(self) -> int:
        return int(self.index.size)

    def pack(self) -> list:
        return [self.index.astype("<u4").tobytes(), self.state.astype(np.uint8).tobytes()]

    @staticmethod
    def unpack(obj: object, n_cells: int | None) -> Cells:
        """Cells from ``[index bytes, state bytes]``; ``state`` is a read-only view of the message."""
        if not (isinstance(obj, list) and len(obj) == 2 and type(obj[0]) is bytes and type(obj[1]) is bytes):
            raise MessageError("cells must be [index bytes, state bytes]")
        raw_i, raw_s = obj
        if len(raw_i) != 4 * len(raw_s):
            raise MessageError(f"cells: {len(raw_i)} index bytes do not match {len(raw_s)} state bytes")
        if len(raw_s) > MAX_CELLS:
            raise MessageError(f"cells: {len(raw_s)} cells exceed the limit of {MAX_CELLS}")
        if raw_s.translate(None, _STATES):  # what is left once 0, 1 and 2 are deleted
            raise MessageError("cells: a state is not 0, 1 or 2")
        index = np.frombuffer(raw_i, dtype="<u4")
        if n_cells is not None and index.size and index.max() >= n_cells:
            raise MessageError(f"cells: index {int(index.max())} outside a map of {n_cells} cells")
        return Cells(index.astype(np.int64), np.frombuffer(raw_s, dtype=np.uint8))


_STATES = bytes([0, 1, 2])


# ----------------------------------------------------------------------------- messages

@dataclass(frozen=True)
class Tick:
    """World -> robot: what the robot learned since its last action, and its teammates.

    ``sensed`` is what its sensor saw at its new pose, ``fused`` the cells others
    found (since the last fusion that reached it); ``mates`` and ``claimed`` hold
    teammates' poses and goals (sent only to policies that use them).
    """

    step: int
    seq: int
    robot: int
    shape: tuple[int, int]
    pose: Cell
    sensed: Cells
    fused: Cells
    mates: dict[int, Cell] = field(default_factory=dict)
    claimed: dict[int, Cell] = field(default_factory=dict)
    done: bool = False


@dataclass(frozen=True)
class Action:
    """Robot -> world: the cell the robot moves to (``None``: it stays) and its goal.

    ``seq`` repeats the sequence number of the tick it answers (one action per tick).
    ``delta`` lists the cells its local map gained from its own sensing in that tick:
    the world checks them against what it served and counts any mismatch as rejected.
    """

    seq: int
    robot: int
    move: Cell | None
    goal: Cell | None
    delta: Cells
    decisions: int = 0


@dataclass(frozen=True)
class Hello:
    """Robot -> world, once: a robot process is up and wants a place in the run."""

    robot: int
    policy: str
    uses_shared: bool
    start: Cell | None
    pid: int


@dataclass(frozen=True)
class Status:
    """World -> anyone: progress of the run."""

    step: int
    coverage: float
    distance: float
    alive: list[int]
    elapsed_s: float
    done: bool = False
    reason: str = ""


@dataclass(frozen=True)
class Control:
    """Anyone -> world and robots: ``stop`` the run, or ``kill`` one robot."""

    command: str
    robot: int = -1


@dataclass(frozen=True)
class MapSnapshot:
    """World -> joining robot: the whole fused map (states as uint8 bytes)."""

    shape: tuple[int, int]
    cells: bytes
    step: int


@dataclass(frozen=True)
class Result:
    """World -> launcher: the final metrics (a JSON-like dict)."""

    metrics: dict


@dataclass(frozen=True)
class Decide:
    """Arena world -> robot, training mode: what the robot's map gained; choose a direction now.

    A new ``episode`` number means a fresh episode: the robot starts an empty local map.
    ``done`` ends the robot's training work.
    """

    episode: int
    step: int
    seq: int
    robot: int
    shape: tuple[int, int]
    pose: Cell
    cells: Cells
    obs_size: int
    min_frontier: int
    max_moves: int
    noise: float
    done: bool = False
    direction_weight: float = DIRECTION_WEIGHT  # the action -> frontier rule's weights (agents.observation)
    info_weight: float = 0.0
    obs: str = "pooled"  # the observation kind, size and scales to encode with (agents.observation.ObsSpec)
    obs_scales: tuple[int, ...] = ()


@dataclass(frozen=True)
class Plan:
    """Robot -> arena world: the direction it chose and the path (flat cell indices) it selected."""

    seq: int
    robot: int
    episode: int
    action: float
    path: np.ndarray
    weights_version: int


@dataclass(frozen=True)
class Transition:
    """Arena world -> trainer: one joint step (o, s, a, r, o', s', done) of ``n`` robots, float32 arrays."""

    arena: int
    seq: int
    episode: int
    step: int
    obs: np.ndarray  # (n, obs_dim)
    state: np.ndarray  # (state_dim,)
    actions: np.ndarray  # (n,)
    rewards: np.ndarray  # (n,)
    next_obs: np.ndarray
    next_state: np.ndarray
    done: bool
    versions: list[int]  # the weight version each robot acted with


@dataclass(frozen=True)
class EpisodeEnd:
    """Arena world -> trainer: the summary of one finished training episode."""

    arena: int
    episode: int
    reward: float
    coverage: float
    d98: float | None
    overlap: float
    steps: int
    wall_s: float


@dataclass(frozen=True)
class Weights:
    """Trainer -> robot: one robot's actor, layer by layer (float32), with a version and a SHA-256."""

    version: int
    robot: int
    algo: str
    obs_size: int
    weights: list[np.ndarray]
    biases: list[np.ndarray]
    sha256: str
    obs: str = "pooled"  # the observation the actor takes, with obs_size (agents.observation.ObsSpec)
    obs_scales: tuple[int, ...] = ()


@dataclass(frozen=True)
class Ack:
    """Trainer -> arenas: updates so far and, per arena, the last transition ``seq`` learned from.

    An arena keeps at most a few transitions ahead of its ack (flow control: the
    trainer's queue and the policy lag stay bounded).
    """

    updates: int
    seqs: dict[int, int]


COMMANDS = ("stop", "kill")

# ----------------------------------------------------------------------------- encode

def _cell(c: Cell | None) -> list | None:
    return None if c is None else [int(c[0]), int(c[1])]


def _cells_dict(d: dict[int, Cell]) -> list:
    return [[int(k), int(v[0]), int(v[1])] for k, v in sorted(d.items())]


def encode(msg: object) -> bytes:
    """A message as msgpack bytes."""
    base = {"v": SCHEMA_VERSION}
    if isinstance(msg, Tick):
        body = {"t": "tick", "step": msg.step, "seq": msg.seq, "robot": msg.robot, "shape": list(msg.shape),
                "pose": _cell(msg.pose),
                "sensed": msg.sensed.pack(), "fused": msg.fused.pack(), "mates": _cells_dict(msg.mates),
                "claimed": _cells_dict(msg.claimed), "done": msg.done}
    elif isinstance(msg, Action):
        body = {"t": "action", "seq": msg.seq, "robot": msg.robot, "move": _cell(msg.move),
                "goal": _cell(msg.goal), "delta": msg.delta.pack(), "decisions": msg.decisions}
    elif isinstance(msg, Hello):
        body = {"t": "hello", "robot": msg.robot, "policy": msg.policy, "uses_shared": msg.uses_shared,
                "start": _cell(msg.start), "pid": msg.pid}
    elif isinstance(msg, Status):
        body = {"t": "status", "step": msg.step, "coverage": msg.coverage, "distance": msg.distance,
                "alive": list(msg.alive), "elapsed_s": msg.elapsed_s, "done": msg.done, "reason": msg.reason}
    elif isinstance(msg, Control):
        body = {"t": "control", "command": msg.command, "robot": msg.robot}
    elif isinstance(msg, MapSnapshot):
        body = {"t": "map", "shape": list(msg.shape), "cells": msg.cells, "step": msg.step}
    elif isinstance(msg, Result):
        body = {"t": "result", "metrics": msg.metrics}
    elif isinstance(msg, Decide):
        body = {"t": "decide", "episode": msg.episode, "step": msg.step, "seq": msg.seq, "robot": msg.robot,
                "shape": list(msg.shape), "pose": _cell(msg.pose), "cells": msg.cells.pack(),
                "obs_size": msg.obs_size, "min_frontier": msg.min_frontier, "max_moves": msg.max_moves,
                "noise": msg.noise, "done": msg.done, "direction_weight": msg.direction_weight,
                "info_weight": msg.info_weight, "obs": msg.obs, "obs_scales": [int(s) for s in msg.obs_scales]}
    elif isinstance(msg, Plan):
        body = {"t": "plan", "seq": msg.seq, "robot": msg.robot, "episode": msg.episode, "action": msg.action,
                "path": np.asarray(msg.path, "<u4").tobytes(), "weights_version": msg.weights_version}
    elif isinstance(msg, Transition):
        body = {"t": "transition", "arena": msg.arena, "seq": msg.seq, "episode": msg.episode, "step": msg.step,
                "n": int(msg.obs.shape[0]), "obs_dim": int(msg.obs.shape[1]), "state_dim": int(msg.state.size),
                **{k: _f32(getattr(msg, k)) for k in _TRANSITION_ARRAYS},
                "done": msg.done, "versions": [int(v) for v in msg.versions]}
    elif isinstance(msg, EpisodeEnd):
        body = {"t": "episode", "arena": msg.arena, "episode": msg.episode, "reward": msg.reward,
                "coverage": msg.coverage, "d98": msg.d98, "overlap": msg.overlap, "steps": msg.steps,
                "wall_s": msg.wall_s}
    elif isinstance(msg, Ack):
        body = {"t": "ack", "updates": msg.updates, "seqs": [[int(k), int(v)] for k, v in sorted(msg.seqs.items())]}
    elif isinstance(msg, Weights):
        body = {"t": "weights", "version": msg.version, "robot": msg.robot, "algo": msg.algo,
                "obs_size": msg.obs_size, "obs": msg.obs, "obs_scales": [int(s) for s in msg.obs_scales],
                "sha256": msg.sha256,
                "layers": [[list(w.shape), _f32(w), _f32(b)] for w, b in zip(msg.weights, msg.biases, strict=True)]}
    else:
        raise TypeError(f"not a fleet message: {type(msg).__name__}")
    return msgpack.packb(base | body, use_bin_type=True)


_TRANSITION_ARRAYS = ("obs", "state", "actions", "rewards", "next_obs", "next_state")
MAX_OBS_DIM = 1 << 20
MAX_LAYERS = 16


def _f32(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f4").tobytes()


# ----------------------------------------------------------------------------- decode

def decode(raw: bytes | bytearray | memoryview, expected: type | tuple[type, ...], *, n_cells: int | None = None,
           shape: tuple[int, int] | None = None):
    """Decode and validate a message of type ``expected`` (or of one of several types) or raise :class:`MessageError`.

    ``n_cells`` bounds cell indices; ``shape`` bounds poses. Both come from the
    receiver's own map, never from the message.
    """
    raw = bytes(raw)
    if len(raw) > MAX_MESSAGE_BYTES:
        raise MessageError(f"message of {len(raw)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        obj = msgpack.unpackb(raw, raw=False, strict_map_key=True, max_bin_len=MAX_MESSAGE_BYTES,
                              max_str_len=1 << 20, max_array_len=MAX_ROBOTS * 4, max_map_len=256,
                              max_ext_len=0)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise MessageError(f"not valid msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise MessageError("a message must be a msgpack map")
    if type(obj.get("v")) is not int or obj["v"] != SCHEMA_VERSION:  # not True, not 1.0
        raise MessageError(f"schema version {obj.get('v')!r}, expected {SCHEMA_VERSION}")
    t = obj.get("t")
    if not isinstance(t, str):  # a list or map here is unhashable: checked before the lookup below
        raise MessageError(f"message type must be a string, got {t!r}")
    wanted = {_TYPES[e]: e for e in (expected if isinstance(expected, tuple) else (expected,))}
    if t not in wanted:
        raise MessageError(f"message type {t!r}, expected {' or '.join(map(repr, wanted))}")
    try:
        return _DECODERS[wanted[t]](_Fields(obj), n_cells, shape)
    except (KeyError, TypeError) as exc:
        raise MessageError(f"{t}: bad or missing field ({exc})") from None


class _Fields:
    """Typed access to a decoded map; every getter raises MessageError on a bad value."""

    def __init__(self, obj: dict) -> None:
        self.obj = obj

    def int(self, name: str, lo: int = 0, hi: int = 2**62) -> int:
        v = self.obj[name]
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise MessageError(f"{name} must be an integer in [{lo}, {hi}], got {v!r}")
        return v

    def float(self, name: str, lo: float = -math.inf, hi: float = math.inf) -> float:
        v = self.obj[name]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not lo <= v <= hi:
            raise MessageError(f"{name} must be a finite number in [{lo}, {hi}], got {v!r}")
        return float(v)

    def bool(self, name: str) -> bool:
        v = self.obj[name]
        if not isinstance(v, bool):
            raise MessageError(f"{name} must be a boolean, got {v!r}")
        return v

    def floats(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A float32 array of ``shape`` sent as little-endian bytes; every value finite."""
        v = self.obj[name]
        want = int(np.prod(shape)) * 4
        if not isinstance(v, bytes) or len(v) != want:
            raise MessageError(f"{name} must be {want} bytes of float32 for shape {list(shape)}")
        a = np.frombuffer(v, dtype="<f4").reshape(shape).astype(np.float32)
        if not np.isfinite(a).all():
            raise MessageError(f"{name} holds a NaN or infinite value")
        return a

    def optional_float(self, name: str, lo: float = -math.inf, hi: float = math.inf) -> float | None:
        return None if self.obj[name] is None else self.float(name, lo, hi)

    def str(self, name: str, max_len: int = 64) -> str:
        v = self.obj[name]
        if not isinstance(v, str) or len(v) > max_len:
            raise MessageError(f"{name} must be a string of at most {max_len} characters")
        return v

    def cell(self, name: str, shape: tuple[int, int] | None, optional: bool = False) -> Cell | None:
        return _as_cell(self.obj[name], name, shape, optional)

    def cell_map(self, name: str, shape: tuple[int, int] | None) -> dict[int, Cell]:
        v = self.obj[name]
        if not isinstance(v, list) or len(v) > MAX_ROBOTS:
            raise MessageError(f"{name} must be a list of [id, row, col]")
        out: dict[int, Cell] = {}
        for item in v:
            if not (isinstance(item, list) and len(item) == 3):
                raise MessageError(f"{name} must be a list of [id, row, col]")
            rid = item[0]
            if isinstance(rid, bool) or not isinstance(rid, int) or not 0 <= rid < MAX_ROBOTS:
                raise MessageError(f"{name}: bad robot id {rid!r}")
            out[rid] = _as_cell(item[1:], name, shape, False)
        return out


def _is_int(v: object) -> bool:
    """An integer and not a bool (msgpack's true is Python's True, an int)."""
    return isinstance(v, int) and not isinstance(v, bool)


def _as_cell(v: object, name: str, shape: tuple[int, int] | None, optional: bool) -> Cell | None:
    if v is None and optional:
        return None
    if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, int) and not isinstance(x, bool) for x in v)):
        raise MessageError(f"{name} must be [row, col] integers, got {v!r}")
    r, c = v
    hi = shape or (MAX_SIDE, MAX_SIDE)
    if not (0 <= r < hi[0] and 0 <= c < hi[1]):
        raise MessageError(f"{name} {v} lies outside the map")
    return r, c


def _shape(f: _Fields, expected: tuple[int, int] | None) -> tuple[int, int]:
    s = f.obj["shape"]
    if not (isinstance(s, list) and len(s) == 2 and all(_is_int(x) and 1 <= x <= MAX_SIDE for x in s)):
        raise MessageError(f"shape must be [rows, cols] within {MAX_SIDE}, got {s!r}")
    if expected is not None and tuple(s) != tuple(expected):
        raise MessageError(f"map shape {s} differs from the expected {list(expected)}")
    return s[0], s[1]


def _tick(f: _Fields, n_cells, shape) -> Tick:
    shape = _shape(f, shape)
    n_cells = shape[0] * shape[1]
    return Tick(f.int("step"), f.int("seq"), f.int("robot", 0, MAX_ROBOTS - 1), shape, f.cell("pose", shape),
                Cells.unpack(f.obj["sensed"], n_cells), Cells.unpack(f.obj["fused"], n_cells),
                f.cell_map("mates", shape), f.cell_map("claimed", shape), f.bool("done"))


def _action(f: _Fields, n_cells, shape) -> Action:
    return Action(f.int("seq"), f.int("robot", 0, MAX_ROBOTS - 1), f.cell("move", shape, True),
                  f.cell("goal", shape, True), Cells.unpack(f.obj["delta"], n_cells), f.int("decisions"))


def _hello(f: _Fields, n_cells, shape) -> Hello:
    return Hello(f.int("robot", 0, MAX_ROBOTS - 1), f.str("policy"), f.bool("uses_shared"),
                 f.cell("start", shape, True), f.int("pid", 0, 2**31))


def _status(f: _Fields, n_cells, shape) -> Status:
    alive = f.obj["alive"]
    if not (isinstance(alive, list) and len(alive) <= MAX_ROBOTS
            and all(_is_int(a) and 0 <= a < MAX_ROBOTS for a in alive)):
        raise MessageError(f"alive must be a list of robot ids in [0, {MAX_ROBOTS})")
    return Status(f.int("step"), f.float("coverage", 0.0, 1.0), f.float("distance", 0.0), alive,
                  f.float("elapsed_s", 0.0), f.bool("done"), f.str("reason"))


def _control(f: _Fields, n_cells, shape) -> Control:
    command = f.str("command")
    if command not in COMMANDS:
        raise MessageError(f"unknown command {command!r}")
    return Control(command, f.int("robot", -1, MAX_ROBOTS - 1))


def _map(f: _Fields, n_cells, shape) -> MapSnapshot:
    s = _shape(f, shape)
    cells = f.obj["cells"]
    if not isinstance(cells, bytes) or len(cells) != s[0] * s[1]:
        raise MessageError("map cells must be rows*cols bytes")
    if cells and max(cells) > 2:
        raise MessageError("map: a state is not 0, 1 or 2")
    return MapSnapshot(s, cells, f.int("step"))


def _result(f: _Fields, n_cells, shape) -> Result:
    m = f.obj["metrics"]
    if not isinstance(m, dict):
        raise MessageError("metrics must be a map")
    return Result(m)


def _obs(f: _Fields) -> dict:
    """The ``obs`` and ``obs_scales`` fields, checked with ``obs_size``; absent (an older sender) means pooled."""
    kind, scales = f.obj.get("obs", "pooled"), f.obj.get("obs_scales", [])
    if not (isinstance(scales, list) and all(isinstance(v, int) and not isinstance(v, bool) for v in scales)):
        raise MessageError(f"obs_scales must be a list of integers, got {scales!r}")
    try:
        ObsSpec(kind, f.int("obs_size", 1, 1024), tuple(scales))
    except ValueError as exc:
        raise MessageError(str(exc)) from None
    return {"obs": kind, "obs_scales": tuple(scales)}


def _decide(f: _Fields, n_cells, shape) -> Decide:
    shape = _shape(f, shape)
    return Decide(f.int("episode"), f.int("step"), f.int("seq"), f.int("robot", 0, MAX_ROBOTS - 1), shape,
                  f.cell("pose", shape), Cells.unpack(f.obj["cells"], shape[0] * shape[1]),
                  f.int("obs_size", 1, 1024), f.int("min_frontier", 1, 1 << 20), f.int("max_moves", 1, 1 << 20),
                  f.float("noise", 0.0, 100.0), f.bool("done"), f.float("direction_weight", 0.0, 1e6),
                  f.float("info_weight", 0.0, 1e6), **_obs(f))


def _plan(f: _Fields, n_cells, shape) -> Plan:
    raw = f.obj["path"]
    if not isinstance(raw, bytes) or len(raw) % 4 or len(raw) // 4 > 1 << 20:
        raise MessageError("path must be uint32 flat indices (at most 2^20)")
    path = np.frombuffer(raw, dtype="<u4").astype(np.int64)
    if n_cells is not None and path.size and path.max() >= n_cells:
        raise MessageError(f"path: index {int(path.max())} outside a map of {n_cells} cells")
    return Plan(f.int("seq"), f.int("robot", 0, MAX_ROBOTS - 1), f.int("episode"),
                f.float("action", -math.pi - 1e-6, math.pi + 1e-6), path, f.int("weights_version", -1))


def _transition(f: _Fields, n_cells, shape) -> Transition:
    n, obs_dim, state_dim = f.int("n", 1, MAX_ROBOTS), f.int("obs_dim", 1, MAX_OBS_DIM), f.int("state_dim", 1,
                                                                                               MAX_OBS_DIM)
    shapes = {"obs": (n, obs_dim), "next_obs": (n, obs_dim), "state": (state_dim,), "next_state": (state_dim,),
              "actions": (n,), "rewards": (n,)}
    arrays = {k: f.floats(k, shapes[k]) for k in _TRANSITION_ARRAYS}
    versions = f.obj["versions"]
    if not (isinstance(versions, list) and len(versions) == n
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= -1 for v in versions)):
        raise MessageError("versions must be one weight version (>= -1) per robot")
    return Transition(f.int("arena", 0, 2**31), f.int("seq"), f.int("episode"), f.int("step"), arrays["obs"],
                      arrays["state"], arrays["actions"], arrays["rewards"], arrays["next_obs"],
                      arrays["next_state"], f.bool("done"), versions)


def _episode(f: _Fields, n_cells, shape) -> EpisodeEnd:
    return EpisodeEnd(f.int("arena", 0, 2**31), f.int("episode"), f.float("reward"), f.float("coverage", 0.0, 1.0),
                      f.optional_float("d98", 0.0), f.float("overlap", 0.0), f.int("steps"), f.float("wall_s", 0.0))


def _weights(f: _Fields, n_cells, shape) -> Weights:
    layers = f.obj["layers"]
    if not (isinstance(layers, list) and 1 <= len(layers) <= MAX_LAYERS):
        raise MessageError(f"layers must be a list of 1 to {MAX_LAYERS} [shape, weight, bias]")
    weights, biases = [], []
    for i, layer in enumerate(layers):
        if not (isinstance(layer, list) and len(layer) == 3 and isinstance(layer[0], list) and len(layer[0]) == 2):
            raise MessageError(f"layer {i} must be [[rows, cols], weight bytes, bias bytes]")
        rows, cols = layer[0]
        if not all(isinstance(x, int) and not isinstance(x, bool) and 1 <= x <= MAX_OBS_DIM for x in (rows, cols)):
            raise MessageError(f"layer {i}: bad shape {layer[0]!r}")
        lf = _Fields({"w": layer[1], "b": layer[2]})
        weights.append(lf.floats("w", (rows, cols)))
        biases.append(lf.floats("b", (rows,)))
    digest = f.str("sha256")
    arrays = [a for i in range(len(weights)) for a in (biases[i], weights[i])]
    if weights_digest(arrays) != digest:
        raise MessageError("weights do not match their sha256 (corrupt or tampered)")
    return Weights(f.int("version"), f.int("robot", 0, MAX_ROBOTS - 1), f.str("algo"), f.int("obs_size", 1, 1024),
                   weights, biases, digest, **_obs(f))


def _ack(f: _Fields, n_cells, shape) -> Ack:
    seqs = f.obj["seqs"]
    if not (isinstance(seqs, list) and all(isinstance(x, list) and len(x) == 2 and all(
            isinstance(v, int) and not isinstance(v, bool) and v >= -1 for v in x) for x in seqs)):
        raise MessageError("seqs must be a list of [arena, seq]")
    return Ack(f.int("updates"), {a: s for a, s in seqs})


def weights_message(version: int, robot: int, algo: str, obs_size: int, weights: list[np.ndarray],
                    biases: list[np.ndarray], obs: str = "pooled", obs_scales: tuple[int, ...] = ()) -> Weights:
    """A :class:`Weights` message with its SHA-256 computed (the order :func:`decode` checks)."""
    weights = [np.asarray(w, np.float32) for w in weights]
    biases = [np.asarray(b, np.float32) for b in biases]
    arrays = [a for i in range(len(weights)) for a in (biases[i], weights[i])]
    return Weights(version, robot, algo, obs_size, weights, biases, weights_digest(arrays), obs, tuple(obs_scales))


_TYPES = {Tick: "tick", Action: "action", Hello: "hello", Status: "status", Control: "control",
          MapSnapshot: "map", Result: "result", Decide: "decide", Plan: "plan", Transition: "transition",
          EpisodeEnd: "episode", Weights: "weights", Ack: "ack"}
_DECODERS = {Tick: _tick, Action: _action, Hello: _hello, Status: _status, Control: _control, MapSnapshot: _map,
             Result: _result, Decide: _decide, Plan: _plan, Transition: _transition, EpisodeEnd: _episode,
             Weights: _weights, Ack: _ack}
