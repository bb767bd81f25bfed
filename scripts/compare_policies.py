"""Compare every classical policy on the Explore-Bench maps, in process.

Two robots, 35-cell sensor, to 98%. The paper's setting (``room``, starts (60,60)
and (150,150)) first, then every map in ``--maps`` with ``--seeds`` random free
starts each. Prints markdown tables of D90, D98 (cells) and overlap S_o as mean
+- std, and writes one coverage-vs-distance plot of the paper's setting.

    python scripts/compare_policies.py [--seeds 5] [--plot docs/policies_room.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from agents.explore import Explorer
from agents.policies import CLASSICAL, make_policy
from fleet import report
from world.maps import load_map, random_starts
from world.sim import World

BENCH = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench"


def explore(truth, starts, policy: str) -> dict:
    world = World(truth, starts)
    result = Explorer(world, [make_policy(policy) for _ in starts]).run()
    out = result.to_dict()
    out["curve"] = result.curve
    return out


def fmt(values: list[float | None], pct: bool = False) -> str:
    v = np.array([np.nan if x is None else x for x in values], dtype=float)
    scale = 100 if pct else 1
    text = f"{scale * np.nanmean(v):.1f} +- {scale * np.nanstd(v):.1f}" + ("%" if pct else "")
    missing = int(np.isnan(v).sum())
    return text + (f" ({missing} runs short of 98%)" if missing else "")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--maps", type=Path, default=BENCH)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--plot", type=Path, default=None, help="coverage-vs-distance PNG of the paper's setting")
    args = p.parse_args()
    names = sorted(CLASSICAL)

    room = load_map(args.maps / "room.yaml")
    print("## room, starts (60,60) and (150,150)\n")
    print("| policy | D90 | D98 | S_o | steps |")
    print("|---|---|---|---|---|")
    curves = {}
    for name in names:
        r = explore(room, [(60, 60), (150, 150)], name)
        curves[name] = r["curve"]
        print(f"| {name} | {r['d90']:.1f} | {r['d98']:.1f} | {100 * r['overlap']:.1f}% | {r['steps']} |", flush=True)
    if args.plot:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        report.plot_curves(args.plot, curves, "room, 2 robots at (60,60) and (150,150)")

    maps = sorted(args.maps.glob("*.yaml"))
    print(f"\n## {len(maps)} maps x {args.seeds} random start pairs (seeds 0..{args.seeds - 1})\n")
    print("| policy | D90 | D98 | S_o |")
    print("|---|---|---|---|")
    for name in names:
        runs = []
        for path in maps:
            truth = load_map(path)
            for seed in range(args.seeds):
                runs.append(explore(truth, random_starts(truth, 2, np.random.default_rng(seed)), name))
        print(f"| {name} | {fmt([r['d90'] for r in runs])} | {fmt([r['d98'] for r in runs])} | "
              f"{fmt([r['overlap'] for r in runs], pct=True)} |", flush=True)


if __name__ == "__main__":
    main()
