"""Every message the fleet exchanges over Zenoh, and their key expressions.

Messages are msgpack maps ``{"v": SCHEMA_VERSION, "t": type, ...}``. Cell changes
travel compactly as two byte strings: little-endian uint32 flat indices and uint8
states (never whole maps, except the fused-map snapshot a joining robot fetches).
:func:`decode` enforces size limits and validates every field, raising
:class:`MessageError` (with an :class:`ErrorCode`) on anything malformed, so a receiver
can count and drop it; nothing is ever unpickled.

Each message is defined once, as a :mod:`msgspec` ``Struct``: its fields, their types
and bounds (``Annotated[int, Meta(ge=0)]``: an int, never a bool), and its tag ``t``.
msgspec encodes it and decodes and validates it in C; what a type cannot say (cells
inside the receiver's map, array lengths that follow other fields, a checksum) is the
message's own ``_check``, and a message's arrays travel as little-endian bytes (its
``__post_init__`` gives them their dtype and shape).

Key expressions, all under ``fleet/<run>/``:

- ``robot/<id>/tick``    world -> robot: step, sensed and fused cells, teammates
- ``robot/<id>/action``  robot -> world: the move it makes and its map delta
- ``world/map``          queryable: the fused map, for a joining robot
- ``world/members``      queryable: the robots in the run (a :class:`Status`), for ``fleet join``
- ``world/status``       world -> anyone: coverage, step, live robots
- ``world/view``         world -> watchers (dashboard, Foxglove bridge): map changes, poses, trails, goals, at
  most ten a second and only while someone subscribes (:class:`View`)
- ``world/result``       world -> launcher: final metrics
- ``control``            anyone -> world/robots: stop, kill
- ``alive/robot/<id>``, ``alive/world``  liveliness tokens (and ``alive/live/<pid>``: a live bridge is up)

Distributed training (:mod:`fleet.arena`, :mod:`fleet.trainer`) adds, under the
training run's prefix ``fleet/<run>/``:

- ``train/transition/<arena>``  arena world -> trainer: one (o, s, a, r, o', s') step, and after an
  episode's last step its summary (:class:`EpisodeEnd`). One key for both on purpose: Zenoh keeps
  the order of one key's samples, not across keys (a small sample on one key can overtake a
  large, fragmented one on another).
  With ``--algo scorer`` the steps travel in blocks (:class:`ScorerTransitions`) on the same key.
- ``train/weights/<robot>``     trainer -> robots: versioned actor weights (:class:`ScorerWeights` for the scorer)
- ``train/ack``                 trainer -> arenas: the last transition it learned from, per arena
- ``train/control``             trainer -> arenas: stop
- ``alive/trainer``, ``alive/arena/<arena>``  liveliness tokens

and each arena's own world and robots talk under ``fleet/<run>-a<arena>/``:
``robot/<id>/decide`` (world -> robot) and ``robot/<id>/plan`` (robot -> world).

:func:`key` builds them all and :func:`parse_key`, its inverse, splits one into run, kind and id.
"""

from __future__ import annotations

import enum
import math
from typing import Annotated, Any, NamedTuple

import msgspec
import numpy as np
from msgspec import Meta, field

from agents.actor_numpy import weights_digest
from agents.observation import DIRECTION_WEIGHT, ObsSpec
from agents.scorer_numpy import PARAMS as SCORER_PARAMS
from agents.scorer_numpy import param_shapes as scorer_param_shapes

SCHEMA_VERSION = 2  # 2: teammates, claims and acks are msgpack maps (1: lists of [id, ...] pairs)
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_CELLS = 16_000_000  # 4000 x 4000
MAX_ROBOTS = 1024
MAX_SIDE = 4000


class ErrorCode(enum.Enum):
    """Why a message was refused: what receivers count (the value is a short label for their counters)."""

    TOO_LARGE = "too large"  # over MAX_MESSAGE_BYTES, before any parsing
    NOT_MSGPACK = "not msgpack"  # malformed, truncated or too deeply nested
    NOT_A_MAP = "not a map"
    BAD_VERSION = "bad schema version"  # missing, not an int, or not SCHEMA_VERSION
    UNKNOWN_TYPE = "unknown type"  # ``t`` missing, not a string, or no fleet message
    WRONG_TYPE = "wrong type"  # a fleet message, not one this receiver expects here
    BAD_FIELD = "bad field"  # missing, mistyped, out of its range, or inconsistent with other fields
    OUT_OF_BOUNDS = "out of bounds"  # cells or poses outside the receiver's map, or a map of another shape
    BAD_CHECKSUM = "bad checksum"  # weights that do not match their SHA-256
    BAD_KEY = "bad key"  # a key expression that is not the fleet's
    FORGED = "forged robot id"  # well formed, but its id is not the one of the key it came on
    STALE = "stale or replayed"  # an old, repeated or reordered message
    OUT_OF_ORDER = "out of order"  # ahead of what the receiver has seen
    NOT_IN_RUN = "not in the run"  # from a robot the receiver does not count as a member
    ILLEGAL_MOVE = "illegal move"  # a move or start cell the world does not allow
    REFUSED = "refused"  # any other refusal by a receiver


class MessageError(ValueError):
    """A message that cannot be accepted: :attr:`code` says why, for counting; the text says it for people."""

    def __init__(self, message: str, code: ErrorCode = ErrorCode.REFUSED) -> None:
        super().__init__(message)
        self.code = code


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
    ("world", "map"), ("world", "members"), ("world", "status"), ("world", "view"), ("world", "result"),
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
        raise MessageError(f"not a fleet key: {text!r}", ErrorCode.BAD_KEY)
    try:
        run = check_run_name(parts[1])
    except ValueError as exc:
        raise MessageError(f"bad run name in a key: {text!r} ({exc})", ErrorCode.BAD_KEY) from None
    rest = parts[2:]
    for template in KEY_TEMPLATES:
        if len(template) == len(rest) and all(t in (ID, r) for t, r in zip(template, rest, strict=True)):
            ids = [r for t, r in zip(template, rest, strict=True) if t == ID]
            if not all(_canonical_id(v) for v in ids):
                raise MessageError(f"bad id in a key (not a non-negative integer): {text!r}", ErrorCode.BAD_KEY)
            return ParsedKey(run, _kind(template), int(ids[0]) if ids else None)
    raise MessageError(f"not a fleet key: {text!r}", ErrorCode.BAD_KEY)


def key_id(text: str, *kinds: str) -> int:
    """The id of a key of one of ``kinds`` (e.g. ``alive/robot``); :class:`MessageError` for any other key."""
    parsed = parse_key(text)
    if parsed.kind not in kinds or parsed.id is None:
        raise MessageError(f"not a key of {' or '.join(kinds)}: {text!r}", ErrorCode.BAD_KEY)
    return parsed.id


def _canonical_id(text: str) -> bool:
    """Decimal ASCII digits without a leading zero (what ``str`` of a non-negative int writes)."""
    return text.isascii() and text.isdigit() and (text == "0" or text[0] != "0")


# ----------------------------------------------------------------------------- field types

MAX_OBS_DIM = 1 << 20
MAX_LAYERS = 16
MAX_ITEMS = MAX_ROBOTS * 4  # items of a free-form list (result metrics), and acks (one per arena)
MAX_PATH = 1 << 20
_MAX_FLOAT = 1.7976931348623157e308  # ge/le bounds refuse NaN and infinities too

Count = Annotated[int, Meta(ge=0, le=2**62)]  # steps, sequence numbers, episodes: an int, never a bool
RobotId = Annotated[int, Meta(ge=0, le=MAX_ROBOTS - 1)]
ArenaId = Annotated[int, Meta(ge=0, le=2**31)]
Seq = Annotated[int, Meta(ge=-1)]  # an acked sequence number or an arena, or a weight version (-1: none yet)
Finite = Annotated[float, Meta(ge=-_MAX_FLOAT, le=_MAX_FLOAT)]  # a float or an int, never NaN or infinite
NonNegative = Annotated[float, Meta(ge=0.0, le=_MAX_FLOAT)]
Fraction = Annotated[float, Meta(ge=0.0, le=1.0)]
Weight = Annotated[float, Meta(ge=0.0, le=1e6)]
Name = Annotated[str, Meta(max_length=64)]
Side = Annotated[int, Meta(ge=1, le=MAX_SIDE)]
Shape = tuple[Side, Side]  # (rows, cols)
Coord = Annotated[int, Meta(ge=0, le=MAX_SIDE - 1)]
GridCell = tuple[Coord, Coord]  # (row, col); inside the receiver's map or the message's shape (``_check``)
ObsSize = Annotated[int, Meta(ge=1, le=1024)]
Dim = Annotated[int, Meta(ge=1, le=MAX_OBS_DIM)]
Scales = Annotated[tuple[int, ...], Meta(max_length=16)]  # checked with the kind and size by ObsSpec
Bound = Annotated[int, Meta(ge=1, le=1 << 20)]


def _set(msg: msgspec.Struct, name: str, value: object) -> None:
    msgspec.structs.force_setattr(msg, name, value)


class _Received(np.ndarray):
    """An array field's bytes just off the wire (uint8): the message's ``__post_init__`` gives them dtype and shape.

    Only :func:`_dec_hook` makes one and every ``__post_init__`` replaces it, so none outlives decoding.
    """


def _floats(a: object, shape: tuple[int, ...], name: str) -> np.ndarray:
    """A float32 array of ``shape``: received bytes checked (the length, every value finite), or a sender's values."""
    if type(a) is not _Received:
        return np.asarray(a, np.float32)
    want = math.prod(shape) * 4
    if a.size != want:
        raise MessageError(f"{name} must be {want} bytes of float32 for shape {list(shape)}", ErrorCode.BAD_FIELD)
    out = a.view(np.ndarray).view("<f4").reshape(shape).astype(np.float32)
    if not np.isfinite(out).all():
        raise MessageError(f"{name} holds a NaN or infinite value", ErrorCode.BAD_FIELD)
    return out


def _within(index: np.ndarray, n_cells: int | None, name: str) -> None:
    if n_cells is not None and index.size and index.max() >= n_cells:
        raise MessageError(f"{name}: index {int(index.max())} outside a map of {n_cells} cells",
                           ErrorCode.OUT_OF_BOUNDS)


def _inside(cell: tuple[int, int] | None, shape: tuple[int, int] | None, name: str) -> None:
    if cell is not None and shape is not None and not (cell[0] < shape[0] and cell[1] < shape[1]):
        raise MessageError(f"{name} {list(cell)} lies outside the map", ErrorCode.OUT_OF_BOUNDS)


def _same_shape(got: tuple[int, int], expected: tuple[int, int] | None) -> None:
    if expected is not None and tuple(got) != tuple(expected):
        raise MessageError(f"map shape {list(got)} differs from the expected {list(expected)}", ErrorCode.OUT_OF_BOUNDS)


def _obs(kind: str, size: int, scales: tuple[int, ...]) -> None:
    try:
        ObsSpec(kind, size, scales)
    except ValueError as exc:
        raise MessageError(str(exc), ErrorCode.BAD_FIELD) from None


# ----------------------------------------------------------------------------- cells

class Cells:
    """Cell changes: flat indices and their states (uint8); on the wire ``[uint32 index bytes, state bytes]``."""

    __slots__ = ("index", "state")
    index: np.ndarray
    state: np.ndarray

    def __init__(self, index: np.ndarray, state: np.ndarray) -> None:
        object.__setattr__(self, "index", index)
        object.__setattr__(self, "state", state)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"Cells are immutable: cannot set {name!r}")

    def __repr__(self) -> str:
        return f"Cells(index={self.index!r}, state={self.state!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Cells) and np.array_equal(self.index, other.index) and np.array_equal(
            self.state, other.state)

    __hash__ = None  # type: ignore[assignment]

    @staticmethod
    def empty() -> Cells:
        return Cells(np.zeros(0, np.uint32), np.zeros(0, np.uint8))

    def __len__(self) -> int:
        return int(self.index.size)

    def pack(self) -> list:
        return [np.ascontiguousarray(self.index, "<u4").tobytes(), np.ascontiguousarray(self.state, np.uint8).tobytes()]

    @staticmethod
    def unpack(obj: object, n_cells: int | None = None) -> Cells:
        """Cells from ``[index bytes, state bytes]``; ``state`` is a read-only view of the message."""
        if not (type(obj) is list and len(obj) == 2 and type(obj[0]) is bytes and type(obj[1]) is bytes):
            raise MessageError("cells must be [index bytes, state bytes]", ErrorCode.BAD_FIELD)
        raw_i, raw_s = obj
        if len(raw_i) != 4 * len(raw_s):
            raise MessageError(f"cells: {len(raw_i)} index bytes do not match {len(raw_s)} state bytes",
                               ErrorCode.BAD_FIELD)
        if len(raw_s) > MAX_CELLS:
            raise MessageError(f"cells: {len(raw_s)} cells exceed the limit of {MAX_CELLS}", ErrorCode.BAD_FIELD)
        if raw_s.translate(None, _STATES):  # what is left once 0, 1 and 2 are deleted
            raise MessageError("cells: a state is not 0, 1 or 2", ErrorCode.BAD_FIELD)
        index = np.frombuffer(raw_i, dtype="<u4")
        _within(index, n_cells, "cells")
        return Cells(index.astype(np.int64), np.frombuffer(raw_s, dtype=np.uint8))


_STATES = bytes([0, 1, 2])


# ----------------------------------------------------------------------------- messages

class Message(msgspec.Struct, frozen=True, kw_only=True, tag_field="t"):
    """A fleet message: a msgpack map of its fields, its tag ``t`` and the schema version ``v``.

    :func:`decode` has msgspec check every field's type and range, then calls :meth:`_check`
    for what the types cannot say (bounds against the receiver's map, consistency, checksums).
    """

    v: int = SCHEMA_VERSION  # decode checks it is present and SCHEMA_VERSION before the fields

    def _check(self, n_cells: int | None, shape: tuple[int, int] | None) -> None:
        """Raise :class:`MessageError` unless the decoded message fits the receiver (``n_cells``, ``shape``)."""


class Tick(Message, tag="tick"):
    """World -> robot: what the robot learned since its last action, and its teammates.

    ``sensed`` is what its sensor saw at its new pose, ``fused`` the cells others
    found (since the last fusion that reached it); ``mates`` and ``claimed`` hold
    teammates' poses and goals (sent only to policies that use them).
    """

    step: Count
    seq: Count
    robot: RobotId
    shape: Shape
    pose: GridCell
    sensed: Cells
    fused: Cells
    mates: Annotated[dict[RobotId, GridCell], Meta(max_length=MAX_ROBOTS)] = field(default_factory=dict)
    claimed: Annotated[dict[RobotId, GridCell], Meta(max_length=MAX_ROBOTS)] = field(default_factory=dict)
    done: bool = False

    def _check(self, n_cells, shape) -> None:
        _same_shape(self.shape, shape)
        n = self.shape[0] * self.shape[1]
        _within(self.sensed.index, n, "sensed")
        _within(self.fused.index, n, "fused")
        for name, cells in (("pose", [self.pose]), ("mates", self.mates.values()), ("claimed", self.claimed.values())):
            for c in cells:
                _inside(c, self.shape, name)


class Action(Message, tag="action"):
    """Robot -> world: the cell the robot moves to (``None``: it stays) and its goal.

    ``seq`` repeats the sequence number of the tick it answers (one action per tick).
    ``delta`` lists the cells its local map gained from its own sensing in that tick:
    the world checks them against what it served and counts any mismatch as rejected.
    ``staying``: it keeps still by choice this tick (a policy's stay decision) and decides
    again at the next, so a step in which nobody moves does not end the run; ``stays``
    counts such ticks so far, as ``decisions`` counts its decisions.
    """

    seq: Count
    robot: RobotId
    move: GridCell | None
    goal: GridCell | None
    delta: Cells
    decisions: Count = 0
    staying: bool = False
    stays: Count = 0

    def _check(self, n_cells, shape) -> None:
        _inside(self.move, shape, "move")
        _inside(self.goal, shape, "goal")
        _within(self.delta.index, n_cells, "delta")


class Hello(Message, tag="hello"):
    """Robot -> world, once: a robot process is up and wants a place in the run."""

    robot: RobotId
    policy: Name
    uses_shared: bool
    start: GridCell | None
    pid: Annotated[int, Meta(ge=0, le=2**31)]

    def _check(self, n_cells, shape) -> None:
        _inside(self.start, shape, "start")


class Status(Message, tag="status"):
    """World -> anyone: progress of the run."""

    step: Count
    coverage: Fraction
    distance: NonNegative
    alive: Annotated[list[RobotId], Meta(max_length=MAX_ROBOTS)]
    elapsed_s: NonNegative
    done: bool = False
    reason: Name = ""


COMMANDS = ("stop", "kill")


class Control(Message, tag="control"):
    """Anyone -> world and robots: ``stop`` the run, or ``kill`` one robot."""

    command: Name
    robot: Annotated[int, Meta(ge=-1, le=MAX_ROBOTS - 1)] = -1

    def _check(self, n_cells, shape) -> None:
        if self.command not in COMMANDS:
            raise MessageError(f"unknown command {self.command!r}", ErrorCode.BAD_FIELD)


class MapSnapshot(Message, tag="map"):
    """World -> joining robot: the whole fused map (states as uint8 bytes)."""

    shape: Shape
    cells: Annotated[bytes, Meta(max_length=MAX_CELLS)]
    step: Count

    def _check(self, n_cells, shape) -> None:
        _same_shape(self.shape, shape)
        if len(self.cells) != self.shape[0] * self.shape[1]:
            raise MessageError("map cells must be rows*cols bytes", ErrorCode.BAD_FIELD)
        if self.cells.translate(None, _STATES):
            raise MessageError("map: a state is not 0, 1 or 2", ErrorCode.BAD_FIELD)


class Result(Message, tag="result"):
    """World -> launcher: the final metrics (a JSON-like dict)."""

    metrics: dict

    def _check(self, n_cells, shape) -> None:
        _json_like(self.metrics, "metrics")


MAX_TRAIL = 4096  # trail cells of one robot in one view (a robot's older cells are left out)


class RobotView(msgspec.Struct, frozen=True, array_like=True):
    """One robot in a :class:`View`: where it is, where it goes, the cells it moved through since the last view."""

    robot: RobotId
    pose: GridCell
    goal: GridCell | None
    trail: Annotated[list[GridCell], Meta(max_length=MAX_TRAIL)]
    actions: Count  # actions the world took from it so far (watchers derive its rate)


class View(Message, tag="view"):
    """World -> watchers: what changed since the last view, at most ten a second, only while someone subscribes.

    ``changed`` holds the fused map's cells that changed since the previous view; ``map`` (when not empty) is the
    whole map instead, when that is smaller or the first. ``status`` is the run's progress at the view.
    """

    shape: Shape
    status: Status
    changed: Cells
    map: Annotated[bytes, Meta(max_length=MAX_CELLS)] = b""
    robots: Annotated[list[RobotView], Meta(max_length=MAX_ROBOTS)] = field(default_factory=list)

    def _check(self, n_cells, shape) -> None:
        _same_shape(self.shape, shape)
        n = self.shape[0] * self.shape[1]
        _within(self.changed.index, n, "changed")
        if self.map and len(self.map) != n:
            raise MessageError("view map must be empty or rows*cols bytes", ErrorCode.BAD_FIELD)
        if self.map.translate(None, _STATES):
            raise MessageError("view map: a state is not 0, 1 or 2", ErrorCode.BAD_FIELD)
        for r in self.robots:
            for name, cells in (("pose", [r.pose]), ("goal", [r.goal]), ("trail", r.trail)):
                for c in cells:
                    _inside(c, self.shape, name)


def _json_like(obj: object, name: str) -> None:
    """Free-form content within the old limits: string keys, at most 256 keys a map and MAX_ITEMS items a list."""
    if type(obj) is dict:
        if len(obj) > 256 or not all(type(k) in (str, bytes) for k in obj):
            raise MessageError(f"{name}: a map must have at most 256 string keys", ErrorCode.BAD_FIELD)
        for v in obj.values():
            _json_like(v, name)
    elif type(obj) is list:
        if len(obj) > MAX_ITEMS:
            raise MessageError(f"{name}: a list of more than {MAX_ITEMS} items", ErrorCode.BAD_FIELD)
        for v in obj:
            _json_like(v, name)
    elif type(obj) is str and len(obj) > 1 << 20:
        raise MessageError(f"{name}: a string longer than 2^20 characters", ErrorCode.BAD_FIELD)
    elif type(obj) not in (str, bytes, int, float, bool, type(None)):
        raise MessageError(f"{name}: a {type(obj).__name__} is not JSON-like", ErrorCode.BAD_FIELD)


MAX_CANDIDATES = 256  # a scorer's candidates per decision (k_max)
MAX_FEATURES = 64  # features per candidate
MAX_BLOCK = 256  # transitions in one ScorerTransitions message
Candidates = Annotated[int, Meta(ge=1, le=MAX_CANDIDATES)]
_MAX_F32 = float(np.finfo(np.float32).max)
Float32 = Annotated[float, Meta(ge=-_MAX_F32, le=_MAX_F32)]  # a finite value that a float32 holds
Features = Annotated[int, Meta(ge=1, le=MAX_FEATURES)]


class ScorerAsk(msgspec.Struct, frozen=True, kw_only=True):
    """What a robot training the frontier scorer needs besides its map: the candidates to build and how to sample.

    ``mates`` are the teammates' poses and ``claimed`` their goals, in robot order (the robot's own left out);
    ``on_goal``: keep the goal until it is reached or no longer a frontier (``ScorerConfig.decide == "goal"``);
    ``stay_cost``: the stay option's cost (``ScorerConfig.stay_cost``; 0: none).
    """

    k_max: Candidates
    sensor_range: Bound
    temperature: Annotated[float, Meta(gt=0.0, le=1e6)]
    on_goal: bool = False
    stay_cost: Annotated[float, Meta(ge=0.0, le=1e6)] = 0.0  # > 0: the candidates end with the stay row
    mates: Annotated[list[GridCell], Meta(max_length=MAX_ROBOTS)] = field(default_factory=list)
    claimed: Annotated[list[GridCell], Meta(max_length=MAX_ROBOTS)] = field(default_factory=list)


def _binary(a: np.ndarray, name: str) -> np.ndarray:
    """A float32 mask that must hold only 0 and 1."""
    if not np.isin(a, (0.0, 1.0)).all():
        raise MessageError(f"{name} must hold only 0 and 1", ErrorCode.BAD_FIELD)
    return a


class ScorerChoice(msgspec.Struct, frozen=True, kw_only=True):
    """A scorer robot's decision: its candidates' features (k, f) and mask (k,) as float32, the index it acts on.

    ``choice`` is the candidate whose features are the action (-1: none, the action is zeros), ``decided``
    whether it chose now (else it kept ``goal``, its claimed goal, and ``choice`` is the candidate nearest it).
    """

    choice: Annotated[int, Meta(ge=-1, le=MAX_CANDIDATES - 1)]
    decided: bool
    goal: GridCell | None
    features: np.ndarray
    mask: np.ndarray
    k: Annotated[int, Meta(ge=0, le=MAX_CANDIDATES)] = 0
    f: Annotated[int, Meta(ge=0, le=MAX_FEATURES)] = 0

    def __post_init__(self) -> None:
        if type(self.features) is _Received:
            if not (self.k and self.f):
                raise MessageError("k and f are required", ErrorCode.BAD_FIELD)
        else:
            _set(self, "k", int(np.shape(self.features)[0]))
            _set(self, "f", int(np.shape(self.features)[1]))
        _set(self, "features", _floats(self.features, (self.k, self.f), "features"))
        _set(self, "mask", _binary(_floats(self.mask, (self.k,), "mask"), "mask"))
        if self.choice >= self.k or (self.choice >= 0 and not self.mask[self.choice]):
            raise MessageError(f"choice {self.choice} is not one of the {int(self.mask.sum())} candidates",
                               ErrorCode.BAD_FIELD)


class Decide(Message, tag="decide"):
    """Arena world -> robot, training mode: what the robot's map gained; choose a direction now.

    A new ``episode`` number means a fresh episode: the robot starts an empty local map.
    ``done`` ends the robot's training work.
    """

    episode: Count
    step: Count
    seq: Count
    robot: RobotId
    shape: Shape
    pose: GridCell
    cells: Cells
    obs_size: ObsSize
    min_frontier: Bound
    max_moves: Bound
    noise: Annotated[float, Meta(ge=0.0, le=100.0)]
    done: bool = False
    direction_weight: Weight = DIRECTION_WEIGHT  # the action -> frontier rule's weights (agents.observation)
    info_weight: Weight = 0.0
    obs: Name = "pooled"  # the observation kind, size and scales to encode with (agents.observation.ObsSpec)
    obs_scales: Scales = ()
    scorer: ScorerAsk | None = None  # training the frontier scorer: choose a candidate, not a direction

    def _check(self, n_cells, shape) -> None:
        _same_shape(self.shape, shape)
        _inside(self.pose, self.shape, "pose")
        _within(self.cells.index, self.shape[0] * self.shape[1], "cells")
        _obs(self.obs, self.obs_size, self.obs_scales)
        if self.scorer is not None:
            for c in (*self.scorer.mates, *self.scorer.claimed):
                _inside(c, self.shape, "teammate or claimed goal")


class Plan(Message, tag="plan"):
    """Robot -> arena world: the direction it chose and the path (flat cell indices) it selected.

    ``path`` is int64; it travels as little-endian uint32 bytes.
    """

    seq: Count
    robot: RobotId
    episode: Count
    action: Annotated[float, Meta(ge=-math.pi - 1e-6, le=math.pi + 1e-6)]
    path: np.ndarray
    weights_version: Seq
    scored: ScorerChoice | None = None  # answering a Decide with ``scorer``

    def __post_init__(self) -> None:
        path = self.path
        if type(path) is _Received:
            if path.size % 4 or path.size // 4 > MAX_PATH:
                raise MessageError("path must be uint32 flat indices (at most 2^20)", ErrorCode.BAD_FIELD)
            _set(self, "path", path.view(np.ndarray).view("<u4").astype(np.int64))
        else:
            _set(self, "path", np.asarray(path, np.int64))

    def _check(self, n_cells, shape) -> None:
        _within(self.path, n_cells, "path")
        if self.scored is not None:
            _inside(self.scored.goal, shape, "goal")


_TRANSITION_ARRAYS = ("obs", "state", "actions", "rewards", "next_obs", "next_state")


class Transition(Message, tag="transition"):
    """Arena world -> trainer: one joint step (o, s, a, r, o', s', done) of ``n`` robots, float32 arrays.

    The arrays travel as little-endian float32 bytes, with ``n``, ``obs_dim`` and ``state_dim``
    (set from the arrays when a sender builds one) giving their shapes.
    """

    arena: ArenaId
    seq: Count
    episode: Count
    step: Count
    obs: np.ndarray  # (n, obs_dim)
    state: np.ndarray  # (state_dim,)
    actions: np.ndarray  # (n,)
    rewards: np.ndarray  # (n,)
    next_obs: np.ndarray
    next_state: np.ndarray
    done: bool
    versions: Annotated[list[Seq], Meta(max_length=MAX_ROBOTS)]  # the weight version each robot acted with
    n: Annotated[int, Meta(ge=1, le=MAX_ROBOTS)] = 0
    obs_dim: Dim = 0
    state_dim: Dim = 0

    def __post_init__(self) -> None:
        if type(self.obs) is _Received:
            if not (self.n and self.obs_dim and self.state_dim):
                raise MessageError("n, obs_dim and state_dim are required", ErrorCode.BAD_FIELD)
        else:
            obs, state = np.asarray(self.obs), np.asarray(self.state)
            _set(self, "n", int(obs.shape[0]))
            _set(self, "obs_dim", int(obs.shape[1]))
            _set(self, "state_dim", int(state.size))
        n, d, sd = self.n, self.obs_dim, self.state_dim
        shapes = {"obs": (n, d), "next_obs": (n, d), "state": (sd,), "next_state": (sd,), "actions": (n,),
                  "rewards": (n,)}
        for name in _TRANSITION_ARRAYS:
            _set(self, name, _floats(getattr(self, name), shapes[name], name))

    def _check(self, n_cells, shape) -> None:
        if len(self.versions) != self.n:
            raise MessageError("versions must be one weight version (>= -1) per robot", ErrorCode.BAD_FIELD)


class EpisodeEnd(Message, tag="episode"):
    """Arena world -> trainer: the summary of one finished training episode."""

    arena: ArenaId
    episode: Count
    reward: Finite
    coverage: Fraction
    d98: NonNegative | None
    overlap: NonNegative
    steps: Count
    wall_s: NonNegative


class Layer(msgspec.Struct, frozen=True, array_like=True):
    """One actor layer, on the wire ``[[rows, cols], weight bytes, bias bytes]`` (little-endian float32)."""

    shape: tuple[Dim, Dim]
    weight: np.ndarray  # (rows, cols) float32
    bias: np.ndarray  # (rows,) float32

    def __post_init__(self) -> None:
        if type(self.weight) is not _Received:
            _set(self, "shape", tuple(int(s) for s in np.shape(self.weight)))
        _set(self, "weight", _floats(self.weight, self.shape, "weight"))
        _set(self, "bias", _floats(self.bias, self.shape[:1], "bias"))


class Weights(Message, tag="weights"):
    """Trainer -> robot: one robot's actor, layer by layer (float32), with a version and a SHA-256.

    Build one with :func:`weights_message` (it computes the SHA-256 that :func:`decode` checks).
    """

    version: Count
    robot: RobotId
    algo: Name
    obs_size: ObsSize
    layers: Annotated[list[Layer], Meta(min_length=1, max_length=MAX_LAYERS)]
    sha256: Name
    obs: Name = "pooled"  # the observation the actor takes, with obs_size (agents.observation.ObsSpec)
    obs_scales: Scales = ()

    @property
    def weights(self) -> list[np.ndarray]:
        return [layer.weight for layer in self.layers]

    @property
    def biases(self) -> list[np.ndarray]:
        return [layer.bias for layer in self.layers]

    def _check(self, n_cells, shape) -> None:
        if weights_digest([a for layer in self.layers for a in (layer.bias, layer.weight)]) != self.sha256:
            raise MessageError("weights do not match their sha256 (corrupt or tampered)", ErrorCode.BAD_CHECKSUM)
        _obs(self.obs, self.obs_size, self.obs_scales)


def weights_message(version: int, robot: int, algo: str, obs_size: int, weights: list[np.ndarray],
                    biases: list[np.ndarray], obs: str = "pooled", obs_scales: tuple[int, ...] = ()) -> Weights:
    """A :class:`Weights` message with its SHA-256 computed (the order :func:`decode` checks)."""
    layers = [Layer((0, 0), np.asarray(w, np.float32), np.asarray(b, np.float32))
              for w, b in zip(weights, biases, strict=True)]
    digest = weights_digest([a for layer in layers for a in (layer.bias, layer.weight)])
    return Weights(version, robot, algo, obs_size, layers, digest, obs, tuple(obs_scales))


class Ack(Message, tag="ack"):
    """Trainer -> arenas: updates so far and, per arena, the last transition ``seq`` learned from.

    An arena keeps at most a few transitions ahead of its ack (flow control: the
    trainer's queue and the policy lag stay bounded).
    """

    updates: Count
    seqs: Annotated[dict[Seq, Seq], Meta(max_length=MAX_ITEMS)]


SCORER_ARRAYS = ("state", "feats", "mask", "action", "rewards", "next_state", "next_feats", "next_mask", "done",
                 "decided")
"""The arrays of a :class:`ScorerTransitions` block: the fields of :class:`agents.scorer.ScorerTrainer`'s buffer."""


class ScorerTransitions(Message, tag="scorer_transitions"):
    """Arena world -> trainer: ``m`` consecutive frontier-scorer transitions of one episode (seq ``seq`` on).

    Fixed-width float32 arrays with a leading axis of ``m``: the global state (state_dim), each robot's
    candidate features (n, k, f) and mask (n, k), the executed candidates' features (n, f), the rewards (n),
    the same after the step, ``done`` and ``decided`` (n: which robots chose at that state). Masks, ``done``
    and ``decided`` hold 0 or 1; ``versions`` gives, per transition, the weight version each robot acted with.
    """

    arena: ArenaId
    seq: Count
    episode: Count
    m: Annotated[int, Meta(ge=1, le=MAX_BLOCK)]
    n: Annotated[int, Meta(ge=1, le=MAX_ROBOTS)]
    k: Candidates
    f: Features
    state_dim: Dim
    state: np.ndarray
    feats: np.ndarray
    mask: np.ndarray
    action: np.ndarray
    rewards: np.ndarray
    next_state: np.ndarray
    next_feats: np.ndarray
    next_mask: np.ndarray
    done: np.ndarray
    decided: np.ndarray
    versions: Annotated[list[Annotated[list[Seq], Meta(max_length=MAX_ROBOTS)]], Meta(max_length=MAX_BLOCK)]

    def __post_init__(self) -> None:
        m, n, k, f, sd = self.m, self.n, self.k, self.f, self.state_dim
        shapes = {"state": (m, sd), "feats": (m, n, k, f), "mask": (m, n, k), "action": (m, n, f),
                  "rewards": (m, n), "done": (m,), "decided": (m, n)}
        for name in SCORER_ARRAYS:
            a = _floats(getattr(self, name), shapes[name.removeprefix("next_")], name)
            _set(self, name, _binary(a, name) if name in ("mask", "next_mask", "done", "decided") else a)

    def _check(self, n_cells, shape) -> None:
        if len(self.versions) != self.m or any(len(v) != self.n for v in self.versions):
            raise MessageError("versions must be m lists of one weight version per robot", ErrorCode.BAD_FIELD)

    def rows(self) -> dict[str, np.ndarray]:
        """The block's arrays by buffer field."""
        return {name: getattr(self, name) for name in SCORER_ARRAYS}


class Tensor(msgspec.Struct, frozen=True, array_like=True):
    """One float32 array, on the wire ``[shape, little-endian bytes]`` (1 to 4 axes)."""

    shape: Annotated[tuple[Dim, ...], Meta(min_length=1, max_length=4)]
    data: np.ndarray

    def __post_init__(self) -> None:
        if type(self.data) is not _Received:
            _set(self, "shape", tuple(int(s) for s in np.shape(self.data)))
        _set(self, "data", _floats(self.data, self.shape, "tensor"))


class ScorerWeights(Message, tag="scorer_weights"):
    """Trainer -> robot: the shared frontier scorer (:class:`agents.scorer_numpy.NumpyScorer`'s arrays by name),
    its optional linear prior, a version and a SHA-256 over both; build one with :func:`scorer_weights_message`."""

    version: Count
    robot: RobotId
    params: Annotated[dict[Name, Tensor], Meta(max_length=32)]
    sha256: Name
    prior: Annotated[list[Float32], Meta(max_length=MAX_FEATURES)] | None = None
    k_max: Candidates = 12

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: t.data for name, t in self.params.items()}

    def _check(self, n_cells, shape) -> None:
        if set(self.params) != set(SCORER_PARAMS):
            raise MessageError(f"a scorer needs the arrays {SCORER_PARAMS}", ErrorCode.BAD_FIELD)
        f, h = self.params["e1_w"].shape[0], self.params["e1_w"].shape[-1]
        for name, want in scorer_param_shapes(f, h).items():
            if self.params[name].shape != want:
                raise MessageError(f"{name}: shape {list(self.params[name].shape)}, expected {list(want)}",
                                   ErrorCode.BAD_FIELD)
        if self.prior is not None and len(self.prior) != f:
            raise MessageError(f"prior: {len(self.prior)} weights for {f} features", ErrorCode.BAD_FIELD)
        if _scorer_digest(self.arrays(), self.prior) != self.sha256:
            raise MessageError("weights do not match their sha256 (corrupt or tampered)", ErrorCode.BAD_CHECKSUM)


def _scorer_digest(arrays: dict[str, np.ndarray], prior: list[float] | None) -> str:
    return weights_digest([arrays[k] for k in SCORER_PARAMS] + ([np.asarray(prior)] if prior is not None else []))


def scorer_weights_message(version: int, robot: int, arrays: dict[str, np.ndarray], prior: list[float] | None,
                           k_max: int) -> ScorerWeights:
    """A :class:`ScorerWeights` message with its SHA-256 computed."""
    params = {k: Tensor((1,), np.asarray(arrays[k], np.float32)) for k in SCORER_PARAMS}
    prior = None if prior is None else [float(w) for w in prior]
    return ScorerWeights(version, robot, params, _scorer_digest({k: t.data for k, t in params.items()}, prior),
                         prior, k_max)


MESSAGE_TYPES: tuple[type[Message], ...] = (Tick, Action, Hello, Status, Control, MapSnapshot, Result, View, Decide,
                                            Plan, Transition, EpisodeEnd, Weights, Ack, ScorerTransitions,
                                            ScorerWeights)
"""Every message the fleet exchanges."""
TAGS: dict[type[Message], str] = {t: t.__struct_config__.tag for t in MESSAGE_TYPES}
"""Each message type's ``t`` on the wire."""
_BY_TAG = {tag: t for t, tag in TAGS.items()}


# ----------------------------------------------------------------------------- encode and decode

def _enc_hook(obj: object) -> object:
    """What msgspec cannot encode itself: cells, arrays as little-endian bytes, numpy scalars."""
    if type(obj) is Cells:
        return obj.pack()
    if isinstance(obj, np.ndarray):  # a message's __post_init__ left its arrays float32 or int64 (cell indices)
        if obj.dtype == np.float32:
            return np.ascontiguousarray(obj, "<f4").tobytes()
        if obj.dtype == np.int64:
            return np.ascontiguousarray(obj, "<u4").tobytes()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"a message cannot hold a {type(obj).__name__}")


def _dec_hook(kind: type, obj: object) -> object:
    """The types msgspec does not know: cells, and arrays (their bytes, typed by the message's ``__post_init__``)."""
    if kind is Cells:
        return Cells.unpack(obj)
    if kind is np.ndarray:
        if type(obj) is not bytes:
            raise MessageError("an array must be bytes", ErrorCode.BAD_FIELD)
        return np.frombuffer(obj, np.uint8).view(_Received)
    raise TypeError(f"no decoder for {kind!r}")


class _Envelope(msgspec.Struct):
    v: Any = None
    t: Any = None


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)
_ENVELOPE = msgspec.msgpack.Decoder(_Envelope)
_DECODERS: dict[type[Message], msgspec.msgpack.Decoder] = {
    t: msgspec.msgpack.Decoder(t, dec_hook=_dec_hook) for t in MESSAGE_TYPES}
_DECODE_ERRORS = (msgspec.MsgspecError, RecursionError, ValueError, TypeError, KeyError, IndexError, OverflowError)


def encode(msg: Message) -> bytes:
    """A message as msgpack bytes."""
    if not isinstance(msg, Message):
        raise TypeError(f"not a fleet message: {type(msg).__name__}")
    return _ENCODER.encode(msg)


def decode(raw: bytes | bytearray | memoryview, expected: type | tuple[type, ...], *, n_cells: int | None = None,
           shape: tuple[int, int] | None = None):
    """Decode and validate a message of type ``expected`` (or of one of several types) or raise :class:`MessageError`.

    ``n_cells`` bounds cell indices; ``shape`` bounds poses. Both come from the
    receiver's own map, never from the message.
    """
    if type(raw) is not bytes:
        raw = bytes(raw)
    if len(raw) > MAX_MESSAGE_BYTES:
        raise MessageError(f"message of {len(raw)} bytes exceeds {MAX_MESSAGE_BYTES}", ErrorCode.TOO_LARGE)
    try:
        env = _ENVELOPE.decode(raw)  # skims the map for v and t
    except msgspec.ValidationError:
        raise MessageError("a message must be a msgpack map", ErrorCode.NOT_A_MAP) from None
    except (msgspec.DecodeError, RecursionError) as exc:
        raise MessageError(f"not valid msgpack: {exc}", ErrorCode.NOT_MSGPACK) from None
    if type(env.v) is not int or env.v != SCHEMA_VERSION:  # not True, not 1.0
        raise MessageError(f"schema version {env.v!r}, expected {SCHEMA_VERSION}", ErrorCode.BAD_VERSION)
    t = env.t
    kind = _BY_TAG.get(t) if type(t) is str else None
    if kind is not expected and not (type(expected) is tuple and kind in expected):
        wanted = " or ".join(repr(TAGS[e]) for e in (expected if type(expected) is tuple else (expected,)))
        raise MessageError(f"message type {t!r}, expected {wanted}",
                           ErrorCode.WRONG_TYPE if kind else ErrorCode.UNKNOWN_TYPE)
    try:
        msg = _DECODERS[kind].decode(raw)
        msg._check(n_cells, shape)
    except MessageError as exc:
        raise MessageError(f"{t}: {exc}", exc.code) from None
    except msgspec.ValidationError as exc:  # a field's type or range; or __post_init__'s MessageError, its cause
        cause = exc.__cause__
        raise MessageError(f"{t}: {exc}", cause.code if isinstance(cause, MessageError) else ErrorCode.BAD_FIELD) \
            from None
    except _DECODE_ERRORS as exc:
        raise MessageError(f"{t}: {type(exc).__name__}: {exc}", ErrorCode.BAD_FIELD) from None
    return msg
