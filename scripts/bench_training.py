"""Training throughput: in-process training against distributed training with K arenas, in one run.

Each configuration is a real ``fleet train`` command (the distributed ones start a
trainer process and K arena processes, each with its robot processes). Figures are
steady state, from the training log: transitions reaching the trainer per second
and updates per second between the first and the last logged episode (start-up
left out), plus the mean policy lag (how many updates old the weights were that
a transition was acted with).

    python scripts/bench_training.py --episodes 12 --arenas 1 2 4
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
from pathlib import Path

ROOM = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench" / "room.yaml"


def steady_rates(out: Path, distributed: bool) -> dict:
    with (out / "train.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r.get("wall_s")]
    first, last = rows[0], rows[-1]
    dt = float(last["wall_s"]) - float(first["wall_s"])
    if distributed:
        transitions = int(last["transitions"]) - int(first["transitions"])
        updates = int(last["updates"]) - int(first["updates"])
        lag = sum(float(r["policy_lag_mean"]) for r in rows[1:]) / max(len(rows) - 1, 1)
    else:  # in process: one update per environment step once a batch is in the buffer
        transitions = updates = sum(int(r["steps"]) for r in rows[1:])
        lag = 0.0
    return {"transitions_per_s": transitions / dt, "updates_per_s": updates / dt, "policy_lag": lag,
            "episodes_per_min": 60 * (len(rows) - 1) / dt}


def run(args: argparse.Namespace, out: Path, arenas: int) -> dict:
    cmd = [sys.executable, "-m", "fleet.cli", "train", "--map", str(args.map), "--starts", "60,60", "150,150",
           "--episodes", str(args.episodes * max(arenas, 1)), "--eval-every", "1000000", "--seed", "0",
           "--out", str(out), "--quiet"]
    if arenas:
        cmd += ["--distributed", "--arenas", str(arenas), "--run", f"bench{arenas}"]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr}")
    return steady_rates(out, distributed=bool(arenas))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--map", type=Path, default=ROOM)
    p.add_argument("--episodes", type=int, default=12, help="episodes per arena (in-process: this many)")
    p.add_argument("--arenas", type=int, nargs="+", default=[1, 2, 4])
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = run(args, Path(tmp) / "inproc", 0)
        results = [("in-process", base)]
        for k in args.arenas:
            results.append((f"distributed, {k} arena{'s' if k > 1 else ''}", run(args, Path(tmp) / f"d{k}", k)))
    print(f"training throughput on {args.map.stem} (steady state, {args.episodes} episodes per arena)")
    print("| mode | transitions/s | updates/s | vs in-process | policy lag (updates) | episodes/min |")
    print("|---|---|---|---|---|---|")
    for name, r in results:
        print(f"| {name} | {r['transitions_per_s']:.1f} | {r['updates_per_s']:.1f} | "
              f"{r['transitions_per_s'] / base['transitions_per_s']:.2f}x | {r['policy_lag']:.1f} | "
              f"{r['episodes_per_min']:.1f} |")


if __name__ == "__main__":
    main()
