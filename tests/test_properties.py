"""Property tests of every network decoder (:func:`fleet.messages.decode`, the only one: trainer, arenas,
training robots, world, robots, dashboard and launcher all read network bytes through it).

Three properties, for every message type:

- any bytes decode to a well-typed message of the expected type or raise :class:`MessageError`, never anything else;
- msgpack maps that are valid messages with one field swapped for a hostile value (wrong type, huge int, bool for an
  int, NaN, deep nesting, oversized array, missing or extra field) are accepted well typed or rejected as MessageError;
- every valid message hypothesis builds survives an encode/decode round trip exactly.
"""

from __future__ import annotations

import math
import os
import typing
from types import NoneType, UnionType

import msgpack
import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleet import messages as m

QUICK = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
# the slow tests' examples; PROPERTY_EXAMPLES=100000 for a longer hunt
LONG = settings(max_examples=int(os.environ.get("PROPERTY_EXAMPLES", "1500")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow])
TYPES = m.MESSAGE_TYPES  # every message the fleet exchanges
HINTS = {t: typing.get_type_hints(t, vars(m)) for t in TYPES}


# ----------------------------------------------------------------------------- well typed

def well_typed(value: object, hint: object) -> bool:
    """Whether ``value`` has exactly the type ``hint`` names (a bool is not an int, an int is not a float)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is NoneType:
        return value is None
    if origin in (typing.Union, UnionType):
        return any(well_typed(value, a) for a in args)
    if hint in (int, float, bool, str, bytes, dict):
        return type(value) is hint
    if hint is np.ndarray:
        return isinstance(value, np.ndarray)
    if isinstance(hint, type) and issubclass(hint, msgspec.Struct):  # a part of a message (a weights layer)
        return type(value) is hint and all(well_typed(getattr(value, f), h)
                                           for f, h in typing.get_type_hints(hint, vars(m)).items())
    if hint is m.Cells:
        return (isinstance(value, m.Cells) and value.index.ndim == 1 and value.index.shape == value.state.shape
                and value.index.dtype.kind in "iu" and value.state.dtype == np.uint8 and bool((value.state <= 2).all()))
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return type(value) is tuple and all(well_typed(v, args[0]) for v in value)
        return type(value) is tuple and len(value) == len(args) and all(map(well_typed, value, args))
    if origin is list:
        return type(value) is list and all(well_typed(v, args[0]) for v in value)
    if origin is dict:
        return type(value) is dict and all(well_typed(k, args[0]) and well_typed(v, args[1]) for k, v in value.items())
    raise AssertionError(f"no check for {hint!r}")


def inside(cell: tuple[int, int] | None, shape: tuple[int, int]) -> bool:
    return cell is None or (0 <= cell[0] < shape[0] and 0 <= cell[1] < shape[1])


def check_valid(msg: object, expected: type | tuple[type, ...], shape: tuple[int, int] | None,
                n_cells: int | None) -> None:
    """A decoded message is of an expected type, every field well typed, finite and inside the receiver's map."""
    assert isinstance(msg, expected)
    for name, hint in HINTS[type(msg)].items():
        value = getattr(msg, name)
        assert well_typed(value, hint), (type(msg).__name__, name, value)
        if isinstance(value, float):
            assert math.isfinite(value), (name, value)
    if isinstance(msg, m.Tick | m.Decide):
        cells = msg.sensed.index.tolist() + msg.fused.index.tolist() if isinstance(msg, m.Tick) else \
            msg.cells.index.tolist()
        assert all(1 <= s <= m.MAX_SIDE for s in msg.shape) and (shape is None or msg.shape == tuple(shape))
        assert inside(msg.pose, msg.shape) and all(0 <= i < msg.shape[0] * msg.shape[1] for i in cells)
    if isinstance(msg, m.Tick):
        assert all(inside(c, msg.shape) for c in (*msg.mates.values(), *msg.claimed.values()))
    if isinstance(msg, m.Action | m.Hello):
        bound = shape or (m.MAX_SIDE, m.MAX_SIDE)
        cells = (msg.move, msg.goal) if isinstance(msg, m.Action) else (msg.start,)
        assert all(inside(c, bound) for c in cells)
    if isinstance(msg, m.Action) and n_cells is not None:
        assert all(0 <= i < n_cells for i in msg.delta.index.tolist())
    if isinstance(msg, m.MapSnapshot):
        assert len(msg.cells) == msg.shape[0] * msg.shape[1] and all(v <= 2 for v in msg.cells)
    if isinstance(msg, m.Transition | m.Weights):
        arrays = [msg.obs, msg.state, msg.actions, msg.rewards, msg.next_obs, msg.next_state] \
            if isinstance(msg, m.Transition) else [*msg.weights, *msg.biases]
        assert all(a.dtype == np.float32 and np.isfinite(a).all() for a in arrays)
    if isinstance(msg, m.ScorerTransitions | m.ScorerWeights | m.Plan):
        arrays = list(msg.rows().values()) if isinstance(msg, m.ScorerTransitions) else \
            list(msg.arrays().values()) if isinstance(msg, m.ScorerWeights) else \
            [msg.scored.features, msg.scored.mask] if msg.scored is not None else []
        assert all(a.dtype == np.float32 and np.isfinite(a).all() for a in arrays)
    if isinstance(msg, m.ScorerTransitions):
        assert all(np.isin(a, (0.0, 1.0)).all() for a in (msg.mask, msg.next_mask, msg.done, msg.decided))
    if isinstance(msg, m.Decide) and msg.scorer is not None:
        assert all(inside(c, msg.shape) for c in (*msg.scorer.mates, *msg.scorer.claimed))
    if isinstance(msg, m.Status):
        assert 0.0 <= msg.coverage <= 1.0 and all(0 <= a < m.MAX_ROBOTS for a in msg.alive)


def decodes_or_rejects(raw: bytes, expected: type | tuple[type, ...], shape: tuple[int, int] | None = None,
                       n_cells: int | None = None) -> object | None:
    """The decoded message (checked valid), or None when decode raised MessageError; any other exception fails."""
    try:
        msg = m.decode(raw, expected, n_cells=n_cells, shape=shape)
    except m.MessageError:
        return None
    check_valid(msg, expected, shape, n_cells)
    return msg


# ----------------------------------------------------------------------------- valid messages

SMALL = st.integers(0, 2**62)
ROBOT = st.integers(0, m.MAX_ROBOTS - 1)
SHAPES = st.tuples(st.integers(1, 40), st.integers(1, 40))
TEXT = st.text(max_size=64)


def finite(lo: float = -1e300, hi: float = 1e300) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def cell_in(draw, shape: tuple[int, int]) -> tuple[int, int]:
    return draw(st.integers(0, shape[0] - 1)), draw(st.integers(0, shape[1] - 1))


@st.composite
def cells_in(draw, n_cells: int) -> m.Cells:
    n = draw(st.integers(0, 30))
    index = draw(st.lists(st.integers(0, n_cells - 1), min_size=n, max_size=n))
    state = draw(st.lists(st.integers(0, 2), min_size=n, max_size=n))
    return m.Cells(np.array(index, np.int64), np.array(state, np.uint8))


@st.composite
def obs_spec(draw) -> dict:
    if draw(st.booleans()):
        return {"obs": "pooled", "obs_scales": ()}
    return {"obs": "egocentric", "obs_scales": tuple(draw(st.lists(st.integers(1, 256), min_size=1, max_size=8)))}


def f32(shape: tuple[int, ...]) -> st.SearchStrategy[np.ndarray]:
    n = int(np.prod(shape))
    return st.lists(st.floats(width=32, allow_nan=False, allow_infinity=False), min_size=n, max_size=n).map(
        lambda v: np.array(v, np.float32).reshape(shape))


@st.composite
def ticks(draw) -> m.Tick:
    shape = draw(SHAPES)
    n = shape[0] * shape[1]
    mates = st.dictionaries(ROBOT, cell_in(shape), max_size=5)
    return m.Tick(draw(SMALL), draw(SMALL), draw(ROBOT), shape, draw(cell_in(shape)), draw(cells_in(n)),
                  draw(cells_in(n)), draw(mates), draw(mates), draw(st.booleans()))


@st.composite
def actions(draw) -> m.Action:
    cell = st.none() | cell_in((m.MAX_SIDE, m.MAX_SIDE))
    return m.Action(draw(SMALL), draw(ROBOT), draw(cell), draw(cell), draw(cells_in(2**32)), draw(SMALL))


@st.composite
def maps(draw) -> m.MapSnapshot:
    shape = draw(SHAPES)
    cells = bytes(draw(st.lists(st.integers(0, 2), min_size=shape[0] * shape[1], max_size=shape[0] * shape[1])))
    return m.MapSnapshot(shape, cells, draw(SMALL))


@st.composite
def views(draw) -> m.View:
    shape = draw(SHAPES)
    n = shape[0] * shape[1]
    whole = bytes(draw(st.lists(st.integers(0, 2), min_size=n, max_size=n))) if draw(st.booleans()) else b""
    robot = st.builds(m.RobotView, ROBOT, cell_in(shape), st.none() | cell_in(shape),
                      st.lists(cell_in(shape), max_size=5), SMALL)
    status = st.builds(m.Status, SMALL, finite(0.0, 1.0), finite(0.0), st.lists(ROBOT, max_size=5), finite(0.0),
                       st.booleans(), TEXT)
    return m.View(shape=shape, status=draw(status), changed=draw(cells_in(n)), map=whole,
                  robots=draw(st.lists(robot, max_size=4)))


JSON = st.recursive(st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | finite() | TEXT,
                    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(TEXT, inner, max_size=5),
                    max_leaves=30)


def bits(shape: tuple[int, ...]) -> st.SearchStrategy[np.ndarray]:
    """float32 arrays of 0s and 1s (masks)."""
    n = int(np.prod(shape))
    return st.lists(st.sampled_from([0.0, 1.0]), min_size=n, max_size=n).map(
        lambda v: np.array(v, np.float32).reshape(shape))


@st.composite
def scorer_asks(draw, shape: tuple[int, int]) -> m.ScorerAsk:
    return m.ScorerAsk(k_max=draw(st.integers(1, m.MAX_CANDIDATES)), sensor_range=draw(st.integers(1, 1 << 20)),
                       temperature=draw(finite(1e-6, 1e6)), on_goal=draw(st.booleans()),
                       mates=draw(st.lists(cell_in(shape), max_size=4)),
                       claimed=draw(st.lists(cell_in(shape), max_size=4)))


@st.composite
def decides(draw) -> m.Decide:
    shape = draw(SHAPES)
    obs = draw(obs_spec())
    return m.Decide(draw(SMALL), draw(SMALL), draw(SMALL), draw(ROBOT), shape, draw(cell_in(shape)),
                    draw(cells_in(shape[0] * shape[1])), draw(st.integers(1, 1024)), draw(st.integers(1, 1 << 20)),
                    draw(st.integers(1, 1 << 20)), draw(finite(0.0, 100.0)), draw(st.booleans()),
                    draw(finite(0.0, 1e6)), draw(finite(0.0, 1e6)), **obs,
                    scorer=draw(st.none() | scorer_asks(shape)))


@st.composite
def scorer_choices(draw) -> m.ScorerChoice:
    k, f = draw(st.integers(1, 5)), draw(st.integers(1, 5))
    mask = draw(bits((k,)))
    real = np.flatnonzero(mask).tolist()
    return m.ScorerChoice(choice=draw(st.sampled_from([-1, *real])), decided=draw(st.booleans()),
                          goal=draw(st.none() | cell_in((m.MAX_SIDE, m.MAX_SIDE))), features=draw(f32((k, f))),
                          mask=mask)


@st.composite
def plans(draw) -> m.Plan:
    path = np.array(draw(st.lists(st.integers(0, 2**32 - 1), max_size=50)), np.int64)
    return m.Plan(draw(SMALL), draw(ROBOT), draw(SMALL), draw(finite(-math.pi, math.pi)), path,
                  draw(st.integers(-1, 2**62)), scored=draw(st.none() | scorer_choices()))


@st.composite
def scorer_blocks(draw) -> m.ScorerTransitions:
    mm, n, k, f, sd = (draw(st.integers(1, 3)) for _ in range(5))
    return m.ScorerTransitions(
        arena=draw(st.integers(0, 2**31)), seq=draw(SMALL), episode=draw(SMALL), m=mm, n=n, k=k, f=f, state_dim=sd,
        state=draw(f32((mm, sd))), feats=draw(f32((mm, n, k, f))), mask=draw(bits((mm, n, k))),
        action=draw(f32((mm, n, f))), rewards=draw(f32((mm, n))), next_state=draw(f32((mm, sd))),
        next_feats=draw(f32((mm, n, k, f))), next_mask=draw(bits((mm, n, k))), done=draw(bits((mm,))),
        decided=draw(bits((mm, n))),
        versions=draw(st.lists(st.lists(st.integers(-1, 2**62), min_size=n, max_size=n), min_size=mm, max_size=mm)))


@st.composite
def scorer_weight_sets(draw) -> m.ScorerWeights:
    from agents.scorer_numpy import param_shapes

    f, h = draw(st.integers(1, 4)), draw(st.integers(1, 4))
    arrays = {name: draw(f32(shape)) for name, shape in param_shapes(f, h).items()}
    prior = draw(st.none() | st.lists(st.floats(width=32, allow_nan=False, allow_infinity=False), min_size=f,
                                      max_size=f))
    return m.scorer_weights_message(draw(SMALL), draw(ROBOT), arrays, prior, draw(st.integers(1, m.MAX_CANDIDATES)))


@st.composite
def transitions(draw) -> m.Transition:
    n, d, sd = draw(st.integers(1, 4)), draw(st.integers(1, 6)), draw(st.integers(1, 6))
    return m.Transition(draw(st.integers(0, 2**31)), draw(SMALL), draw(SMALL), draw(SMALL), draw(f32((n, d))),
                        draw(f32((sd,))), draw(f32((n,))), draw(f32((n,))), draw(f32((n, d))), draw(f32((sd,))),
                        draw(st.booleans()), draw(st.lists(st.integers(-1, 2**62), min_size=n, max_size=n)))


@st.composite
def weights(draw) -> m.Weights:
    dims = draw(st.lists(st.integers(1, 6), min_size=2, max_size=4))
    w = [draw(f32((dims[i + 1], dims[i]))) for i in range(len(dims) - 1)]
    b = [draw(f32((dims[i + 1],))) for i in range(len(dims) - 1)]
    return m.weights_message(draw(SMALL), draw(ROBOT), draw(TEXT), draw(st.integers(1, 1024)), w, b, **draw(obs_spec()))


MESSAGES: dict[type, st.SearchStrategy] = {
    m.Tick: ticks(),
    m.Action: actions(),
    m.Hello: st.builds(m.Hello, ROBOT, TEXT, st.booleans(), st.none() | cell_in((m.MAX_SIDE, m.MAX_SIDE)),
                       st.integers(0, 2**31)),
    m.Status: st.builds(m.Status, SMALL, finite(0.0, 1.0), finite(0.0), st.lists(ROBOT, max_size=20), finite(0.0),
                        st.booleans(), TEXT),
    m.Control: st.builds(m.Control, st.sampled_from(m.COMMANDS), st.integers(-1, m.MAX_ROBOTS - 1)),
    m.MapSnapshot: maps(),
    m.Result: st.builds(m.Result, st.dictionaries(TEXT, JSON, max_size=10)),
    m.View: views(),
    m.Decide: decides(),
    m.Plan: plans(),
    m.Transition: transitions(),
    m.EpisodeEnd: st.builds(m.EpisodeEnd, st.integers(0, 2**31), SMALL, finite(), finite(0.0, 1.0),
                            st.none() | finite(0.0), finite(0.0), SMALL, finite(0.0)),
    m.Weights: weights(),
    m.Ack: st.builds(m.Ack, SMALL, st.dictionaries(st.integers(-1, 2**62), st.integers(-1, 2**62), max_size=10)),
    m.ScorerTransitions: scorer_blocks(),
    m.ScorerWeights: scorer_weight_sets(),
}
ANY_MESSAGE = st.one_of(*MESSAGES.values())


def same(a: object, b: object) -> bool:
    """Exact equality of two messages: arrays bit for bit, floats exactly (a NaN equals a NaN: free-form
    result metrics may carry one, and it round-trips), types as well as values."""
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.shape == b.shape and np.array_equal(a, b)
    if isinstance(a, m.Cells):
        return same(a.index, b.index) and same(a.state, b.state)
    if isinstance(a, msgspec.Struct):
        return type(a) is type(b) and all(same(getattr(a, f), getattr(b, f)) for f in a.__struct_fields__)
    if isinstance(a, list | tuple):
        return type(a) is type(b) and len(a) == len(b) and all(map(same, a, b))
    if isinstance(a, dict):
        return type(b) is dict and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    return type(a) is type(b) and a == b


def test_every_message_type_has_a_strategy() -> None:
    assert set(MESSAGES) == set(TYPES) == set(m.TAGS)


# ----------------------------------------------------------------------------- round trips

@QUICK
@given(ANY_MESSAGE)
def test_round_trip_is_exact(msg) -> None:
    raw = m.encode(msg)
    shape = getattr(msg, "shape", None)
    back = m.decode(raw, type(msg), shape=shape, n_cells=None if shape is None else shape[0] * shape[1])
    check_valid(back, type(msg), shape, None)
    assert same(back, msg)
    assert m.encode(back) == raw


@QUICK
@given(ANY_MESSAGE)
def test_a_message_is_refused_as_any_other_type(msg) -> None:
    others = tuple(t for t in TYPES if t is not type(msg))
    with pytest.raises(m.MessageError, match="message type"):
        m.decode(m.encode(msg), others)


# ----------------------------------------------------------------------------- arbitrary bytes

RECEIVER = st.sampled_from([(None, None), ((20, 30), 600), ((1, 1), 1)])


@QUICK
@given(st.binary(max_size=400), st.sampled_from([*TYPES, TYPES]), RECEIVER)
def test_any_bytes_decode_or_raise_message_error(raw: bytes, expected, receiver) -> None:
    decodes_or_rejects(raw, expected, *receiver)


@QUICK
@given(ANY_MESSAGE, st.data())
def test_corrupted_messages_decode_or_raise_message_error(msg, data) -> None:
    """Flipped, cut, inserted bytes in a real message: the ways a broken link or a forger garbles one."""
    raw = bytearray(m.encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(0, len(raw)))
        op = data.draw(st.sampled_from(["flip", "cut", "insert"]))
        if op == "flip" and at < len(raw):
            raw[at] ^= data.draw(st.integers(1, 255))
        elif op == "cut":
            del raw[at:at + data.draw(st.integers(1, 8))]
        else:
            raw[at:at] = data.draw(st.binary(min_size=1, max_size=8))
    decodes_or_rejects(bytes(raw), (type(msg),) + data.draw(st.sampled_from([(), TYPES])))


# ----------------------------------------------------------------------------- structured fuzz

def nested(depth: int) -> object:
    v: object = 1
    for _ in range(depth):
        v = [v]
    return v


HOSTILE = st.one_of(
    st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1),
    st.sampled_from([2**63 - 1, -2**63, 2**64 - 1, 2**62 + 1]),
    st.floats(), st.sampled_from([math.nan, math.inf, -math.inf, -0.0, 1e308]), st.text(max_size=80),
    st.binary(max_size=80), st.lists(st.integers(-3, 3) | st.booleans(), max_size=5),
    st.lists(st.booleans(), min_size=2, max_size=2), st.lists(st.floats(), min_size=2, max_size=2),
    st.integers(1, 400).map(nested), st.dictionaries(st.text(max_size=5), st.integers(-2**63, 2**63 - 1), max_size=3),
    st.sampled_from([[0] * 5000, [[1, 1, 1]] * 2000, b"\x00" * 70_000, "x" * 70_000]),
)


def mutate(obj: object, data: st.DataObject, depth: int = 0) -> object:
    """``obj`` (a decoded msgpack value) with one value somewhere inside replaced, dropped or added to."""
    if isinstance(obj, dict) and obj and depth < 4:
        k = data.draw(st.sampled_from(sorted(obj, key=repr)))  # keys may mix ints and strings
        op = data.draw(st.sampled_from(["replace", "replace", "recurse", "recurse", "drop", "add"]))
        out = dict(obj)
        if op == "replace":
            out[k] = data.draw(HOSTILE)
        elif op == "recurse":
            out[k] = mutate(obj[k], data, depth + 1)
        elif op == "drop":
            del out[k]
        else:
            out[data.draw(st.text(max_size=8))] = data.draw(HOSTILE)
        return out
    if isinstance(obj, list) and obj and depth < 4:
        i = data.draw(st.integers(0, len(obj) - 1))
        out = list(obj)
        if data.draw(st.booleans()):
            out[i] = mutate(obj[i], data, depth + 1)
        else:
            out.insert(i, data.draw(HOSTILE))
        return out
    return data.draw(HOSTILE)


def hostile_fields(msg: object, data: st.DataObject) -> None:
    """Mutate ``msg``'s msgpack map a few times; decode is well typed, idempotent, or raises MessageError."""
    obj = msgpack.unpackb(m.encode(msg), raw=False, strict_map_key=False)  # teammates and acks have int keys
    for _ in range(data.draw(st.integers(1, 3))):
        obj = mutate(obj, data)
    raw = msgpack.packb(obj, use_bin_type=True)
    shape = getattr(msg, "shape", None)
    receiver = data.draw(st.sampled_from([(None, None), (shape, None if shape is None else shape[0] * shape[1])]))
    back = decodes_or_rejects(raw, type(msg), *receiver)
    if back is not None:  # accepted: it is a message this module could have written itself
        assert same(m.decode(m.encode(back), type(msg), shape=receiver[0], n_cells=receiver[1]), back)


@QUICK
@given(ANY_MESSAGE, st.data())
def test_hostile_fields_decode_well_typed_or_raise_message_error(msg, data) -> None:
    hostile_fields(msg, data)


V = m.SCHEMA_VERSION
KNOWN_BAD = [
    ({"v": True, "t": "control", "command": "stop", "robot": -1}, m.Control),
    ({"v": float(V), "t": "control", "command": "stop", "robot": -1}, m.Control),
    ({"v": V, "t": "map", "shape": [True, True], "cells": b"\x00", "step": 0}, m.MapSnapshot),
    ({"v": V, "t": "status", "step": 1, "coverage": 0.5, "distance": 1.0, "alive": [True], "elapsed_s": 1.0,
      "done": False, "reason": ""}, m.Status),
    ({"v": V, "t": "status", "step": 1, "coverage": 0.5, "distance": 1.0, "alive": [-5, 2**62], "elapsed_s": 1.0,
      "done": False, "reason": ""}, m.Status),
    ({"v": V, "t": ["tick"]}, m.Tick),
    ({"v": V, "t": {"a": 1}}, m.Tick),
]


@pytest.mark.parametrize(("obj", "kind"), KNOWN_BAD, ids=range(len(KNOWN_BAD)))
def test_known_bad_inputs_are_rejected(obj: dict, kind: type) -> None:
    """Inputs the old decoder accepted or crashed on: a bool or float version, a bool shape, robot ids out of range
    in ``alive``, and a list or map as the type (a TypeError, found by the hostile-fields property)."""
    with pytest.raises(m.MessageError):
        m.decode(msgpack.packb(obj, use_bin_type=True), kind)


HEADERS = {0x90: 0, 0x80: 0, 0xdc: 2, 0xde: 2, 0xc5: 2, 0xdd: 4, 0xdf: 4, 0xc6: 4}  # header byte: length bytes


@QUICK
@given(st.sampled_from(TYPES), st.integers(0, 65535), st.sampled_from(sorted(HEADERS)))
def test_cut_short_containers_are_refused(kind: type, n: int, header: int) -> None:
    """Array, map and bin headers claiming more items than the message holds, inside a valid envelope."""
    size = HEADERS[header]
    body = bytes([header | min(n, 15)]) if size == 0 else bytes([header]) + n.to_bytes(size, "big")
    raw = msgpack.packb({"v": m.SCHEMA_VERSION, "t": m.TAGS[kind]}, use_bin_type=True)
    raw = bytes([raw[0] + 1]) + raw[1:] + msgpack.packb("shape") + body  # one more key, its value cut short
    decodes_or_rejects(raw, kind)


@pytest.mark.parametrize("depth", [10, 1000, 100_000])
def test_deep_nesting_is_refused(depth: int) -> None:
    """Arrays nested ``depth`` deep as a field (msgpack's own stack limit, not Python recursion)."""
    raw = msgpack.packb({"v": m.SCHEMA_VERSION, "t": "result"}, use_bin_type=True)
    raw = bytes([raw[0] + 1]) + raw[1:] + msgpack.packb("metrics") + b"\x91" * depth + b"\x01"
    assert decodes_or_rejects(raw, m.Result) is None


@pytest.mark.slow
@LONG
@given(ANY_MESSAGE, st.data())
def test_hostile_fields_long(msg, data) -> None:
    hostile_fields(msg, data)


@pytest.mark.slow
@LONG
@given(st.binary(max_size=2000), st.sampled_from([*TYPES, TYPES]), RECEIVER)
def test_any_bytes_long(raw: bytes, expected, receiver) -> None:
    decodes_or_rejects(raw, expected, *receiver)
