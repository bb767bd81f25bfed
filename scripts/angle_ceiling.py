"""How much a direction actor's angle can matter under the angle -> frontier rule, at a given rule weight.

The direction actors (``maddpg``, the egocentric MADDPG, ``ddpg``) pick their frontier with
:func:`agents.observation.select_frontier`: path cost + ``direction_weight`` x bearing gap (- the
information term). Their ablations are the same rule with a constant angle per robot and with the angle
off (weight 0). This script runs, on the same episodes of one split:

- ``actor``: the direction actors given (``--actors``; the shipped egocentric MADDPG by default), with
  their own rule weight changed to ``--direction-weight``;
- ``oracle``: the same rule steered by the best learned pick the project has: at each decision the
  angle is the bearing of the shipped scorer's choice (held while the scorer stays). It is not the best
  possible angle, but a strong one: how far the rule lets a good direction reach;
- ``constant``: the constant-angle ablation's search (:func:`fleet.generalization.search_constant`: 8
  base angles x all robots one way or fanned out), its best entry run once more for its figures;
- ``rule-only``: the rule with its angle off (nearest frontier and the information term).

If the oracle beats the best constant by less than an ablation margin (the protocol asks 5%), no actor of
that rule weight can show that margin by pointing as the scorer would.

    python scripts/angle_ceiling.py [--split train] [--direction-weight 10 30 100] [--seeds 1]

Choose on ``train`` or ``validation``, never ``test``. One JSON line per method and weight; the last line
sums each weight up.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from agents.actor_numpy import NumpyActor
from agents.observation import bearing
from agents.policies.base import Observation
from agents.policies.learned import TRAINED, Learned
from agents.policies.scorer import Scorer
from agents.scorer_numpy import NumpyScorer
from fleet.generalization import rule_only, run_episode, search_constant
from fleet.workers import fork_map
from world.splits import EXPLORE_BENCH_DIR, Episode, episodes, refs


def with_weight(actor: NumpyActor, weight: float) -> NumpyActor:
    """The actor with its rule's direction weight set to ``weight``."""
    return NumpyActor(actor.weights, actor.biases, dict(actor.meta, direction_weight=weight))


class ScorerSteered(Learned):
    """The angle rule of ``actor`` (its observation ignored), steered toward the scorer's pick."""

    uses_shared = True  # the scorer reads teammates' poses and claimed goals

    def __init__(self, actor: NumpyActor, scorer: NumpyScorer, robot: int) -> None:
        super().__init__(5, weights=actor, robot=robot)
        self.scorer = Scorer(5, scorer, robot=robot)
        self.steer = 0.0  # the bearing of the scorer's last pick that was not a stay

    def angle(self, obs: Observation) -> float:
        pick = self.scorer.decide(obs)
        if pick is not None and not pick.stay:
            self.steer = float(bearing(obs.pose, np.asarray([pick.goal]))[0])
        return self.steer


def mean_d98(eps: list[Episode], make) -> dict:
    """Mean D98 over ``eps`` (all, 2 robots, 4 robots) of the policies ``make(u, n)`` gives."""
    runs = fork_map(lambda i: run_episode(eps[i], make), len(eps))
    d = np.array([r["d98"] for r in runs])
    n = np.array([r["robots"] for r in runs])
    out = {"d98": round(float(d.mean()), 1)}
    for k in sorted(set(n.tolist())):
        out[f"d98_{k}r"] = round(float(d[n == k].mean()), 1)
    return out


def one_weight(eps: list[Episode], own: list[NumpyActor], scorer: NumpyScorer, weight: float, grid: int) -> dict:
    """The four rows of one rule weight (``own``: the actors at that weight), printed; their summary."""

    def emit(method: str, fig: dict, **extra) -> dict:
        row = {"weight": weight, "method": method, **fig, **extra}
        print(json.dumps(row), flush=True)
        return row

    def actor_of(u: int) -> NumpyActor:
        return own[u % len(own)]

    t0 = time.monotonic()
    actor = emit("actor", mean_d98(eps, lambda u, n: Learned(5, weights=actor_of(u), robot=u)))
    oracle = emit("oracle", mean_d98(eps, lambda u, n: ScorerSteered(actor_of(u), scorer, u)))
    best, _ = search_constant("actor", own, eps, grid)  # the protocol's own search, run here on ``eps``
    const = emit("constant", mean_d98(eps, best.units["-"]), theta=round(best.info["theta"], 3),
                 spread=best.info["spread"])
    rule = emit("rule-only", mean_d98(eps, lambda u, n: Learned(5, weights=rule_only(actor_of(u)), robot=u)))
    floor = min(const["d98"], rule["d98"])
    return {"weight": weight, "oracle_vs_best_ablation": round(oracle["d98"] / floor, 4),
            "actor_vs_best_ablation": round(actor["d98"] / floor, 4), "episodes": len(eps),
            "seconds": round(time.monotonic() - t0, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--split", default="train", choices=["train", "validation"])
    p.add_argument("--robots", type=int, nargs="+", default=[2, 4])
    p.add_argument("--seeds", type=int, default=1, help="start seeds per map and robot count")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME", help="only these maps of the split")
    p.add_argument("--direction-weight", type=float, nargs="+", default=[10.0, 30.0, 100.0])
    p.add_argument("--actors", default=str(TRAINED / "maddpg_egocentric"), help="a folder of actor_<u>.npz")
    p.add_argument("--scorer", default=str(TRAINED / "scorer" / "scorer.npz"))
    p.add_argument("--grid", type=int, default=8, help="base angles of the constant grid")
    p.add_argument("--bench-dir", default=str(EXPLORE_BENCH_DIR))
    a = p.parse_args()
    files = sorted(Path(a.actors).glob("actor_*.npz"))
    if not files:
        p.error(f"{a.actors}: no actor_<u>.npz files")
    actors = [NumpyActor.load(f) for f in files]
    scorer = NumpyScorer.load(a.scorer)
    maps = [r.load(a.bench_dir) for r in refs(a.split) if a.only is None or r.name in a.only]
    if not maps:
        p.error(f"no map of split {a.split} is named {' or '.join(a.only or [])}")
    eps = list(episodes(maps, tuple(a.robots), a.seeds))
    summary = [one_weight(eps, [with_weight(x, w) for x in actors], scorer, w, a.grid) for w in a.direction_weight]
    print(json.dumps({"summary": summary}))


if __name__ == "__main__":
    main()
