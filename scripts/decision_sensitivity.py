"""How much one decision moves an episode's D98: the scorer's top choices, each followed to the end.

The shipped scorer (or ``--weights``) runs whole episodes of one split (``world.splits``). At a sampled
share of its decisions (``--prob``) the process forks once per other candidate among the ``--top``
highest-scoring ones; each child takes that candidate instead, lets every robot follow the scorer from
there to the end, and reports its D98 (a run short of 98% counts its whole distance, as the protocol
does). The simulation and the policy are deterministic, so each child's D98 is exactly what that one
changed decision leads to. The figures say how far apart the outcomes of near-equal choices lie, which
is the floor under any comparison of policies on a few dozen episodes, and how much a one-step
lookahead with the true map would gain.

    python scripts/decision_sensitivity.py [--split train] [--robots 2] [--seeds 2] [--prob 0.004] [--top 4]

Choose on ``train`` or ``validation``, never ``test``. ``--out F.json`` keeps every record.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from agents.candidates import Candidates
from agents.policies.scorer import Scorer
from agents.scorer_numpy import NumpyScorer
from fleet.generalization import run_episode
from fleet.workers import cores
from world.splits import EXPLORE_BENCH_DIR, episodes, refs


class Probe:
    """What the forks share: the sampling, the records of this process, and, in a child, where to report."""

    def __init__(self, prob: float, top: int, seed: int, rerun_base: bool) -> None:
        self.prob, self.top, self.rerun_base = prob, top, rerun_base
        self.rng = np.random.default_rng(seed)
        self.report: int | None = None  # in a child: the pipe its D98 goes to
        self.records: list[dict] = []
        self.episode = -1


class ProbingScorer(Scorer):
    """The scorer, forking at sampled decisions (see the module docstring); otherwise its own picks."""

    def __init__(self, probe: Probe, weights: NumpyScorer, robot: int) -> None:
        super().__init__(5, weights, robot=robot)
        self.probe, self.robot = probe, robot

    def choose(self, c: Candidates) -> int | None:
        pick = super().choose(c)
        p = self.probe
        if pick is None or p.report is not None or int(c.mask.sum()) < 2 or p.rng.random() >= p.prob:
            return pick
        scores = self.actor(c.features, c.mask)
        order = [int(j) for j in np.argsort(-scores, kind="stable")[: p.top] if c.mask[j]]
        return self._fork(order, c.is_stay(pick))

    def _fork(self, order: list[int], base_is_stay: bool) -> int:
        """One child per candidate of ``order`` (its first is the scorer's pick, rerun only if asked), at most
        one per core at a time. Returns the candidate this process goes on with: its own pick in the parent,
        the forced one in a child."""
        p = self.probe
        tried = order if p.rerun_base else order[1:]
        outcomes: dict[int, float] = {}
        running: list[tuple[int, int, int]] = []
        for j in tried:
            r, w = os.pipe()
            pid = os.fork()
            if pid == 0:
                os.close(r)
                p.report = w
                return j
            os.close(w)
            running.append((j, pid, r))
            if len(running) >= cores():
                outcomes.update([_collect(*running.pop(0))])
        outcomes.update(_collect(*x) for x in running)
        rerun = outcomes.pop(order[0], None)  # the parent's own pick: its D98 comes at the end of its episode
        p.records.append({"episode": p.episode, "robot": self.robot, "base": order[0], "base_is_stay": base_is_stay,
                          "d98": outcomes, "rerun_d98": rerun})
        return order[0]


def _collect(j: int, pid: int, r: int) -> tuple[int, float]:
    with os.fdopen(r, "rb") as f:
        data = f.read()
    os.waitpid(pid, 0)
    if not data:
        raise RuntimeError(f"the child that took candidate {j} reported nothing")
    return j, float(data.decode())


def summary(records: list[dict]) -> dict:
    """Relative D98 change of each other candidate against the scorer's pick, and of the best tried one."""
    rel, best, reruns = [], [], []
    for r in records:
        base = r["base_d98"]
        changes = [d / base - 1.0 for d in r["d98"].values()]
        rel += changes
        best.append(min(0.0, *changes))
        if r["rerun_d98"] is not None:
            reruns.append(r["rerun_d98"] == base)
    rel_a, best_a = np.asarray(rel), np.asarray(best)
    return {"decisions": len(records), "alternatives": len(rel),
            "median_change": float(np.median(rel_a)), "mean_change": float(rel_a.mean()),
            "median_abs_change": float(np.median(np.abs(rel_a))), "share_better": float((rel_a < 0).mean()),
            "share_equal": float((rel_a == 0).mean()), "best_of_tried_mean": float(best_a.mean()),
            "share_pick_best": float((best_a == 0).mean()),
            "reruns_identical": f"{sum(reruns)}/{len(reruns)}"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--split", default="train", choices=["train", "validation"])
    p.add_argument("--robots", type=int, nargs="+", default=[2])
    p.add_argument("--seeds", type=int, default=2, help="start seeds per map and robot count")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME", help="only these maps of the split")
    p.add_argument("--prob", type=float, default=0.004, help="share of decisions probed")
    p.add_argument("--top", type=int, default=4, help="candidates followed at each probed decision")
    p.add_argument("--seed", type=int, default=1, help="which decisions are probed")
    p.add_argument("--rerun-base", action="store_true", help="follow the scorer's own pick in a child too "
                   "(a check that a child reproduces the parent's run)")
    p.add_argument("--weights", default=None, help="a scorer folder or scorer.npz (default: the shipped one)")
    p.add_argument("--bench-dir", default=str(EXPLORE_BENCH_DIR))
    p.add_argument("--out", default=None, help="write every record to this JSON file")
    args = p.parse_args()
    if not 0 < args.prob <= 1 or args.top < 2:
        p.error("--prob must lie in (0, 1] and --top be at least 2")
    chosen = [r for r in refs(args.split) if args.only is None or r.name in args.only]
    if not chosen:
        p.error(f"none of {args.only} is a {args.split} map")
    eps = episodes([r.load(args.bench_dir) for r in chosen], tuple(args.robots), args.seeds)
    weights = Scorer(5, args.weights).actor
    probe = Probe(args.prob, args.top, args.seed, args.rerun_base)
    print(f"{args.split} maps, {len(eps)} episodes, robots {args.robots}, top {args.top}, "
          f"{time.strftime('%Y-%m-%d')}", flush=True)
    t0 = time.perf_counter()
    for i, ep in enumerate(eps):
        probe.episode = i
        rec = run_episode(ep, lambda u, n: ProbingScorer(probe, weights, u))
        if probe.report is not None:  # a child: its episode, from the forced decision on, is done
            os.write(probe.report, repr(rec["d98"]).encode())
            os._exit(0)
        mine = [r for r in probe.records if r["episode"] == i]
        for r in mine:
            r["base_d98"] = rec["d98"]
            r["map"], r["robots"], r["seed"] = ep.truth.name, ep.robots, ep.seed
        print(f"  {ep.truth.name} {ep.robots} robots seed {ep.seed}: D98 {rec['d98']:.1f}, {len(mine)} decisions "
              f"probed ({time.perf_counter() - t0:.0f} s)", flush=True)
    if not probe.records:
        raise SystemExit("no decision was probed: raise --prob or run more episodes")
    figures = summary(probe.records)
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in figures.items()}))
    if args.out:
        Path(args.out).write_text(json.dumps({"args": vars(args), "summary": figures, "records": [
            {**r, "d98": {str(k): v for k, v in r["d98"].items()}} for r in probe.records]}, indent=1))


if __name__ == "__main__":
    main()
