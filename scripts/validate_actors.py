"""Re-evaluate trained actors on fresh validation runs, to choose between training runs.

A run's ``OUT/best`` is the least of many noisy evaluations, so its own evaluation
score flatters it (the more evaluations, the more). This runs every candidate on the
same new set of runs (room, the paper's starts moved up to ``--jitter`` cells, seeds
from 20000: neither a training evaluation's 10000+ nor Table I's 0-4) exactly as
``fleet eval`` runs a shipped actor, and prints them best first.

    python scripts/validate_actors.py runs/a/best runs/b/best [--runs 20]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from agents.actor_numpy import NumpyActor
from agents.env import EnvConfig, ExplorationEnv
from agents.maddpg import deployed_run
from fleet.workers import fork_map
from world.maps import load_map

ROOM = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench" / "room.yaml"
STARTS = ((60, 60), (150, 150))
FIRST_SEED = 20_000


def validate(folder: Path, env: ExplorationEnv, runs: int) -> dict:
    """Mean D98 and S_o of the actors in ``folder`` over ``runs`` validation runs."""
    actors = [NumpyActor.load(folder / f"actor_{u}.npz") for u in range(env.config.n_robots)]
    results = fork_map(lambda i: deployed_run(env, actors, FIRST_SEED + i), runs)  # on every core
    d98 = [r["d98"] for r in results if r["d98"] is not None]
    return {"folder": str(folder), "episode": actors[0].meta.get("episode"), "short": runs - len(d98),
            "d98": float(np.mean(d98)) if d98 else float("nan"), "d98_std": float(np.std(d98)) if d98 else 0.0,
            "overlap": float(np.mean([r["overlap"] for r in results]))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", type=Path, nargs="+", help="folders holding actor_<u>.npz")
    p.add_argument("--map", type=Path, default=ROOM)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--jitter", type=int, default=5, help="cells each start moves at most")
    a = p.parse_args()
    env = ExplorationEnv([load_map(a.map)], EnvConfig(starts=STARTS, start_jitter=a.jitter))
    rows = [validate(f, env, a.runs) for f in a.folders]
    rows.sort(key=lambda r: (r["short"], r["d98"]))
    print(f"{a.runs} validation runs each (seeds {FIRST_SEED}+, starts jittered {a.jitter} cells)")
    print("| actors | episode | short of 98% | D98 mean ± std | S_o |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['folder']} | {r['episode']} | {r['short']} | {r['d98']:.1f} ± {r['d98_std']:.1f} | "
              f"{100 * r['overlap']:.1f}% |")


if __name__ == "__main__":
    main()
