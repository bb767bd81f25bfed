"""Benchmark: one full distance field on the Explore-Bench ``room`` map, by library.

Compares the project's C kernel (``agents.gridsearch.distance_field``) with the
C-backed alternatives the design considered, on the same free cells and start:
``tcod.path.dijkstra2d`` (integer costs 100/141), ``scipy.sparse.csgraph.dijkstra``
(graph building included) and scikit-fmm (an Eikonal solver: a different,
smoother metric). Libraries that are not installed are reported as such
(``pip install tcod scikit-fmm``).

    python scripts/bench_search.py [--repeats 50]
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.sparse import csgraph, csr_matrix

from agents.gridsearch import distance_field, nearest_frontier
from world.maps import load_map
from world.sim import World

ROOM = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench" / "room.yaml"
START = (60, 60)


def scipy_field(free: np.ndarray) -> np.ndarray:
    h, w = free.shape
    idx = np.full(free.shape, -1, dtype=np.int64)
    cells = np.flatnonzero(free)
    idx.ravel()[cells] = np.arange(cells.size)
    pad = np.pad(free, 1)
    rows, cols, weights = [], [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        ok = free & pad[1 + dy: 1 + dy + h, 1 + dx: 1 + dx + w]
        if dy and dx:
            ok &= pad[1 + dy: 1 + dy + h, 1: 1 + w] & pad[1: 1 + h, 1 + dx: 1 + dx + w]
        ys, xs = np.nonzero(ok)
        rows.append(idx[ys, xs])
        cols.append(idx[ys + dy, xs + dx])
        weights.append(np.full(ys.size, math.sqrt(2.0) if dy and dx else 1.0))
    g = csr_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                   shape=(cells.size, cells.size))
    return csgraph.dijkstra(g, directed=False, indices=idx[START])


def tcod_field(free: np.ndarray) -> np.ndarray:
    import tcod

    dist = tcod.path.maxarray(free.shape, dtype=np.int32)
    dist[START] = 0
    tcod.path.dijkstra2d(dist, free.astype(np.int32), 100, 141, out=dist)
    return dist


def fmm_field(free: np.ndarray) -> np.ndarray:
    import skfmm

    phi = np.ones(free.shape)
    phi[START] = -1
    return skfmm.distance(np.ma.MaskedArray(phi, ~free))


def timed(fn: Callable[[], object], repeats: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=50)
    args = p.parse_args()
    truth = load_map(ROOM)
    free = truth.free
    print(f"full distance field from {START} over the {int(free.sum())} free cells of room 250x250")
    candidates = {
        "C two-queue Dijkstra (this project)": lambda: distance_field(truth.cells, START),
        "scipy.sparse.csgraph.dijkstra (+ graph)": lambda: scipy_field(free),
        "tcod.path.dijkstra2d": lambda: tcod_field(free),
        "scikit-fmm (Eikonal)": lambda: fmm_field(free),
    }
    for name, fn in candidates.items():
        try:
            print(f"  {name:42s} {1e3 * timed(fn, args.repeats):7.2f} ms")
        except ImportError as exc:
            print(f"  {name:42s} not installed ({exc.name})")
    world = World(truth, [START, (150, 150)])
    known = world.local_map(0)
    t = timed(lambda: nearest_frontier(known, START, 5), args.repeats * 10)
    print(f"  nearest frontier + path (greedy, first map)  {1e3 * t:7.3f} ms")


if __name__ == "__main__":
    main()
