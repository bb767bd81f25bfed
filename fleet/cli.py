"""The ``fleet`` command line.

``fleet explore`` runs one whole exploration in this process and writes its outputs;
``fleet maps`` lists the bundled maps. Run ``fleet <command> --help`` for options.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from agents.explore import ExploreConfig, Explorer
from agents.policies import POLICIES, make_policy
from fleet import report
from world.grid import Cell
from world.maps import MapError, bundled_maps, check_starts, load_map, random_starts
from world.sensor import DEFAULT_RANGE
from world.sim import World, WorldConfig

DEFAULT_MAP = "office"


def parse_cell(text: str) -> Cell:
    """``"60,60"`` -> (60, 60)."""
    try:
        r, c = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ROW,COL (two integers), got {text!r}") from None
    return r, c


def positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet", description="Decentralized multi-robot exploration.")
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("explore", help="run one exploration in this process",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    e.add_argument("--map", default=DEFAULT_MAP,
                   help="a map file (.yaml map_server, .pgm, .png) or a bundled map name (see 'fleet maps')")
    e.add_argument("--robots", type=positive_int, default=2, help="number of robots")
    e.add_argument("--starts", type=parse_cell, nargs="+", metavar="R,C",
                   help="start cells (row,col), one per robot; default: drawn from the free cells by the seed")
    e.add_argument("--policy", default="greedy", choices=sorted(POLICIES), help="exploration policy")
    e.add_argument("--seed", type=int, default=0, help="seed for the start cells")
    e.add_argument("--out", type=Path, help="output folder (default runs/<map>-<policy>-s<seed>)")
    e.add_argument("--json", action="store_true", help="print the metrics JSON as the last line of stdout")
    e.add_argument("--sensor-range", type=positive_int, default=DEFAULT_RANGE, help="sensor range in cells")
    e.add_argument("--fusion-period", type=int, default=1, help="steps between map fusions (0: never)")
    e.add_argument("--min-frontier", type=positive_int, default=5, help="minimum frontier cluster size")
    e.add_argument("--redecide-distance", type=float, default=0.0,
                   help="also re-decide after this many cells of travel (0: off)")
    e.add_argument("--target-coverage", type=float, default=0.98, help="coverage that ends the run")
    e.add_argument("--max-steps", type=int, default=0, help="step limit (0: derived from the map size)")
    e.add_argument("--keep-largest", action="store_true",
                   help="if free space is not connected, keep its largest component")
    e.add_argument("--no-plot", action="store_true", help="skip map.png and coverage.png")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=cmd_explore)

    m = sub.add_parser("maps", help="list the bundled maps")
    m.set_defaults(func=cmd_maps)
    return p


def cmd_maps(args: argparse.Namespace) -> int:
    for name, path in bundled_maps().items():
        truth = load_map(path)
        print(f"{name:20s} {truth.shape[0]}x{truth.shape[1]}  {path}")
    return 0


def cmd_explore(args: argparse.Namespace) -> int:
    truth = load_map(args.map, keep_largest=args.keep_largest)
    if args.starts:
        if len(args.starts) != args.robots:
            raise MapError(f"--starts gives {len(args.starts)} cells for {args.robots} robots")
        starts = list(args.starts)
        check_starts(truth, starts)
    else:
        starts = random_starts(truth, args.robots, np.random.default_rng(args.seed))
    out = args.out or Path("runs") / f"{truth.name}-{args.policy}-s{args.seed}"
    out.mkdir(parents=True, exist_ok=True)

    world = World(truth, starts, WorldConfig(args.sensor_range, args.fusion_period))
    policies = [make_policy(args.policy, min_frontier_size=args.min_frontier) for _ in starts]
    config = ExploreConfig(args.target_coverage, args.max_steps, args.redecide_distance)
    explorer = Explorer(world, policies, config)
    result = explorer.run(progress=_progress_bar(args.quiet, args.target_coverage))

    metrics = result.to_dict()
    metrics.update({"map": str(args.map), "map_name": truth.name, "map_shape": list(truth.shape),
                    "policy": args.policy, "seed": args.seed, "starts": [list(s) for s in starts],
                    "sensor_range": args.sensor_range, "fusion_period": args.fusion_period,
                    "resolution": truth.resolution})
    report.write_metrics(out, metrics)
    report.write_trajectories(out, result.trails)
    report.write_curve(out, result.curve)
    if not args.no_plot:
        title = (f"{truth.name}, {args.policy}, {len(starts)} robots: coverage {metrics['coverage']:.1%}, "
                 f"D={metrics['distance']:.0f}, S_o={metrics['overlap']:.1%}")
        report.plot_map(out / "map.png", world.known_map(), result.trails, title)
        report.plot_curves(out / "coverage.png", {args.policy: result.curve}, title)
    _summary(metrics, out, to=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(report._jsonable(metrics)))
    if result.reason == "interrupted":
        return 130
    return 0 if result.reason in ("coverage", "no_reachable_frontier") else 1


def _progress_bar(quiet: bool, target: float):
    """A tqdm bar of coverage (percent) on stderr, or ``None``."""
    if quiet or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    bar = tqdm(total=round(100 * target), unit="%", desc="coverage", file=sys.stderr, leave=False)

    def update(coverage: float, step: int) -> None:
        bar.n = min(round(100 * coverage), bar.total)
        bar.set_postfix_str(f"step {step}", refresh=False)
        bar.refresh()
        if coverage >= target:
            bar.close()

    return update


def _fmt(v: float | None, unit: str = "") -> str:
    return "-" if v is None else f"{v:.1f}{unit}"


def _summary(m: dict, out: Path, to) -> None:
    print(f"{m['reason']}: coverage {m['coverage']:.1%} after {m['steps']} steps, {m['wall_s']:.2f} s", file=to)
    print(f"D90 {_fmt(m['d90'])}  D98 {_fmt(m['d98'])} cells  overlap S_o {m['overlap']:.1%}  "
          f"decisions {m['decisions']}", file=to)
    for r in m["robots"]:
        print(f"  robot {r['id']}: path {r['path_length']:.1f} cells, observed {r['cells_observed']} cells",
              file=to)
    print(f"outputs in {out}/", file=to)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except MapError as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fleet: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
