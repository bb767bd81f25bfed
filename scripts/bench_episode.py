"""Benchmark: one whole exploration episode in one process, on one core.

Default: the paper's setting (Explore-Bench ``room``, 2 robots at (60,60) and
(150,150), 35-cell sensor, greedy, to 98%). Prints the wall time of each repeat
(after one warm-up run) and the metrics; ``--policy all`` runs every policy in turn,
repeats interleaved, and prints one table with each median against greedy's.

    python scripts/bench_episode.py [--policy greedy|all] [--repeats 10] [--map PATH]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

from agents.explore import Explorer
from agents.policies import POLICIES, make_policy
from world.maps import load_map
from world.sim import World

ROOT = Path(__file__).resolve().parents[1]
ROOM = ROOT.parent / "shared" / "maps" / "explore-bench" / "room.yaml"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", default=str(ROOM))
    p.add_argument("--policy", default="greedy", choices=[*sorted(POLICIES), "all"])
    p.add_argument("--starts", default="60,60 150,150", help="space-separated R,C cells")
    p.add_argument("--repeats", type=int, default=10)
    args = p.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core, as the target says
    truth = load_map(args.map)
    starts = [tuple(int(v) for v in s.split(",")) for s in args.starts.split()]

    def episode(policy: str):
        world = World(truth, starts)
        explorer = Explorer(world, [make_policy(policy, robot=u) for u in range(len(starts))])
        t0 = time.perf_counter()
        result = explorer.run()
        return time.perf_counter() - t0, result

    if args.policy == "all":
        names = [n for n in POLICIES if n != "learned"]  # `learned` is maddpg's actors by another name
        times: dict[str, list[float]] = {n: [] for n in names}
        for n in names:
            episode(n)  # warm-up: first-touch allocations and caches
        for _ in range(args.repeats):  # interleaved, so every policy sees the same moments of the machine
            for n in names:
                times[n].append(episode(n)[0])
        greedy = statistics.median(times["greedy"])
        print(f"map {truth.name}, {len(starts)} robots, one core, median of {args.repeats} episodes, "
              f"{time.strftime('%Y-%m-%d')}; python scripts/bench_episode.py --policy all --repeats {args.repeats}")
        print("| policy | episode wall s (median) | min - max | vs greedy |\n|---|---|---|---|")
        for n in names:
            med = statistics.median(times[n])
            print(f"| {n} | {med:.3f} | {min(times[n]):.3f} - {max(times[n]):.3f} | {med / greedy:.1f}x |")
        return
    episode(args.policy)  # warm-up: first-touch allocations and caches
    times = []
    for _ in range(args.repeats):
        wall, result = episode(args.policy)
        times.append(wall)
    m = result.to_dict()
    print(f"map {truth.name} {truth.shape[0]}x{truth.shape[1]}, {len(starts)} robots, policy {args.policy}, one core")
    print(f"episode wall s: min {min(times):.3f}  median {statistics.median(times):.3f}  max {max(times):.3f}"
          f"  ({args.repeats} repeats)")
    print(f"reason {m['reason']}  steps {m['steps']}  coverage {m['coverage']:.3f}  D90 {m['d90']:.1f}  "
          f"D98 {m['d98']:.1f}  S_o {m['overlap']:.3f}  decisions {m['decisions']}  "
          f"decision time {1e3 * m['decision_s'] / max(m['decisions'], 1):.3f} ms each")
    print(f"Explore-Bench figure: robot 0 moves to 90% {m['explore_bench_robot0_moves_90']}, "
          f"to 98% {m['explore_bench_robot0_moves_98']}")


if __name__ == "__main__":
    main()
