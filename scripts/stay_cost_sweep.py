"""Choose the scorer's ``--stay-cost``: the prior alone (no network) with the stay option at each cost.

The rule-only scorer of the generalization protocol (``prior_only``: the tuned cost function's trade-off
on the candidate features) runs with ``stay_cost`` T on one split's maps, 2 and 4 robots; it prints mean
D98 (a run short of 98% counting its whole distance), steps and overlap for every T (0: no stay option).
Choose on ``train``; ``validation`` only to confirm, never ``test``.

    python scripts/stay_cost_sweep.py [--split train] [--seeds 1] [--costs 0 60 100 140 200]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from agents.candidates import N_FEATURES
from agents.policies.scorer import Scorer
from agents.scorer import ScorerNet, cost_function_prior
from agents.scorer_numpy import prior_only
from fleet.generalization import run_episode
from fleet.workers import fork_map
from world.splits import EXPLORE_BENCH_DIR, episodes, refs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--split", default="train", choices=["train", "validation"])
    p.add_argument("--seeds", type=int, default=1, help="start seeds per map and robot count")
    p.add_argument("--costs", type=float, nargs="+", default=[0.0, 60.0, 100.0, 140.0, 200.0])
    p.add_argument("--bench-dir", default=str(EXPLORE_BENCH_DIR))
    args = p.parse_args()
    eps = episodes([r.load(args.bench_dir) for r in refs(args.split)], (2, 4), args.seeds)
    base = prior_only(ScorerNet(N_FEATURES, 64, cost_function_prior()).to_numpy({"k_max": 12}))
    print(f"{args.split} maps, {len(eps)} episodes, the prior alone; {time.strftime('%Y-%m-%d')}")
    print("| stay cost | D98 | 2 robots | 4 robots | steps | S_o |\n|---|---|---|---|---|---|")
    for cost in args.costs:
        actor = prior_only(base)
        if cost > 0:
            actor.meta["stay_cost"] = cost
        runs = fork_map(lambda i, a=actor: run_episode(eps[i], lambda u, n: Scorer(5, a, robot=u)), len(eps))
        d98, robots = np.array([r["d98"] for r in runs]), np.array([r["robots"] for r in runs])
        print(f"| {cost:g} | {d98.mean():.1f} | {d98[robots == 2].mean():.1f} | {d98[robots == 4].mean():.1f} | "
              f"{np.mean([r['steps'] for r in runs]):.0f} | {np.mean([r['overlap'] for r in runs]):.1%} |", flush=True)


if __name__ == "__main__":
    main()
