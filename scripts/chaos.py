"""Chaos: M fleet runs (default 50) of 4-8 robot processes with random SIGKILLs and rejoins; print the checks.

    python scripts/chaos.py [--runs 50] [--seed 0]

Prints per run a line, then: runs, kills, rejoins, completed, cells lost (must be
0) and leftover processes (must be 0). Exit code 1 if any check failed.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from fleet.testing.chaos import chaos, summary


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    def show(r) -> None:
        print(f"{r.run}: {Path(r.map).stem}, {r.robots} robots, {r.kills} killed, {r.rejoins} rejoined, "
              f"{r.survivors} survived -> {r.reason}; cells lost {r.cells_lost} of {r.published_cells}; "
              f"leftover processes {len(r.leftover_processes)}; {r.wall_s:.1f} s", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        s = summary(chaos(args.runs, args.seed, Path(tmp), progress=show))
    print(json.dumps(s, indent=2))
    return 1 if s["failed_runs"] else 0


if __name__ == "__main__":
    sys.exit(main())
