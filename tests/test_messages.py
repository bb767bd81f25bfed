"""Message schemas: round trips, and every kind of malformed input rejected as MessageError."""

from __future__ import annotations

import contextlib
import math

import msgpack
import msgspec
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fleet import messages as m

SHAPE = (20, 30)
N = SHAPE[0] * SHAPE[1]


def cells(idx, states) -> m.Cells:
    return m.Cells(np.asarray(idx, dtype=np.int64), np.asarray(states, dtype=np.uint8))


SAMPLES = [
    m.Tick(3, 7, 1, SHAPE, (2, 5), cells([1, 2, 599], [0, 1, 2]), cells([], []), {0: (1, 1)}, {0: (4, 4)}, False),
    m.Action(7, 1, (2, 6), (10, 10), cells([5], [0]), 12),
    m.Action(8, 1, None, None, m.Cells.empty(), 0),
    m.Hello(3, "greedy", False, (1, 2), 4242),
    m.Hello(4, "mmpf", True, None, 1),
    m.Status(10, 0.5, 12.5, [0, 1], 3.25, False, ""),
    m.Control("stop"),
    m.Control("kill", 2),
    m.MapSnapshot(SHAPE, bytes(N), 4),
    m.Result({"coverage": 0.98, "robots": [{"id": 0}]}),
    m.Decide(2, 5, 99, 1, SHAPE, (3, 4), cells([7, 8], [0, 1]), 24, 5, 10, 0.314, False, 25.0),
    m.Plan(99, 1, 2, -1.25, np.array([94, 95, 96], dtype=np.int64), 40),
    m.Transition(3, 17, 2, 5, np.arange(20, dtype=np.float32).reshape(2, 10), np.ones(12, np.float32),
                 np.array([0.5, -3.0], np.float32), np.array([10.0, -1.0], np.float32),
                 np.zeros((2, 10), np.float32), np.zeros(12, np.float32), True, [40, 38]),
    m.EpisodeEnd(3, 2, 812.5, 0.97, None, 0.12, 100, 2.5),
    m.Ack(120, {0: 55, 3: 16}),
    m.Decide(2, 5, 99, 1, SHAPE, (3, 4), cells([7], [0]), 24, 5, 10, 0.0,
             scorer=m.ScorerAsk(k_max=4, sensor_range=35, temperature=0.5, on_goal=True, mates=[(1, 1)],
                                claimed=[(5, 6)])),
    m.Plan(99, 1, 2, 0.0, np.array([94, 95], dtype=np.int64), 40, scored=m.ScorerChoice(
        choice=1, decided=True, goal=(3, 5), features=np.arange(12, dtype=np.float32).reshape(4, 3),
        mask=np.array([1, 1, 0, 0], np.float32))),
]


def scorer_block(mm: int = 2, n: int = 2, k: int = 4, f: int = 3, sd: int = 5, seed: int = 0) -> m.ScorerTransitions:
    """A block of ``mm`` scorer transitions with random values and masks."""
    rng = np.random.default_rng(seed)
    mask = (rng.random((mm, n, k)) < 0.7).astype(np.float32)
    return m.ScorerTransitions(
        arena=3, seq=10, episode=1, m=mm, n=n, k=k, f=f, state_dim=sd, state=rng.normal(size=(mm, sd)),
        feats=rng.normal(size=(mm, n, k, f)), mask=mask, action=rng.normal(size=(mm, n, f)),
        rewards=rng.normal(size=(mm, n)), next_state=rng.normal(size=(mm, sd)),
        next_feats=rng.normal(size=(mm, n, k, f)), next_mask=mask, done=np.zeros(mm, np.float32),
        decided=np.ones((mm, n), np.float32), versions=[[7] * n] * mm)


def scorer_weights(seed: int = 0, prior: bool = True) -> m.ScorerWeights:
    from agents.scorer_numpy import param_shapes

    rng = np.random.default_rng(seed)
    arrays = {name: rng.normal(size=shape) for name, shape in param_shapes(9, 8).items()}
    return m.scorer_weights_message(4, 1, arrays, list(rng.normal(size=9)) if prior else None, 12)


SAMPLES += [scorer_block(), scorer_weights(), scorer_weights(1, prior=False)]

TRAINING_KINDS = (m.Decide, m.Plan, m.Transition, m.EpisodeEnd, m.Weights, m.Ack, m.ScorerTransitions,
                  m.ScorerWeights)


def same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    if isinstance(a, list) and a and isinstance(a[0], np.ndarray | msgspec.Struct):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, m.Cells):
        return np.array_equal(a.index, b.index) and np.array_equal(a.state, b.state)
    if isinstance(a, dict) and a and isinstance(next(iter(a.values())), msgspec.Struct):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, msgspec.Struct):
        return all(same(getattr(a, f), getattr(b, f)) for f in a.__struct_fields__)
    return a == b


@pytest.mark.parametrize("sample", SAMPLES, ids=lambda s: type(s).__name__)
def test_round_trip(sample) -> None:
    raw = m.encode(sample)
    back = m.decode(raw, type(sample), n_cells=N, shape=SHAPE)
    assert same(sample, back)


def test_cells_are_compact() -> None:
    n = 1000
    raw = m.encode(m.Action(1, 0, (1, 1), None, cells(np.arange(n), np.zeros(n)), 0))
    assert len(raw) < 5 * n + 100  # 4 bytes of index + 1 byte of state per cell


def packed(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def good_action(**changes) -> dict:
    d = {"v": m.SCHEMA_VERSION, "t": "action", "seq": 1, "robot": 0, "move": [1, 1], "goal": None,
         "delta": [b"", b""], "decisions": 0}
    d.update(changes)
    return d


BAD_ACTIONS = {
    "wrong version": good_action(v=99),
    "no version": {k: v for k, v in good_action().items() if k != "v"},
    "wrong type": good_action(t="tick"),
    "missing field": {k: v for k, v in good_action().items() if k != "move"},
    "negative seq": good_action(seq=-1),
    "bool as int": good_action(seq=True),
    "float pose": good_action(move=[1.5, 2]),
    "nan pose": good_action(move=[math.nan, 2]),
    "pose outside": good_action(move=[20, 0]),
    "negative pose": good_action(move=[-1, 0]),
    "pose wrong length": good_action(move=[1, 2, 3]),
    "robot id too large": good_action(robot=10**9),
    "delta not bytes": good_action(delta=[[1, 2], [0, 0]]),
    "delta lengths differ": good_action(delta=[b"\x00\x00\x00\x00", b""]),
    "delta index out of range": good_action(delta=[np.array([N], "<u4").tobytes(), b"\x00"]),
    "delta bad state": good_action(delta=[np.array([3], "<u4").tobytes(), b"\x07"]),
    "delta state 3 among good ones": good_action(delta=[np.array([3, 4, 5], "<u4").tobytes(), b"\x00\x03\x02"]),
    "delta ragged bytes": good_action(delta=[b"\x00\x00\x00", b"\x00"]),
}


@pytest.mark.parametrize("name", sorted(BAD_ACTIONS))
def test_bad_action_rejected(name: str) -> None:
    with pytest.raises(m.MessageError):
        m.decode(packed(BAD_ACTIONS[name]), m.Action, n_cells=N, shape=SHAPE)


def test_decoded_states_are_a_read_only_view_of_the_message() -> None:
    a = m.decode(packed(good_action(delta=[np.array([3, 4], "<u4").tobytes(), b"\x02\x01"])), m.Action,
                 n_cells=N, shape=SHAPE)
    assert a.delta.state.tolist() == [2, 1] and a.delta.index.dtype == np.int64
    with pytest.raises(ValueError):
        a.delta.state[0] = 0


def test_decode_one_of_several_types() -> None:
    """A key that carries two kinds (transitions and episode ends) decodes either, and only those."""
    end = m.EpisodeEnd(3, 2, 812.5, 0.97, None, 0.12, 100, 2.5)
    assert m.decode(m.encode(end), (m.Transition, m.EpisodeEnd)) == end
    with pytest.raises(m.MessageError, match="expected 'transition' or 'episode'"):
        m.decode(m.encode(m.Ack(1, {0: 0})), (m.Transition, m.EpisodeEnd))


def test_not_a_map_and_garbage_rejected() -> None:
    for raw in (b"", b"\xc1", b"\xff" * 10, packed([1, 2, 3]), packed("hello"), packed(None), b"\x92\x01"):
        with pytest.raises(m.MessageError):
            m.decode(raw, m.Action, n_cells=N, shape=SHAPE)


def test_oversized_rejected_before_parsing() -> None:
    with pytest.raises(m.MessageError, match="exceeds"):
        m.decode(b"\x00" * (m.MAX_MESSAGE_BYTES + 1), m.Tick)


def test_huge_declared_lengths_rejected() -> None:
    # A msgpack array header claiming four billion elements must not allocate them.
    with pytest.raises(m.MessageError):
        m.decode(b"\xdd\xff\xff\xff\xff", m.Action)


def test_map_snapshot_validation() -> None:
    bad = {"v": m.SCHEMA_VERSION, "t": "map", "shape": SHAPE, "cells": bytes(N - 1), "step": 0}
    with pytest.raises(m.MessageError):
        m.decode(packed(bad), m.MapSnapshot)
    bad["cells"] = bytes([5]) * N
    with pytest.raises(m.MessageError):
        m.decode(packed(bad), m.MapSnapshot)
    bad.update(cells=bytes(N), shape=[0, 30])
    with pytest.raises(m.MessageError):
        m.decode(packed(bad), m.MapSnapshot)


def test_unknown_control_command() -> None:
    with pytest.raises(m.MessageError):
        m.decode(packed({"v": m.SCHEMA_VERSION, "t": "control", "command": "format_disk", "robot": -1}), m.Control)


def test_random_bytes_never_raise_anything_but_message_error() -> None:
    rng = np.random.default_rng(0)
    valid = [m.encode(s) for s in SAMPLES]
    for i in range(3000):
        if i % 2:
            raw = rng.bytes(int(rng.integers(0, 200)))
        else:  # flip bytes of a valid message: near-valid msgpack is the nastiest input
            raw = bytearray(valid[i % len(valid)])
            for _ in range(int(rng.integers(1, 4))):
                raw[int(rng.integers(0, len(raw)))] = int(rng.integers(0, 256))
        for kind in (m.Tick, m.Action, m.Hello, m.Status, m.Control, m.MapSnapshot, m.Result, *TRAINING_KINDS):
            with contextlib.suppress(m.MessageError):  # anything else propagates and fails the test
                m.decode(bytes(raw), kind, n_cells=N, shape=SHAPE)


def test_run_names_and_keys() -> None:
    assert m.key("r1", "robot", 3, "tick") == "fleet/r1/robot/3/tick"
    for bad in ("", "a/b", "a*", "x" * 65, "spa ce"):
        with pytest.raises(ValueError):
            m.check_run_name(bad)


def actor_weights(seed: int) -> m.Weights:
    rng = np.random.default_rng(seed)
    return m.weights_message(7, 1, "maddpg", 24, [rng.normal(size=(8, 6)), rng.normal(size=(1, 8))],
                             [rng.normal(size=8), rng.normal(size=1)])


def test_weights_round_trip_and_checksum() -> None:
    w = actor_weights(0)
    assert same(w, m.decode(m.encode(w), m.Weights))
    obj = msgpack.unpackb(m.encode(w))
    layer = bytearray(obj["layers"][0][1])
    layer[5] ^= 1  # one flipped bit in a weight
    obj["layers"][0][1] = bytes(layer)
    with pytest.raises(m.MessageError, match="sha256"):
        m.decode(msgpack.packb(obj), m.Weights)
    obj = msgpack.unpackb(m.encode(w))
    obj["layers"][0][0] = [9, 6]  # a shape that does not fit the bytes
    with pytest.raises(m.MessageError, match="bytes of float32"):
        m.decode(msgpack.packb(obj), m.Weights)


def test_transition_validation() -> None:
    t = next(s for s in SAMPLES if isinstance(s, m.Transition))
    obj = msgpack.unpackb(m.encode(t))
    bad_nan = dict(obj, rewards=np.array([np.nan, 1.0], "<f4").tobytes())
    short = dict(obj, obs=obj["obs"][:-4])
    wrong_versions = dict(obj, versions=[1])
    for bad in (bad_nan, short, wrong_versions):
        with pytest.raises(m.MessageError):
            m.decode(msgpack.packb(bad), m.Transition)


def test_plan_path_bounded_by_the_receivers_map() -> None:
    with pytest.raises(m.MessageError, match="outside"):
        m.decode(m.encode(m.Plan(1, 0, 0, 0.0, np.array([N]), 0)), m.Plan, n_cells=N)
    with pytest.raises(m.MessageError):
        m.decode(m.encode(m.Plan(1, 0, 0, 0.0, np.array([1]), 0)).replace(b"action", b"actiom"), m.Plan)


# ----------------------------------------------------------------------------- keys

_RUNS = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
_IDS = st.integers(0, 10**9)


@given(run=_RUNS, template=st.sampled_from(m.KEY_TEMPLATES), ident=_IDS)
def test_parse_key_inverts_key(run: str, template: tuple[str, ...], ident: int) -> None:
    k = m.key(run, *(ident if p == m.ID else p for p in template))
    parsed = m.parse_key(k)
    has_id = m.ID in template
    assert parsed == m.ParsedKey(run, "/".join(p for p in template if p != m.ID), ident if has_id else None)
    assert m.KINDS[parsed.kind] == template
    assert parsed.key() == k


def test_parse_key_examples() -> None:
    assert m.parse_key("fleet/r1/robot/3/action") == ("r1", "robot/action", 3)
    assert m.parse_key("fleet/train-a2/robot/0/plan").run == "train-a2"
    assert m.parse_key("fleet/train/alive/arena/7").id == 7
    assert m.parse_key("fleet/r/control") == ("r", "control", None)
    assert len(m.KINDS) == len(m.KEY_TEMPLATES)  # every kind names one template


@pytest.mark.parametrize("k", [
    "", "fleet", "fleet/r", "fleet/r/", "other/r/control", "fleet//control", "fleet/a b/control",
    "fleet/r/robot/x/action", "fleet/r/robot/-1/action", "fleet/r/robot/07/action", "fleet/r/robot/+7/action",
    "fleet/r/robot/*/action", "fleet/r/robot/1/unknown", "fleet/r/robot/1", "fleet/r/robot/1/action/x",
    "fleet/r/world", "fleet/r/world/map/x", "fleet/r/alive/robot", "fleet/r/train/weights", "fleet/r/control/1",
    "fleet/r/robot/\u0663/action", "@ros2_lv/0/robot/1/action",
])
def test_parse_key_rejects_foreign_keys(k: str) -> None:
    with pytest.raises(m.MessageError):
        m.parse_key(k)


@given(st.text(st.sampled_from("fleet/rob0t1acin-_*"), max_size=40))
def test_parse_key_accepts_only_what_key_writes(text: str) -> None:
    try:
        parsed = m.parse_key(text)
    except m.MessageError:
        return
    assert parsed.key() == text


def test_rejections_carry_a_code() -> None:
    """Receivers count rejections by :class:`ErrorCode` (a bounded set), not by their English text."""
    e = m.ErrorCode
    cases = {
        b"\x00" * (m.MAX_MESSAGE_BYTES + 1): e.TOO_LARGE,
        b"\xc1": e.NOT_MSGPACK,
        b"\xdf\xff\xff\xff\xff": e.NOT_MSGPACK,  # a map header claiming four billion entries, cut short
        packed([1, 2]): e.NOT_A_MAP,
        packed(good_action(v=99)): e.BAD_VERSION,
        packed({k: v for k, v in good_action().items() if k != "v"}): e.BAD_VERSION,
        packed(good_action(t="nonsense")): e.UNKNOWN_TYPE,
        packed(good_action(t=["action"])): e.UNKNOWN_TYPE,
        packed(good_action(t="tick")): e.WRONG_TYPE,
        packed(good_action(seq=True)): e.BAD_FIELD,
        packed({k: v for k, v in good_action().items() if k != "move"}): e.BAD_FIELD,
        packed(good_action(delta=[np.array([3], "<u4").tobytes(), b"\x07"])): e.BAD_FIELD,
        packed(good_action(move=[20, 0])): e.OUT_OF_BOUNDS,
        packed(good_action(delta=[np.array([N], "<u4").tobytes(), b"\x00"])): e.OUT_OF_BOUNDS,
    }
    for raw, code in cases.items():
        with pytest.raises(m.MessageError) as info:
            m.decode(raw, m.Action, n_cells=N, shape=SHAPE)
        assert info.value.code is code, (raw[:40], info.value)
    obj = msgpack.unpackb(m.encode(actor_weights(0)))
    obj["layers"][0][1] = bytes(len(obj["layers"][0][1]))
    with pytest.raises(m.MessageError) as info:
        m.decode(msgpack.packb(obj), m.Weights)
    assert info.value.code is e.BAD_CHECKSUM
    with pytest.raises(m.MessageError) as info:
        m.parse_key("fleet/r/robot/07/action")
    assert info.value.code is e.BAD_KEY
    assert m.MessageError("a receiver's own refusal").code is e.REFUSED


@given(mm=st.integers(1, 5), n=st.integers(1, 4), k=st.integers(1, 6), f=st.integers(1, 9), sd=st.integers(1, 7),
       seed=st.integers(0, 2**16))
def test_scorer_transitions_round_trip_any_shape(mm: int, n: int, k: int, f: int, sd: int, seed: int) -> None:
    t = scorer_block(mm, n, k, f, sd, seed)
    back = m.decode(m.encode(t), m.ScorerTransitions)
    assert same(t, back)
    assert back.feats.shape == (mm, n, k, f) and back.feats.dtype == np.float32


def test_scorer_transitions_rejected() -> None:
    obj = msgpack.unpackb(m.encode(scorer_block()))
    not_binary = dict(obj, mask=(np.full(obj["m"] * obj["n"] * obj["k"], 0.5, "<f4")).tobytes())
    bad_nan = dict(obj, rewards=np.array([np.nan, 1, 1, 1], "<f4").tobytes())
    short = dict(obj, feats=obj["feats"][:-4])
    huge = dict(obj, m=m.MAX_BLOCK + 1)
    no_room = dict(obj, k=m.MAX_CANDIDATES, f=m.MAX_FEATURES)  # declared shapes the bytes do not fill
    wrong_versions = dict(obj, versions=[[1]])
    as_bool = dict(obj, seq=True)
    for bad in (not_binary, bad_nan, short, huge, no_room, wrong_versions, as_bool):
        with pytest.raises(m.MessageError):
            m.decode(msgpack.packb(bad), m.ScorerTransitions)


def test_scorer_weights_checksum_and_shapes() -> None:
    w = scorer_weights()
    obj = msgpack.unpackb(m.encode(w))
    data = bytearray(obj["params"]["q_w"][1])
    data[3] ^= 1  # one flipped bit in a weight
    tampered = {**obj, "params": {**obj["params"], "q_w": [obj["params"]["q_w"][0], bytes(data)]}}
    other_prior = dict(obj, prior=[0.0] * 9)
    missing = {**obj, "params": {k: v for k, v in obj["params"].items() if k != "o_b"}}
    wrong_shape = {**obj, "params": {**obj["params"], "e2_b": [[4], bytes(16)]}}
    for bad, code in ((tampered, m.ErrorCode.BAD_CHECKSUM), (other_prior, m.ErrorCode.BAD_CHECKSUM),
                      (missing, m.ErrorCode.BAD_FIELD), (wrong_shape, m.ErrorCode.BAD_FIELD)):
        with pytest.raises(m.MessageError) as exc:
            m.decode(msgpack.packb(bad), m.ScorerWeights)
        assert exc.value.code == code


def test_scorer_choice_must_be_a_real_candidate() -> None:
    plan = next(s for s in SAMPLES if isinstance(s, m.Plan) and s.scored is not None)
    obj = msgpack.unpackb(m.encode(plan))
    for choice in (2, 4):  # padding, and past the candidates
        with pytest.raises(m.MessageError):
            m.decode(msgpack.packb({**obj, "scored": {**obj["scored"], "choice": choice}}), m.Plan)
    with pytest.raises(m.MessageError, match="outside"):  # a goal off the receiver's map
        m.decode(msgpack.packb({**obj, "scored": {**obj["scored"], "goal": [25, 1]}}), m.Plan, shape=SHAPE)
    decide = next(s for s in SAMPLES if isinstance(s, m.Decide) and s.scorer is not None)
    obj = msgpack.unpackb(m.encode(decide))
    with pytest.raises(m.MessageError, match="outside"):
        m.decode(msgpack.packb({**obj, "scorer": {**obj["scorer"], "mates": [[25, 1]]}}), m.Decide, shape=SHAPE)
