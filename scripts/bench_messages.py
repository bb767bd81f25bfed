"""Benchmark: encode and decode of every fleet message, microseconds per message.

A realistic mix on the Explore-Bench room's 250x250 grid: a tick with a few hundred
sensed and fused cells and 3 teammates, an action with its map delta, a hello, a
status, a control, the fused-map snapshot a joining robot fetches, a result, a
training decide with its cells, a plan, a 4-robot transition, an episode summary, a
3-layer actor's weights and an ack. Each message is encoded and decoded (with the
receiver's map bounds, as the processes decode) ``--n`` times, in ``--repeats``
batches; the best batch is reported (the machine is shared: the minimum is the
least disturbed).

    python scripts/bench_messages.py [--n 2000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from fleet import messages as m

SHAPE = (250, 250)
N_CELLS = SHAPE[0] * SHAPE[1]


def samples() -> list[tuple[str, object]]:
    rng = np.random.default_rng(0)

    def cells(n: int) -> m.Cells:
        return m.Cells(np.sort(rng.choice(N_CELLS, n, replace=False)).astype(np.int64),
                       rng.integers(0, 3, n).astype(np.uint8))

    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    n, obs_dim, state_dim = 4, 76, 304
    mates = {1: (40, 41), 2: (120, 7), 3: (200, 199)}
    return [
        ("tick (300 sensed + 100 fused)", m.Tick(812, 813, 0, SHAPE, (60, 60), cells(300), cells(100), mates,
                                                 {1: (50, 52), 2: (130, 9), 3: (210, 190)}, False)),
        ("action (150-cell delta)", m.Action(813, 0, (60, 61), (80, 90), cells(150), 412)),
        ("hello", m.Hello(3, "greedy", False, (60, 60), 424242)),
        ("status (8 robots)", m.Status(812, 0.734, 1234.5, list(range(8)), 12.75, False, "")),
        ("control", m.Control("kill", 3)),
        ("map snapshot (250x250)", m.MapSnapshot(SHAPE, rng.integers(0, 3, N_CELLS).astype(np.uint8).tobytes(), 812)),
        ("result", m.Result({"coverage": 0.98, "d98": 1251.3, "overlap": 0.271, "steps": 1400,
                             "robots": [{"id": u, "distance": 600.5 + u, "decisions": 300} for u in range(4)]})),
        ("decide (300 cells)", m.Decide(12, 40, 9001, 1, SHAPE, (60, 60), cells(300), 24, 5, 10, 0.314, False,
                                        25.0, 0.0, "egocentric", (1, 4, 16))),
        ("plan (40-cell path)", m.Plan(9001, 1, 12, -1.25, rng.integers(0, N_CELLS, 40).astype(np.int64), 40)),
        ("transition (4 robots)", m.Transition(2, 17, 12, 40, f32(n, obs_dim), f32(state_dim), f32(n), f32(n),
                                               f32(n, obs_dim), f32(state_dim), False, [40, 40, 39, 40])),
        ("episode end", m.EpisodeEnd(2, 12, 812.5, 0.97, 1251.3, 0.12, 1400, 25.5)),
        ("weights (76-64-64-1)", m.weights_message(40, 1, "maddpg", 24, [f32(64, 76), f32(64, 64), f32(1, 64)],
                                                   [f32(64), f32(64), f32(1)], "egocentric", (1, 4, 16))),
        ("ack (4 arenas)", m.Ack(1200, {0: 55, 1: 54, 2: 56, 3: 53})),
    ]


def best_us(fn: Callable[[], object], n: int, repeats: int) -> float:
    """The fastest of ``repeats`` batches of ``n`` calls, in microseconds per call."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=2000, help="calls per batch (default 2000)")
    ap.add_argument("--repeats", type=int, default=5, help="batches; the best is reported (default 5)")
    args = ap.parse_args()
    print("| message | bytes | encode us | decode us |")
    print("|---|---|---|---|")
    total_enc = total_dec = 0.0
    for name, msg in samples():
        raw = m.encode(msg)
        kind = type(msg)
        enc = best_us(lambda msg=msg: m.encode(msg), args.n, args.repeats)
        dec = best_us(lambda raw=raw, kind=kind: m.decode(raw, kind, n_cells=N_CELLS, shape=SHAPE), args.n,
                      args.repeats)
        total_enc, total_dec = total_enc + enc, total_dec + dec
        print(f"| {name} | {len(raw)} | {enc:.1f} | {dec:.1f} |")
    print(f"| all 13, one each | | {total_enc:.1f} | {total_dec:.1f} |")


if __name__ == "__main__":
    main()
