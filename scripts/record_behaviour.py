"""Record what the fleet does, to show that a refactor changed nothing.

Runs every policy on ``room`` and ``office`` with 2 and 4 robots (seed 0), once in process
(``fleet explore``) and once as processes in lock step (``fleet up``), and keeps the metrics that
define a run: D90, D98, S_o, steps and each robot's path length and decisions. ``--out`` writes them
as JSON; ``--compare FILE`` runs again and lists every run whose figures differ (exit 1 if any).

    python scripts/record_behaviour.py --out before.json
    python scripts/record_behaviour.py --compare before.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench"
POLICIES = ("greedy", "cost_function", "coordinated", "coordinated_assignment", "mmpf", "maddpg", "ddpg",
            "scorer")
KEPT = ("coverage", "d90", "d98", "overlap", "steps_to_90", "steps_to_98")


def maps() -> dict[str, str]:
    """The two maps: the paper's room (from ../shared) and the bundled office."""
    return {"room": str(BENCH / "room.yaml"), "office": "office"}


def run(command: str, map_arg: str, policy: str, robots: int) -> dict:
    """One run's defining figures, from the last JSON line of ``fleet <command>``."""
    with tempfile.TemporaryDirectory() as out:
        argv = ["fleet", command, "--map", map_arg, "--policy", policy, "--robots", str(robots), "--seed", "0",
                "--json", "--no-plot", "--quiet", "--out", out]
        done = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({done.returncode}): {done.stderr[-2000:]}")
    m = json.loads([line for line in done.stdout.splitlines() if line.startswith("{")][-1])
    row = {k: m.get(k) for k in KEPT}
    row["paths"] = [round(r["path_length"], 6) for r in m["robots"]]
    row["decisions"] = [r["decisions"] for r in m["robots"]]
    return row


def record(policies: tuple[str, ...]) -> dict[str, dict]:
    """Every (command, map, robots, policy) run, keyed ``command/map/robots/policy``."""
    rows = {}
    for command in ("explore", "up"):
        for name, map_arg in maps().items():
            for robots in (2, 4):
                for policy in policies:
                    key = f"{command}/{name}/{robots}/{policy}"
                    rows[key] = run(command, map_arg, policy, robots)
                    print(key, rows[key]["d98"], flush=True)
    return rows


def differences(before: dict[str, dict], after: dict[str, dict]) -> list[str]:
    """Lines naming each run whose figures differ (floats compared to 1e-9)."""
    lines = []
    for key in sorted(set(before) | set(after)):
        a, b = before.get(key), after.get(key)
        if a is None or b is None:
            lines.append(f"{key}: only in {'after' if a is None else 'before'}")
            continue
        for field in sorted(set(a) | set(b)):
            x, y = a.get(field), b.get(field)
            same = x == y or (isinstance(x, float) and isinstance(y, float) and abs(x - y) <= 1e-9 * max(1, abs(x)))
            if not same:
                lines.append(f"{key}: {field} {x} -> {y}")
    return lines


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, help="write the record here")
    p.add_argument("--compare", type=Path, help="a record to compare this run against")
    p.add_argument("--policies", nargs="+", default=list(POLICIES))
    a = p.parse_args()
    rows = record(tuple(a.policies))
    if a.out:
        a.out.write_text(json.dumps(rows, indent=1))
    if a.compare:
        before = json.loads(a.compare.read_text())
        diff = differences({k: v for k, v in before.items() if k in rows}, rows)
        print("\n".join(diff) if diff else f"identical: {len(rows)} runs")
        return 1 if diff else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
