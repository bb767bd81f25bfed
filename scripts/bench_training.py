"""Training throughput, side by side in one run: the paper's schedule, the default one, and distributed training.

Every row is a real ``fleet train`` command on ``room`` (2 robots, the paper's starts),
timed from outside as a whole process (start-up and the final one-episode evaluation
included), and in steady state (between the first and the last logged episode, from
train.csv). ``--baseline-tree`` adds the same command run from another checkout;
``--before-tree`` the default row from another checkout, with the same episodes, just
before this one's (a change's before and after on the same machine in the same minutes).
Distributed rows start a trainer process and K arena processes, each with its robot
processes, and report steady-state transitions and updates per second at the trainer
and the mean policy lag (how many updates old the weights were that a transition
was acted with).

    git worktree add /tmp/base 1c2700c
    (cd /tmp/base && python -c "from setuptools import setup; setup()" build_ext --inplace)
    python scripts/bench_training.py --episodes 60 --arenas 1 2 4 --baseline-tree /tmp/base
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOM = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench" / "room.yaml"


def steady_rates(out: Path) -> dict:
    """Transitions per second between the first and the last logged episode (start-up left out)."""
    with (out / "train.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r.get("wall_s")]
    first, last = rows[0], rows[-1]
    dt = float(last["wall_s"]) - float(first["wall_s"])
    if last.get("transitions"):
        transitions = int(last["transitions"]) - int(first["transitions"])
    else:  # a checkout from before train.csv had the column: one transition per decision step
        transitions = sum(int(r["steps"]) for r in rows[1:])
    lags = [float(r["policy_lag_mean"]) for r in rows[1:] if r.get("policy_lag_mean")]
    return {"steady": transitions / dt, "policy_lag": sum(lags) / len(lags) if lags else 0.0,
            "episodes_per_min": 60 * (len(rows) - 1) / dt,
            "all_transitions": int(last["transitions"]) if last.get("transitions") else
            sum(int(r["steps"]) for r in rows)}


def run(args: argparse.Namespace, out: Path, extra: list[str], episodes: int, tree: Path | None = None) -> dict:
    """One ``fleet train`` process (from ``tree``, another checkout, if given); timed from outside, whole."""
    cmd = [sys.executable, "-m", "fleet.cli", "train", "--map", str(args.map), "--starts", "60,60", "150,150",
           "--episodes", str(episodes), "--eval-every", "1000000", "--eval-episodes", "1", "--seed", "0",
           "--out", str(out), "--quiet", *extra]
    env = {**os.environ, "PYTHONPATH": str(tree)} if tree else None
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tree)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr}")
    r = steady_rates(out)
    return {**r, "wall_s": wall, "end_to_end": r["all_transitions"] / wall}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--map", type=Path, default=ROOM)
    p.add_argument("--episodes", type=int, default=60, help="in-process episodes (distributed: a quarter of this "
                   "per arena, at least 8: they are much slower)")
    p.add_argument("--arenas", type=int, nargs="*", default=[1, 2, 4])
    p.add_argument("--baseline-tree", type=Path, help="another checkout of this project (e.g. a `git worktree` of "
                   "an earlier commit, with its C kernels built) whose in-process training runs first, as it was")
    p.add_argument("--before-tree", type=Path, help="another checkout (e.g. the commit before a change, C kernels "
                   "built) whose default in-process row runs, with the same episodes, just before this checkout's: "
                   "a before/after in one run")
    args = p.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        if args.baseline_tree:
            rev = subprocess.run(["git", "-C", str(args.baseline_tree), "rev-parse", "--short", "HEAD"],
                                 capture_output=True, text=True).stdout.strip()
            results.append((f"in-process, checkout {rev} (its defaults)",
                            run(args, Path(tmp) / "base", [], args.episodes // 3, args.baseline_tree.resolve())))
        results.append(("in-process, the paper's schedule (--paper: 1 env, 1 update per transition)",
                        run(args, Path(tmp) / "paper", ["--paper"], args.episodes // 3)))
        if args.before_tree:
            rev = subprocess.run(["git", "-C", str(args.before_tree), "rev-parse", "--short", "HEAD"],
                                 capture_output=True, text=True).stdout.strip()
            results.append((f"in-process, default, checkout {rev}",
                            run(args, Path(tmp) / "before", [], args.episodes, args.before_tree.resolve())))
        results.append(("in-process, default (8 envs, 1 update per 4 transitions)",
                        run(args, Path(tmp) / "default", [], args.episodes)))
        per_arena = max(args.episodes // 4, 8)
        for k in args.arenas:
            results.append((f"distributed, {k} arena{'s' if k > 1 else ''} (default utd)",
                            run(args, Path(tmp) / f"d{k}", ["--distributed", "--arenas", str(k), "--run",
                                                            f"bench{k}"], per_arena * k)))
    base = results[0][1]
    print(f"training throughput on {args.map.stem}, {time.strftime('%Y-%m-%d')}, {platform.node()} "
          f"({os.cpu_count()} cores, python {platform.python_version()}); command: python "
          f"scripts/bench_training.py {' '.join(sys.argv[1:])}")
    print("| mode | transitions/s, whole process | steady state | vs first row | policy lag | episodes/min |")
    print("|---|---|---|---|---|---|")
    for name, r in results:
        e2e = f"{r['end_to_end']:.1f} ({r['all_transitions']} in {r['wall_s']:.1f} s)"
        print(f"| {name} | {e2e} | {r['steady']:.1f} | {r['end_to_end'] / base['end_to_end']:.2f}x | "
              f"{r['policy_lag']:.1f} | {r['episodes_per_min']:.1f} |")


if __name__ == "__main__":
    main()
