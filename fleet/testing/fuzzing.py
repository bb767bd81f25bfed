"""Malformed traffic for robustness tests: every kind of bad message the fleet must survive.

:func:`payloads` builds, for one run, a list of (kind, key, bytes): random bytes,
valid msgpack of the wrong shape, wrong schema versions, oversized messages and
arrays, NaN and out-of-map poses, cell indices out of range, a move through a wall,
forged robot ids, and (from sniffed real traffic) replayed and reordered actions.
"""

from __future__ import annotations

import msgpack
import numpy as np

from fleet import messages as m

KINDS = ("random_bytes", "wrong_shape", "wrong_version", "oversized", "bad_pose", "bad_cells", "wall_move",
         "forged_id", "replay", "truncated")


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _action(seq: int, robot: int, move, cells=(b"", b"")) -> dict:
    return {"v": m.SCHEMA_VERSION, "t": "action", "seq": seq, "robot": robot, "move": move, "goal": None,
            "delta": list(cells), "decisions": 0}


def payloads(run: str, robots: int, shape: tuple[int, int], rng: np.random.Generator,
             sniffed: list[tuple[str, bytes]] = (), huge: bool = True) -> list[tuple[str, str, bytes]]:
    """One round of bad messages for every key of ``run`` (``sniffed``: real (key, payload) pairs).

    ``huge``: include the messages just over :data:`~fleet.messages.MAX_MESSAGE_BYTES` (64 MiB each; a long
    fuzz sends them once a run, not every round).
    """
    h, w = shape
    keys = [m.key(run, "control"), m.key(run, "world", "status"), m.key(run, "world", "result"),
            m.key(run, "world", "view")]
    for u in range(robots):
        keys += [m.key(run, "robot", u, k) for k in ("action", "hello", "tick")]
    out: list[tuple[str, str, bytes]] = []

    def add(kind: str, payload: bytes, only: list[str] | None = None) -> None:
        for k in only or keys:
            out.append((kind, k, payload))

    add("random_bytes", rng.bytes(int(rng.integers(1, 200))))
    add("wrong_shape", _pack([1, 2, 3]))
    add("wrong_shape", _pack({"v": m.SCHEMA_VERSION, "t": "action", "seq": "x"}))
    add("wrong_version", _pack(_action(0, 0, [1, 1]) | {"v": 999}))
    if huge:
        add("oversized", b"\x00" * (m.MAX_MESSAGE_BYTES + 1), only=keys[:3] + [m.key(run, "robot", 0, "action")])
    add("oversized", b"\xdd\xff\xff\xff\xff")  # an array header claiming four billion items
    for u in range(robots):
        action_key = [m.key(run, "robot", u, "action")]
        add("bad_pose", _pack(_action(0, u, [float("nan"), 1.0])), only=action_key)
        add("bad_pose", _pack(_action(0, u, [h + 5, w + 5])), only=action_key)
        add("bad_pose", _pack(_action(0, u, [-1, 0])), only=action_key)
        far = np.array([h * w + 7], "<u4").tobytes()
        add("bad_cells", _pack(_action(0, u, [1, 1], (far, b"\x00"))), only=action_key)
        add("bad_cells", _pack(_action(0, u, [1, 1], (b"\x00\x00\x00\x00", b"\x09"))), only=action_key)
        add("forged_id", _pack(_action(0, (u + 1) % robots, [1, 1])), only=action_key)
        add("forged_id", m.encode(m.Hello((u + 1) % robots, "greedy", False, (1, 1), 1)),
            only=[m.key(run, "robot", u, "hello")])
    for key, raw in sniffed:
        try:
            real = m.decode(raw, m.Action)
        except m.MessageError:
            continue
        add("replay", raw, only=[key])  # the same action again: already answered
        if real.move is not None:  # the same tick answered with a jump across the map (through walls)
            jump = (min(real.move[0] + 40, h - 1), min(real.move[1] + 40, w - 1))
            add("wall_move", m.encode(m.Action(real.seq, real.robot, jump, None, m.Cells.empty(), 0)), only=[key])
    if len(sniffed) > 1:  # reordered: an older action after a newer one
        add("replay", sniffed[0][1], only=[sniffed[0][0]])
    add("truncated", m.encode(m.Status(1, 0.5, 1.0, [0], 1.0))[:-4])
    return out


TRAINING_KINDS = ("random_bytes", "wrong_shape", "wrong_version", "oversized", "bad_values", "bad_dims",
                  "forged_id", "tampered_weights", "replay", "truncated")


def training_payloads(run: str, arenas: list[int], robots: int, rng: np.random.Generator,
                      sniffed: list[tuple[str, bytes]] = ()) -> list[tuple[str, str, bytes]]:
    """One round of bad messages for every key of a distributed training run (``sniffed``: real transitions)."""
    keys = [m.key(run, "train", k) for k in ("ack", "control")]
    for a in arenas:
        keys.append(m.key(run, "train", "transition", a))
        keys += [m.key(f"{run}-a{a}", "robot", u, k) for u in range(robots) for k in ("decide", "plan")]
    keys += [m.key(run, "train", "weights", u) for u in range(robots)]
    out: list[tuple[str, str, bytes]] = []

    def add(kind: str, payload: bytes, only: list[str] | None = None) -> None:
        for k in only or keys:
            out.append((kind, k, payload))

    add("random_bytes", rng.bytes(int(rng.integers(1, 200))))
    add("wrong_shape", _pack({"v": m.SCHEMA_VERSION, "t": "transition", "obs": 5}))
    add("wrong_version", _pack({"v": 0, "t": "ack", "updates": 1, "seqs": []}))
    add("oversized", b"\xdd\xff\xff\xff\xff")
    add("truncated", m.encode(m.Ack(3, {0: 1}))[:-2])
    n, d, sd = robots, 6, 8
    good = m.Transition(arenas[0], 0, 0, 0, np.zeros((n, d)), np.zeros(sd), np.zeros(n), np.zeros(n),
                        np.zeros((n, d)), np.zeros(sd), False, [0] * n)
    raw = msgpack.unpackb(m.encode(good))
    tkeys = [m.key(run, "train", "transition", a) for a in arenas]
    add("bad_values", _pack(raw | {"rewards": np.array([np.nan] * n, "<f4").tobytes()}), only=tkeys)
    add("bad_dims", m.encode(good), only=tkeys)  # well formed, but not this trainer's observation size
    add("bad_dims", _pack(raw | {"obs": raw["obs"][:-4]}), only=tkeys)
    if len(arenas) > 1:  # an arena's transition on another arena's key
        add("forged_id", m.encode(good), only=[tkeys[1]])
    w = m.weights_message(1, 0, "maddpg", 4, [np.ones((4, 66)), np.ones((1, 4))], [np.zeros(4), np.zeros(1)])
    tampered = msgpack.unpackb(m.encode(w))
    tampered["layers"][0][1] = bytes(len(tampered["layers"][0][1]))
    add("tampered_weights", _pack(tampered), only=[m.key(run, "train", "weights", u) for u in range(robots)])
    for a in arenas:
        for u in range(robots):
            add("forged_id", m.encode(m.Plan(0, (u + 1) % robots, 0, 0.0, np.zeros(0, np.int64), 0)),
                only=[m.key(f"{run}-a{a}", "robot", u, "plan")])
    for key, payload in sniffed:
        add("replay", payload, only=[key])  # a real transition again: already learned from
    return out
