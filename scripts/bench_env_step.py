"""Benchmark: the training environments' step, without learning: E environments stepped together under seeded
random actions (moving, sensing, fusion, rewards, observations and each robot's frontier choice).

Prints the median milliseconds per step of all E environments over ``--repeats`` runs of ``--steps`` steps
(after a warm-up), with the same command from another checkout in alternation with ``--baseline-tree`` (a
change's before and after in the same minutes).

    python scripts/bench_env_step.py [--envs 8] [--steps 300] [--repeats 3] [--baseline-tree CHECKOUT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOM = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench" / "room.yaml"


def measure(map_path: str, envs: int, steps: int, seed: int) -> float:
    """Milliseconds per step of ``envs`` environments on ``map_path``, 2 robots, after 50 warm-up steps."""
    import numpy as np

    from agents.env import ExplorationEnv, parallel_env
    from agents.vector_env import VectorEnv

    env = parallel_env(map=map_path, n_robots=2, seed=seed)
    venv = VectorEnv([env] + [ExplorationEnv(env.maps, env.config, seed=[seed, e]) for e in range(1, envs)])
    venv.reset()
    rng = np.random.default_rng(seed)

    def go(k: int) -> None:
        for _ in range(k):
            venv.step(rng.uniform(-np.pi, np.pi, (envs, 2)).astype(np.float32))

    go(min(50, steps))
    t0 = time.perf_counter()
    go(steps)
    return (time.perf_counter() - t0) / steps * 1e3


def run_once(tree: Path | None, args: argparse.Namespace) -> float:
    """One measurement in a fresh process (from ``tree``, another checkout, if given)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--map", args.map, "--envs", str(args.envs),
           "--steps", str(args.steps), "--seed", str(args.seed), "--once"]
    env = {**os.environ, "PYTHONPATH": str(tree)} if tree else None
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tree)
    if p.returncode != 0:
        raise SystemExit(f"bench_env_step: {' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
    return float(json.loads(p.stdout.strip().splitlines()[-1])["ms_per_step"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", default=str(ROOM))
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--baseline-tree", type=Path, default=None, help="another checkout, measured in alternation")
    p.add_argument("--once", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.envs < 1 or args.steps < 1 or args.repeats < 1:
        p.error("--envs, --steps and --repeats must be at least 1")
    if args.once:
        print(json.dumps({"ms_per_step": measure(args.map, args.envs, args.steps, args.seed)}))
        return
    trees = {"this checkout": None, **({f"{args.baseline_tree}": args.baseline_tree} if args.baseline_tree else {})}
    times: dict[str, list[float]] = {name: [] for name in trees}
    for _ in range(args.repeats):
        for name, tree in trees.items():
            times[name].append(run_once(tree, args))
    print(f"{args.envs} environments of {Path(args.map).stem}, 2 robots, random actions, {args.steps} steps a run")
    print("| tree | ms per step (median) | runs |")
    print("|---|---|---|")
    for name, ts in times.items():
        print(f"| {name} | {statistics.median(ts):.2f} | {', '.join(f'{t:.2f}' for t in ts)} |")


if __name__ == "__main__":
    main()
