"""Benchmark: the cost of a decision and of an episode as maps and fleets grow.

For each map size (250 = Explore-Bench ``room``; larger ones from the generator)
and robot count, the fleet explores (greedy) to 50% coverage; then every policy
decides once for every robot on that half-explored map, and the median decision
time is reported. ``survey`` is the full decision work without a policy's choice:
frontier detection + clustering + one full distance field + per-cluster costs.
Then whole greedy episodes to 98% are timed.

    python scripts/bench_decision.py [--sizes 250 1000 2000] [--robots 2 8 32] [--episodes]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from agents.explore import ExploreConfig, Explorer
from agents.navigation import survey
from agents.policies import CLASSICAL, make_policy
from world.generate import generate_indoor
from world.maps import GroundTruth, load_map, random_starts
from world.sim import World

ROOM = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench" / "room.yaml"


def map_of_size(size: int, seed: int) -> GroundTruth:
    if size == 250 and ROOM.exists():
        return load_map(ROOM)
    return GroundTruth(generate_indoor(size, size, seed), 0.1, f"generated{size}")


def half_explored(truth: GroundTruth, n: int, seed: int) -> Explorer:
    world = World(truth, random_starts(truth, n, np.random.default_rng(seed)))
    explorer = Explorer(world, [make_policy("greedy") for _ in range(n)], ExploreConfig(target_coverage=0.5))
    explorer.run()
    return explorer


def time_decisions(explorer: Explorer, policy: str) -> float:
    """Median seconds of one decision of ``policy`` over every robot of the fleet."""
    pol = None if policy == "survey" else make_policy(policy)
    times = []
    for u in range(explorer.world.n):
        obs = explorer.observation(u)
        if pol is None:
            t0 = time.perf_counter()
            survey(obs.known, obs.pose, 5)
        else:
            obs = type(obs)(obs.robot, obs.pose, obs.known,
                            {v: explorer.world.poses[v] for v in range(explorer.world.n) if v != u},
                            {v: b.goal for v, b in enumerate(explorer.brains) if v != u and b.goal is not None})
            t0 = time.perf_counter()
            pol.decide(obs)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[250, 1000, 2000])
    p.add_argument("--robots", type=int, nargs="+", default=[2, 8, 32])
    p.add_argument("--policies", nargs="+", default=["survey", *sorted(CLASSICAL)])
    p.add_argument("--episodes", action="store_true", help="also time whole greedy episodes to 98%%")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    warm = half_explored(map_of_size(250, args.seed), 2, args.seed)
    for name in args.policies:
        time_decisions(warm, name)  # warm-up before timing

    print("median decision time, ms, on a half-explored map")
    print(f"| map | robots | {' | '.join(args.policies)} |")
    print("|---|---|" + "---|" * len(args.policies))
    for size in args.sizes:
        truth = map_of_size(size, args.seed)
        for n in args.robots:
            ex = half_explored(truth, n, args.seed)
            cells = " | ".join(f"{1e3 * time_decisions(ex, name):.2f}" for name in args.policies)
            print(f"| {truth.name} {size}x{size} | {n} | {cells} |", flush=True)

    if args.episodes:
        print("\nwhole greedy episode to 98%")
        print("| map | robots | steps | decisions | wall s | ms per step | D98 | S_o |")
        print("|---|---|---|---|---|---|---|---|")
        for size in args.sizes:
            truth = map_of_size(size, args.seed)
            for n in args.robots:
                world = World(truth, random_starts(truth, n, np.random.default_rng(args.seed)))
                r = Explorer(world, [make_policy("greedy") for _ in range(n)]).run().to_dict()
                d98 = "-" if r["d98"] is None else f"{r['d98']:.0f}"
                print(f"| {truth.name} {size}x{size} | {n} | {r['steps']} | {r['decisions']} | {r['wall_s']:.2f} | "
                      f"{1e3 * r['wall_s'] / max(r['steps'], 1):.2f} | {d98} | {r['overlap']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
