"""Compare reward curves of training runs (e.g. in-process against distributed), as numbers and one plot.

    python scripts/compare_training.py runs/a runs/b [--labels in-process distributed] [--out curves.png]

Prints, per run, the mean episode reward over the first and the second half of
its episodes and the mean evaluation reward; plots the running means on one axis.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from fleet.report import _pyplot, colour


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", type=Path, nargs="+", help="training output folders (with train.csv)")
    p.add_argument("--labels", nargs="+", default=None)
    p.add_argument("--out", type=Path, default=Path("training_curves.png"))
    p.add_argument("--window", type=int, default=10)
    args = p.parse_args()
    labels = args.labels or [r.name for r in args.runs]
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    print("| run | episodes | mean reward, first half | second half | mean eval reward |")
    print("|---|---|---|---|---|")
    for i, (run, label) in enumerate(zip(args.runs, labels, strict=True)):
        with (run / "train.csv").open() as f:
            rows = [r for r in csv.DictReader(f) if r.get("wall_s")]
        rew = np.array([float(r["reward"]) for r in rows])
        ev = [float(r["eval_reward"]) for r in rows if r.get("eval_reward")]
        half = len(rew) // 2
        print(f"| {label} | {len(rew)} | {rew[:half].mean():.0f} | {rew[half:].mean():.0f} | "
              f"{np.mean(ev) if ev else float('nan'):.0f} |")
        k = min(args.window, len(rew))
        ax.plot(np.arange(k, len(rew) + 1), np.convolve(rew, np.ones(k) / k, mode="valid"), color=colour(i),
                label=f"{label} (running mean, {k})")
    ax.set_xlabel("episode")
    ax.set_ylabel("reward")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"plot: {args.out}")


if __name__ == "__main__":
    main()
