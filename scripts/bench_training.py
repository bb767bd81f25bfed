"""Training throughput, side by side in one run: the paper's schedule, the default one, and distributed training.

Every row is a real ``fleet train`` command on ``room`` (2 robots, the paper's starts).
In-process rows are measured end to end: the whole process, start-up and the final
evaluation included (transitions / wall seconds of the ``--json`` summary), and in
steady state (between the first and the last logged episode, from train.csv).
Distributed rows start a trainer process and K arena processes, each with its robot
processes, and report steady-state transitions and updates per second at the trainer
and the mean policy lag (how many updates old the weights were that a transition
was acted with).

    python scripts/bench_training.py --episodes 60 --arenas 1 2 4
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOM = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench" / "room.yaml"


def steady_rates(out: Path) -> dict:
    """Transitions and updates per second between the first and the last logged episode."""
    with (out / "train.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r.get("wall_s")]
    first, last = rows[0], rows[-1]
    dt = float(last["wall_s"]) - float(first["wall_s"])
    lags = [float(r["policy_lag_mean"]) for r in rows[1:] if r.get("policy_lag_mean")]
    return {"transitions_per_s": (int(last["transitions"]) - int(first["transitions"])) / dt,
            "updates_per_s": (int(last["updates"]) - int(first["updates"])) / dt,
            "policy_lag": sum(lags) / len(lags) if lags else 0.0, "episodes_per_min": 60 * (len(rows) - 1) / dt}


def run(args: argparse.Namespace, out: Path, extra: list[str], episodes: int) -> dict:
    cmd = [sys.executable, "-m", "fleet.cli", "train", "--map", str(args.map), "--starts", "60,60", "150,150",
           "--episodes", str(episodes), "--eval-every", "1000000", "--eval-episodes", "1", "--seed", "0",
           "--out", str(out), "--quiet", "--json", *extra]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr}")
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    return {**steady_rates(out), "end_to_end": summary["transitions_per_s"], "wall_s": summary["wall_s"],
            "transitions": summary["transitions"], "utd": summary.get("utd")}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--map", type=Path, default=ROOM)
    p.add_argument("--episodes", type=int, default=60, help="in-process episodes (distributed: this many per arena "
                   "divided by 4, at least 8: they are much slower)")
    p.add_argument("--arenas", type=int, nargs="*", default=[1, 2, 4])
    args = p.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        results.append(("in-process, the paper's schedule (--paper: 1 env, 1 update per transition)",
                        run(args, Path(tmp) / "paper", ["--paper"], args.episodes)))
        results.append(("in-process, default (8 envs, 1 update per 4 transitions)",
                        run(args, Path(tmp) / "default", [], args.episodes)))
        per_arena = max(args.episodes // 4, 8)
        for k in args.arenas:
            results.append((f"distributed, {k} arena{'s' if k > 1 else ''} (default utd)",
                            run(args, Path(tmp) / f"d{k}", ["--distributed", "--arenas", str(k), "--run",
                                                            f"bench{k}"], per_arena * k)))
    base = results[0][1]
    print(f"training throughput on {args.map.stem}, {time.strftime('%Y-%m-%d')}, {platform.node()} "
          f"({platform.machine()}, python {platform.python_version()}); command: python scripts/bench_training.py "
          + " ".join(sys.argv[1:]))
    print("| mode | transitions/s end to end | transitions/s steady | vs paper's | updates/s | policy lag | "
          "episodes/min |")
    print("|---|---|---|---|---|---|---|")
    for name, r in results:
        e2e = f"{r['end_to_end']:.1f} ({r['transitions']} in {r['wall_s']:.1f} s)"
        print(f"| {name} | {e2e} | {r['transitions_per_s']:.1f} | {r['end_to_end'] / base['end_to_end']:.2f}x | "
              f"{r['updates_per_s']:.1f} | {r['policy_lag']:.1f} | {r['episodes_per_min']:.1f} |")


if __name__ == "__main__":
    main()
