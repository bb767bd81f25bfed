"""Tune the classical baselines' parameters on the training maps only (a seeded random search), for fair rows.

Each method's first configuration is its constructor's defaults (untuned); the other ``budget - 1`` are
drawn from ``SPACES`` with the seed. Every configuration runs the same training episodes (maps drawn from
``world.splits``' training set: its Explore-Bench maps and generated training seeds; robot counts
alternate 2 and 4). The score is the mean over episodes of D98 / the defaults' D98 on that episode (a
run short of 98%: its total distance), so large maps do not dominate; the least score wins, ties keep
the defaults. ``--write`` merges the winners into ``agents/policies/tuned.json``, which ``make_policy``
reads as defaults (``NAME@untuned`` rows of ``fleet eval --generalization`` keep the constructor's).

    python scripts/tune_baselines.py --budget 40 --episodes 6 --write     # the full tuning (hours on 2 cores)
    python scripts/tune_baselines.py --budget 3 --episodes 2 --side 100   # a quick check of the mechanism
    python scripts/tune_baselines.py --methods cost_function --from-log LOG --confirm 5 --write  # re-score a search

The cost function's ``sensor_range`` is its ``r`` (the radius of its information and overlap terms), not
the robots' sensor. MMPF's ``k_att`` stays 1: descending the potential depends only on ``k_rep / k_att``.
"""

from __future__ import annotations

import argparse
import inspect
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from agents.policies import POLICIES, make_policy, tuned
from fleet.generalization import search_d98
from world import splits
from world.maps import random_starts
from world.splits import Episode

Sampler = Callable[[np.random.Generator], float | int]


def log_uniform(lo: float, hi: float) -> Sampler:
    return lambda rng: float(f"{np.exp(rng.uniform(np.log(lo), np.log(hi))):.3g}")


def uniform(lo: float, hi: float) -> Sampler:
    return lambda rng: float(f"{rng.uniform(lo, hi):.3g}")


def integer(lo: int, hi: int) -> Sampler:
    return lambda rng: int(rng.integers(lo, hi + 1))


SPACES: dict[str, dict[str, Sampler]] = {
    "cost_function": {"w_info": log_uniform(0.002, 0.2), "w_prox": uniform(0.0, 400.0),
                      "sensor_range": integer(15, 70)},
    "mmpf": {"k_rep": log_uniform(0.1, 10.0), "r_rep": uniform(10.0, 150.0), "max_clusters": integer(2, 16)},
    "coordinated": {"beta": log_uniform(0.1, 10.0), "sensor_range": integer(15, 70)},
    "coordinated_assignment": {"w_claim": uniform(0.0, 1000.0), "sensor_range": integer(15, 70)},
}


def defaults(method: str) -> dict:
    """The constructor's defaults of the tuned parameters (the untuned configuration)."""
    sig = inspect.signature(POLICIES[method].__init__).parameters
    return {k: sig[k].default for k in SPACES[method]}


def training_episodes(n: int, robots: tuple[int, ...], seed: int, side: int | None = None, bench: bool = True,
                      bench_dir: Path = splits.EXPLORE_BENCH_DIR) -> list[Episode]:
    """``n`` episodes on training maps only: drawn from its Explore-Bench maps and ``n`` generated training seeds."""
    rng = np.random.default_rng(seed)
    pool = [r.load(bench_dir) for r in splits.refs("train", 0)] if bench else []
    seeds = rng.choice(len(splits.TRAIN_SEEDS), size=n, replace=False)
    pool += [splits.generated(int(splits.TRAIN_SEEDS[s]), side) for s in seeds]
    maps = [pool[i] for i in rng.choice(len(pool), size=n, replace=False)]
    return [Episode(m, robots[i % len(robots)], i, tuple(random_starts(m, robots[i % len(robots)],
                                                                      np.random.default_rng(i))))
            for i, m in enumerate(maps)]


def score(method: str, params: dict, eps: list[Episode]) -> np.ndarray:
    """D98 of every episode (a run short of 98%: its total distance) with these parameters."""
    def make(u: int, n: int):
        return make_policy(method, untuned=True, robot=u, **params)

    return np.array(search_d98(eps, make))


def tune(method: str, eps: list[Episode], budget: int, rng: np.random.Generator) -> list[dict]:
    """Every configuration tried (the defaults first) with its relative score, best first."""
    configs = [defaults(method)] + [{k: f(rng) for k, f in SPACES[method].items()} for _ in range(budget - 1)]
    base = None
    tried = []
    for i, params in enumerate(configs):
        d98 = score(method, params, eps)
        base = d98 if base is None else base
        tried.append({"params": params, "score": float(np.mean(d98 / base)), "mean_d98": float(d98.mean()),
                      "default": i == 0})
        print(f"  {method} {i + 1}/{budget}: {params} -> {tried[-1]['score']:.3f}", flush=True)
    return sorted(tried, key=lambda t: (t["score"], not t["default"]))


def confirm(method: str, tried: list[dict], eps: list[Episode], top: int) -> list[dict]:
    """Re-score the ``top`` configurations of a search (and the defaults) on fresh episodes, best first.

    A search over many configurations on a few episodes picks partly by luck; the fresh episodes'
    score decides, so the winner's advantage is not the noise it was picked for.
    """
    keep = tried[:top] + [t for t in tried[top:] if t["default"]]
    base = score(method, next(t for t in keep if t["default"])["params"], eps)
    out = []
    for i, t in enumerate(keep):
        d98 = base if t["default"] else score(method, t["params"], eps)
        out.append({**t, "search_score": t["score"], "score": float(np.mean(d98 / base)),
                    "mean_d98": float(d98.mean())})
        print(f"  {method} confirm {i + 1}/{len(keep)}: {t['params']} -> {out[-1]['score']:.3f}", flush=True)
    return sorted(out, key=lambda t: (t["score"], not t["default"]))


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--methods", nargs="+", default=list(SPACES), choices=list(SPACES))
    p.add_argument("--budget", type=int, default=40, help="configurations per method, the defaults included")
    p.add_argument("--episodes", type=int, default=6, help="training episodes per configuration")
    p.add_argument("--robots", type=int, nargs="+", default=[2, 4])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--side", type=int, default=None, help="generated maps this size a side (quick runs)")
    p.add_argument("--no-bench", action="store_true", help="generated training maps only")
    p.add_argument("--bench-dir", type=Path, default=splits.EXPLORE_BENCH_DIR)
    p.add_argument("--write", action="store_true", help="merge the tuned values into --tuned-file")
    p.add_argument("--tuned-file", type=Path, default=tuned.TUNED_FILE)
    p.add_argument("--log", type=Path, help="also write every configuration tried as JSON here")
    p.add_argument("--confirm", type=int, default=0, metavar="K",
                   help="re-score the K best configurations and the defaults on --confirm-episodes fresh training "
                        "episodes, which pick the winner (0: the search's scores pick it)")
    p.add_argument("--confirm-episodes", type=int, default=24)
    p.add_argument("--from-log", type=Path, help="take the searched configurations from this --log instead of "
                                                 "searching again (with --confirm)")
    a = p.parse_args(argv)
    if a.budget < 1 or a.episodes < 1 or a.confirm < 0 or a.confirm_episodes < 1:
        p.error("--budget, --episodes and --confirm-episodes must be at least 1, --confirm at least 0")
    eps = training_episodes(a.episodes, tuple(a.robots), a.seed, a.side, not a.no_bench, a.bench_dir)
    rng = np.random.default_rng(a.seed)
    if a.from_log:
        logged = json.loads(a.from_log.read_text())
        results = {m: logged["tried"][m] for m in a.methods}
        eps_keys = logged["how"]["episodes"]
    else:
        results = {m: tune(m, eps, a.budget, rng) for m in a.methods}
        eps_keys = [list(e.key) for e in eps]
    fresh: list[Episode] = []
    if a.confirm:
        fresh = training_episodes(a.confirm_episodes, tuple(a.robots), a.seed + 1, a.side, not a.no_bench,
                                  a.bench_dir)
        fresh = [e for e in fresh if list(e.key) not in eps_keys] or fresh
        results = {m: confirm(m, tried, fresh, a.confirm) for m, tried in results.items()}
    print("\n| method | untuned | tuned | mean D98 untuned -> tuned | score (D98 / untuned's) |\n|---|---|---|---|---|")
    for m, tried in results.items():
        best, base = tried[0], next(t for t in tried if t["default"])
        print(f"| {m} | {base['params']} | {best['params']} | {base['mean_d98']:.1f} -> {best['mean_d98']:.1f} "
              f"| {best['score']:.3f} |")
    budget = logged["how"]["budget"] if a.from_log else a.budget
    how = {"budget": budget, "episodes": eps_keys, "seed": a.seed, "side": a.side}
    if a.confirm:
        how |= {"confirm": a.confirm, "confirm_episodes": [list(e.key) for e in fresh]}
    entries = {m: {"params": t[0]["params"], "score": t[0]["score"], "untuned": defaults(m), **how}
               for m, t in results.items()}
    if a.write:
        print(f"\nwrote {tuned.write(entries, a.tuned_file)}")
    if a.log:
        a.log.write_text(json.dumps({"how": how, "tried": results}, indent=1))
    return entries


if __name__ == "__main__":
    main()
