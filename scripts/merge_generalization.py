"""Merge ``fleet eval --generalization`` results of the same episodes into one table.

Rows can run in separate processes (or on other hosts) side by side, each with its own ``--out``;
this recomputes one table, the intervals and the ablation verdicts from all their runs.

    fleet eval --generalization --seeds 3 --methods greedy cost_function --no-ablations --out runs/a &
    fleet eval --generalization --seeds 3 --methods greedy --learned scorer='runs/sc-s*' --out runs/b &
    wait; python scripts/merge_generalization.py runs/all runs/a runs/b
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fleet import generalization


def main(argv: list[str] | None = None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, help="folder for the merged generalization.md/.json/.png")
    p.add_argument("runs", type=Path, nargs="+", help="--out folders (or their generalization.json)")
    p.add_argument("--title", default="Test maps of world.splits (merged runs)")
    p.add_argument("--boot", type=int, default=2000)
    p.add_argument("--boot-seed", type=int, default=0)
    a = p.parse_args(argv)
    files = [r / "generalization.json" if r.is_dir() else r for r in a.runs]
    results = [json.loads(f.read_text()) for f in files]
    merged = generalization.merge(results, a.boot, a.boot_seed)
    text = generalization.write(a.out, merged, a.title, {"merged_from": [str(f) for f in files]})
    print(text)
    return text


if __name__ == "__main__":
    main()
