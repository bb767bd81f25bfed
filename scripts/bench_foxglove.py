"""The Foxglove bridge's cost: ``fleet up`` with and without ``--foxglove``, alternating, medians.

    python scripts/bench_foxglove.py [--map office] [--robots 2] [--runs 5]

Each run is ``fleet up --map MAP --robots N --no-plot --quiet --json`` (lock-step), with a free port for
``--foxglove`` on every other run and no Foxglove client (the usual case: the server waits for one). Prints the
medians of the whole command's time and of exploring (``wall_s`` in the metrics), off and on.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fleet.transport import free_port


def run(map_name: str, robots: int, out: Path, foxglove: bool) -> tuple[float, float, int]:
    """One ``fleet up``: (command seconds, exploring seconds, steps)."""
    cmd = [sys.executable, "-m", "fleet.cli", "up", "--map", map_name, "--robots", str(robots), "--no-plot",
           "--quiet", "--json", "--out", str(out)]
    if foxglove:
        cmd += ["--foxglove", str(free_port())]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=True)
    total = time.perf_counter() - t0
    metrics = json.loads(p.stdout.strip().splitlines()[-1])
    return total, float(metrics["wall_s"]), int(metrics["steps"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", default="office")
    p.add_argument("--robots", type=int, default=2)
    p.add_argument("--runs", type=int, default=5)
    args = p.parse_args()
    got: dict[bool, list[tuple[float, float, int]]] = {False: [], True: []}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(2 * args.runs):
            on = k % 2 == 1
            got[on].append(run(args.map, args.robots, Path(tmp) / f"r{k}", on))
            total, wall, steps = got[on][-1]
            print(f"run {k}: foxglove {'on ' if on else 'off'}  command {total:.2f} s  exploring {wall:.2f} s  "
                  f"steps {steps}", flush=True)
    med = {on: (statistics.median(r[0] for r in rs), statistics.median(r[1] for r in rs)) for on, rs in got.items()}
    print(f"medians of {args.runs}: command {med[False][0]:.2f} s off, {med[True][0]:.2f} s on "
          f"({100 * (med[True][0] / med[False][0] - 1):+.0f}%); exploring {med[False][1]:.2f} s off, "
          f"{med[True][1]:.2f} s on ({100 * (med[True][1] / med[False][1] - 1):+.0f}%)")


if __name__ == "__main__":
    main()
