"""``fleet eval --generalization``: every method on the same held-out episodes, with intervals, seeds and ablations.

The protocol, so that no choice can flatter a learned method:

- maps: the test set of ``world.splits`` (or a user's folder, refused if it holds a training or
  validation map); 2 and 4 robots; seed k draws the starts with ``random_starts(map, n, rng(k))``.
  One list of episodes is built first and every method and ablation runs exactly that list.
- D98 (D90) of a run that never reaches 98% (90%) coverage is its total distance when it ended, and
  the run is counted in "short of 98%". Ended with no reachable frontier (everything it could see is
  seen: generated maps hide furniture interiors, so some top out below 98%), that is its distance to
  finish; ended at the step limit (counted apart), it is a lower bound.
- each row's mean D98, D90 and S_o with a 95% stratified percentile bootstrap interval (strata: map x
  robot count, all units' runs pooled).
- learned methods: every training seed given is a unit of the row; the row shows the median and IQM
  of the units' mean D98 besides each unit's own, never the best alone.
- ablations of every learned method, on the same episodes: ``random-init`` (actors of the same
  layer shapes drawn as PyTorch's default Linear init, several seeds), ``constant`` (the best constant
  action, searched on validation episodes, never on test) and ``rule-only`` (the selection rule with
  the learned term off). Direction actors: the constant is a direction per robot, the rule-only row
  sets direction weight 0 (the actor's output is ignored). Frontier scorers: the constant is always
  the candidate of one rank by path cost (0: the nearest), the rule-only row keeps the scorer's fixed
  prior (e.g. the cost function's trade-off) and drops the network (no prior: the nearest candidate),
  and random-init keeps the prior too. Learning counts only where the learned row's D98 is below each
  of the three, the paired (same-episode) difference's interval below zero.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.actor_numpy import NumpyActor
from agents.explore import Explorer
from agents.policies import make_policy
from agents.policies.base import Policy
from agents.policies.learned import TRAINED
from agents.scorer_numpy import NumpyScorer, prior_only
from fleet import report
from fleet.stats import Estimate, bootstrap_mean, iqm
from fleet.workers import fork_map
from world.sim import World
from world.splits import Episode, content_hash, episodes

Factory = Callable[[int, int], Policy]  # (robot id, robot count) -> that robot's policy


@dataclass
class Method:
    """One table row: units (training seeds, random inits, or just one) that each build a policy per robot."""

    name: str
    units: dict[str, Factory]
    kind: str = "baseline"  # "baseline", "learned" or "ablation"
    of: str | None = None  # the learned method an ablation belongs to
    info: dict = field(default_factory=dict)


def run_episode(ep: Episode, make: Factory) -> dict:
    """Run one episode; the record flags D90/D98 of a run that never reached them (then its total distance)."""
    world = World(ep.truth, list(ep.starts))
    m = Explorer(world, [make(u, ep.robots) for u in range(ep.robots)]).run().to_dict()
    rec = {"map": ep.truth.name, "map_hash": content_hash(ep.truth), "robots": ep.robots, "seed": ep.seed,
           "starts": [list(s) for s in ep.starts], "overlap": m["overlap"], "coverage": m["coverage"],
           "distance": m["distance"], "steps": m["steps"], "reason": m["reason"]}
    for key in ("d90", "d98"):
        rec[f"reached_{key[1:]}"] = m[key] is not None
        rec[key] = m[key] if m[key] is not None else m["distance"]
    return rec


# --- methods ------------------------------------------------------------------------------------------


def baseline(name: str) -> Method:
    """A classical policy with its defaults (adopted tuned values), ``NAME@untuned`` with its constructor's,
    ``NAME@tuned`` with its tuned values even where they were not adopted."""
    make_policy(name)  # fail early on an unknown name or tag
    return Method(name, {"-": lambda u, n: make_policy(name, robot=u)})


def learned(name: str, dirs: list[Path]) -> Method:
    """A learned method: one unit per training seed's folder, of direction actors (``actor_<u>.npz``,
    policy ``learned``) or of a frontier scorer (``scorer.npz``, policy ``scorer``), not mixed."""
    kinds = set()
    for d in dirs:
        if (Path(d) / "scorer.npz").exists():
            kinds.add("scorer")
        elif sorted(Path(d).glob("actor_*.npz")):
            kinds.add("learned")
        else:
            raise FileNotFoundError(f"{name}: {d} holds neither actor_<u>.npz nor scorer.npz")
    if len(kinds) > 1:
        raise ValueError(f"{name}: its folders mix direction actors and frontier scorers")
    policy = kinds.pop()
    units = {str(d): (lambda u, n, d=d: make_policy(policy, weights=Path(d), robot=u)) for d in dirs}
    return Method(name, units, kind="learned", info={"dirs": [str(d) for d in dirs], "policy": policy})


def shipped(name: str) -> list[Path]:
    """The folder of the shipped ``maddpg`` or ``ddpg`` actors (relative to the working directory: a short label)."""
    return [Path(os.path.relpath(TRAINED / name))]


def load_actors(folder: Path) -> list[NumpyActor]:
    return [NumpyActor.load(p) for p in sorted(Path(folder).glob("actor_*.npz"))]


def random_like(actor: NumpyActor, seed: tuple[int, ...]) -> NumpyActor:
    """An actor of the same layer shapes and rule, drawn as torch.nn.Linear's default: U(+-1/sqrt(fan_in))."""
    rng = np.random.default_rng(list(seed))
    ws, bs = [], []
    for w in actor.weights:
        bound = 1.0 / math.sqrt(w.shape[1])
        ws.append(rng.uniform(-bound, bound, size=w.shape))
        bs.append(rng.uniform(-bound, bound, size=w.shape[0]))
    return NumpyActor(ws, bs, dict(actor.meta))


def constant_like(actor: NumpyActor, angle: float) -> NumpyActor:
    """An actor that ignores its input and always outputs ``angle`` (its rule and observation size kept)."""
    a = float(np.clip(angle, -math.pi + 1e-6, math.pi - 1e-6))
    return NumpyActor([np.zeros((1, actor.obs_dim))], [np.array([math.atanh(a / math.pi)])], dict(actor.meta))


def rule_only(actor: NumpyActor) -> NumpyActor:
    """The actor with direction weight 0: frontiers by path cost (and its information term) alone."""
    return NumpyActor(actor.weights, actor.biases, dict(actor.meta, direction_weight=0.0))


def constant_angles(theta: float, spread: int, n: int) -> list[float]:
    """Robot u's direction: ``theta + spread * u * 2pi / n``, wrapped to [-pi, pi)."""
    return [(theta + spread * u * 2 * math.pi / n + math.pi) % (2 * math.pi) - math.pi for u in range(n)]


def constant_method(name: str, actors: list[NumpyActor], theta: float, spread: int) -> Method:
    def make(u: int, n: int) -> Policy:
        angle = constant_angles(theta, spread, n)[u]
        return make_policy("learned", weights=constant_like(actors[u % len(actors)], angle), robot=u)

    return Method(f"{name}/constant", {"-": make}, kind="ablation", of=name,
                  info={"theta": theta, "spread": spread})


def search_d98(search: list[Episode], make: Factory) -> list[float]:
    """D98 of every ``search`` episode run with ``make``'s policies, on every core."""
    return [r["d98"] for r in fork_map(lambda i: run_episode(search[i], make), len(search))]


def search_constant(name: str, actors: list[NumpyActor], search: list[Episode], grid: int = 8,
                    progress: Callable[[str], None] | None = None) -> tuple[Method, list[dict]]:
    """The constant-direction ablation with the least mean D98 on ``search`` (validation episodes, never test).

    Candidates: ``grid`` base angles theta (half a step off the axes) x spread 0 (every robot the same
    direction) or 1 (robots fanned evenly around the circle).
    """
    scores = []
    for k in range(grid):
        theta = -math.pi + (k + 0.5) * 2 * math.pi / grid
        for spread in (0, 1):
            m = constant_method(name, actors, theta, spread)
            d98 = search_d98(search, m.units["-"])
            scores.append({"theta": theta, "spread": spread, "mean_d98": float(np.mean(d98))})
            if progress is not None:
                progress(f"{name}/constant search: theta {theta:+.2f}, spread {spread}: D98 {np.mean(d98):.1f}")
    best = min(scores, key=lambda s: s["mean_d98"])
    return constant_method(name, actors, best["theta"], best["spread"]), scores


class RankChoice:
    """A stand-in scorer that ignores the features: always the candidate of ``rank`` by path cost (or the last)."""

    def __init__(self, rank: int, like: NumpyScorer) -> None:
        self.rank, self.n_features = rank, like.n_features
        self.meta = dict(like.meta, prior=None)

    def choose(self, features: np.ndarray, mask: np.ndarray) -> int | None:
        rows = len(mask) - int(float(self.meta.get("stay_cost", 0.0)) > 0)  # never the stay row (the last)
        count = int(np.sum(mask[:rows]))
        return None if count == 0 else min(self.rank, count - 1)


def random_scorer(like: NumpyScorer, seed: tuple[int, ...]) -> NumpyScorer:
    """A scorer of the same shapes and prior, every parameter drawn U(+-1/sqrt(fan_in)) as torch.nn.Linear."""
    rng = np.random.default_rng(list(seed))
    f, h = like.p["e1_w"].shape
    params = {}
    for k, v in like.p.items():
        bound = 1 / math.sqrt(f if k.startswith("e1") else h)
        params[k] = rng.uniform(-bound, bound, size=v.shape)
    return NumpyScorer(params, dict(like.meta))


def scorer_ablations(method: Method, search: list[Episode], inits: int = 3, ranks: int = 4,
                     progress: Callable[[str], None] | None = None) -> list[Method]:
    """Random-init, best constant rank (ranks 0..``ranks``-1, searched on ``search``) and prior-only rows."""
    first = NumpyScorer.load(Path(next(iter(method.units))) / "scorer.npz")
    name = method.name

    def scorer_policy(actor) -> Factory:
        return lambda u, n: make_policy("scorer", weights=actor, robot=u)

    rand = {f"init{i}": scorer_policy(random_scorer(first, (i,))) for i in range(inits)}
    scores = []
    for rank in range(ranks):
        d98 = search_d98(search, scorer_policy(RankChoice(rank, first)))
        scores.append({"rank": rank, "mean_d98": float(np.mean(d98))})
        if progress is not None:
            progress(f"{name}/constant search: rank {rank}: D98 {np.mean(d98):.1f}")
    best = min(scores, key=lambda s: s["mean_d98"])
    const = Method(f"{name}/constant", {"-": scorer_policy(RankChoice(best["rank"], first))}, kind="ablation",
                   of=name, info={"rank": best["rank"], "search": scores})
    rule = Method(f"{name}/rule-only", {"-": scorer_policy(prior_only(first))}, kind="ablation", of=name,
                  info={"prior": first.meta.get("prior")})
    return [Method(f"{name}/random-init", rand, kind="ablation", of=name), const, rule]


def ablations(method: Method, search: list[Episode], inits: int = 3, grid: int = 8,
              progress: Callable[[str], None] | None = None) -> list[Method]:
    """Random-init, constant and rule-only rows for a learned method (built from its first unit's actors)."""
    if method.info.get("policy") == "scorer":
        return scorer_ablations(method, search, inits, progress=progress)
    def shape(folder: str) -> list:
        return [([w.shape for w in a.weights], a.meta.get("obs_size"), a.meta.get("direction_weight"),
                 a.meta.get("info_weight")) for a in load_actors(Path(folder))]

    first, *rest = method.units
    if any(shape(u) != shape(first) for u in rest):
        raise ValueError(f"{method.name}: its seeds differ in layer shapes or selection rule, so one set of "
                         "ablations cannot stand for all of them; give them as separate --learned methods")
    actors = load_actors(Path(first))
    name = method.name
    rand = {f"init{i}": (lambda u, n, i=i: make_policy("learned", robot=u, weights=random_like(
        actors[u % len(actors)], (i, u % len(actors))))) for i in range(inits)}
    const, scores = search_constant(name, actors, search, grid, progress)
    const.info["search"] = scores
    rule = {"-": lambda u, n: make_policy("learned", weights=rule_only(actors[u % len(actors)]), robot=u)}
    return [Method(f"{name}/random-init", rand, kind="ablation", of=name), const,
            Method(f"{name}/rule-only", rule, kind="ablation", of=name)]


# --- evaluation and summaries ------------------------------------------------------------------------


def evaluate(eps: list[Episode], methods: list[Method], reps: int = 2000, seed: int = 0,
             progress: Callable[[str], None] | None = None, workers: int | None = None) -> dict:
    """Run every unit of every method on every episode, on ``workers`` forked processes (default: one per core;
    every run is deterministic, so the results are those of one process); summaries, per-unit results and
    ablation verdicts."""
    jobs = [(m.name, unit, make, ep) for m in methods for unit, make in m.units.items() for ep in eps]

    def one(i: int) -> dict:
        name, unit, make, ep = jobs[i]
        return {"method": name, "unit": unit, **run_episode(ep, make)}

    def done(i: int, _run: dict) -> None:
        if progress is not None:
            name, unit, _, ep = jobs[i]
            progress(f"{name} [{unit}] on {ep.truth.name}, {ep.robots} robots, seed {ep.seed}")

    runs = fork_map(one, len(jobs), workers, done)
    summary = {m.name: summarize(m, [r for r in runs if r["method"] == m.name], reps, seed) for m in methods}
    verdicts = [compare(m, a, runs, reps, seed) for m in methods if m.kind == "learned"
                for a in methods if a.of == m.name]
    return {"summary": summary, "verdicts": verdicts, "runs": runs,
            "methods": {m.name: {"kind": m.kind, "of": m.of, "units": list(m.units), **m.info} for m in methods},
            "episodes": [{"map": e.truth.name, "robots": e.robots, "seed": e.seed, "starts": e.starts} for e in eps]}


def _strata(runs: list[dict]) -> np.ndarray:
    return np.array([f"{r['map']}|{r['robots']}" for r in runs])


def summarize(m: Method, runs: list[dict], reps: int, seed: int) -> dict:
    """Bootstrapped means over all runs of a row, and each unit's mean D98 with their median and IQM."""
    strata = _strata(runs)
    out = {key: bootstrap_mean(np.array([r[key] for r in runs]), strata, reps, seed=seed)
           for key in ("d98", "d90", "overlap")}
    units = {u: float(np.mean([r["d98"] for r in runs if r["unit"] == u])) for u in m.units}
    vals = np.array(list(units.values()))
    return {**out, "runs": len(runs), "short_98": sum(not r["reached_98"] for r in runs),
            "short_90": sum(not r["reached_90"] for r in runs),
            "step_limit": sum(r["reason"] == "step_limit" for r in runs), "units": units,
            "units_median": float(np.median(vals)), "units_iqm": iqm(vals)}


def by_robots(result: dict) -> dict[str, dict[int, dict]]:
    """Per row and robot count: mean D98 and S_o of its runs, and (several units) the units' median D98.

    What the targets for 2 and for 4 robots read: a learned row's units' median against a baseline's mean.
    """
    out: dict[str, dict[int, dict]] = {}
    for name in result["summary"]:
        mine = [r for r in result["runs"] if r["method"] == name]
        out[name] = {}
        for n in sorted({r["robots"] for r in mine}):
            runs = [r for r in mine if r["robots"] == n]
            units = [float(np.mean([r["d98"] for r in runs if r["unit"] == u])) for u in dict.fromkeys(
                r["unit"] for r in runs)]
            out[name][n] = {"d98": float(np.mean([r["d98"] for r in runs])),
                            "overlap": float(np.mean([r["overlap"] for r in runs])),
                            "units_median": float(np.median(units)), "units": len(units)}
    return out


def against_best_baseline(result: dict, per: dict[str, dict[int, dict]] | None = None) -> list[dict]:
    """Each learned row's units' median D98 per robot count over the least baseline mean D98 at that count
    (``per``: :func:`by_robots` of ``result``, when the caller has it already)."""
    per = by_robots(result) if per is None else per
    kinds = {n: result["methods"][n]["kind"] for n in per}
    out = []
    for name in (n for n in per if kinds[n] == "learned"):
        for n, row in per[name].items():
            rivals = {b: per[b][n] for b in per if kinds[b] == "baseline" and n in per[b]}
            if not rivals:
                continue
            best = min(rivals, key=lambda b: rivals[b]["d98"])
            out.append({"method": name, "robots": n, "baseline": best,
                        "ratio": row["units_median"] / rivals[best]["d98"],
                        "overlap": row["overlap"], "baseline_overlap": rivals[best]["overlap"]})
    return out


def compare(m: Method, ablation: Method, runs: list[dict], reps: int, seed: int) -> dict:
    """Paired D98 difference (method - ablation) per episode, each side averaged over its units."""
    def per_episode(name: str) -> dict[tuple, float]:
        acc: dict[tuple, list[float]] = {}
        for r in runs:
            if r["method"] == name:
                acc.setdefault((r["map"], r["robots"], r["seed"]), []).append(r["d98"])
        return {k: float(np.mean(v)) for k, v in acc.items()}

    a, b = per_episode(m.name), per_episode(ablation.name)
    keys = sorted(a)
    diff = np.array([a[k] - b[k] for k in keys])
    est = bootstrap_mean(diff, np.array([f"{k[0]}|{k[1]}" for k in keys]), reps, seed=seed)
    return {"method": m.name, "ablation": ablation.name, "d98_diff": est, "beats": est.hi < 0}


# --- output ------------------------------------------------------------------------------------------------


def markdown(result: dict, title: str) -> str:
    """The tables: rows with intervals, every unit, the ablation verdicts, and D98 per map."""
    s = result["summary"]
    n_eps = len(result["episodes"])
    lines = [f"## {title}", "",
             f"{n_eps} episodes per unit (every row the same ones). Distances in cells; 95% stratified "
             "bootstrap intervals (strata: map x robots). A run short of 98% (90%) counts its total distance "
             "as D98 (D90); in brackets, how many of those hit the step limit (D98 a lower bound) rather than "
             "running out of frontiers.", "",
             "| method | units | runs | D98 | D90 | S_o | short of 98% | units' D98: median / IQM |",
             "|---|---|---|---|---|---|---|---|"]
    if len(result["episodes"]) == len({(e["map"], e["robots"]) for e in result["episodes"]}):
        lines[2] += " One seed per map and robot count: one-unit rows' intervals have no width (use --seeds 5)."
    for name, r in s.items():
        med = f"{r['units_median']:.1f} / {r['units_iqm']:.1f}" if len(r["units"]) > 1 else "-"
        lines.append(f"| {name} | {len(r['units'])} | {r['runs']} | {r['d98'].fmt()} | {r['d90'].fmt()} | "
                     f"{r['overlap'].fmt(100, '%')} | {r['short_98']} ({r['step_limit']}) | {med} |")
    multi = [(n, r) for n, r in s.items() if result["methods"][n]["kind"] == "learned" or len(r["units"]) > 1]
    if multi:
        lines += ["", "Every unit (training seed or random init), mean D98:", "", "| method | unit | D98 |",
                  "|---|---|---|"]
        lines += [f"| {n} | {u} | {v:.1f} |" for n, r in multi for u, v in r["units"].items()]
    if result["verdicts"]:
        lines += ["", "Learned vs its ablations, paired by episode (D98 difference, negative: learned travels less):",
                  "", "| learned | ablation | D98 learned - ablation | beats it |", "|---|---|---|---|"]
        lines += [f"| {v['method']} | {v['ablation']} | {v['d98_diff'].fmt()} | {'yes' if v['beats'] else 'no'} |"
                  for v in result["verdicts"]]
        for name in dict.fromkeys(v["method"] for v in result["verdicts"]):
            ok = all(v["beats"] for v in result["verdicts"] if v["method"] == name)
            lines += ["", f"**{name}: learning {'counts' if ok else 'does not count'}** "
                      f"({'beats' if ok else 'does not beat'} all of random-init, constant and rule-only)."]
    lines += robot_lines(result)
    maps = list(dict.fromkeys(e["map"] for e in result["episodes"]))
    lines += ["", "Mean D98 per map (all units, robot counts and seeds):", "",
              "| method | " + " | ".join(maps) + " |", "|---" * (len(maps) + 1) + "|"]
    for name in s:
        per = [np.mean([r["d98"] for r in result["runs"] if r["method"] == name and r["map"] == mp]) for mp in maps]
        lines.append(f"| {name} | " + " | ".join(f"{v:.0f}" for v in per) + " |")
    return "\n".join(lines)


def robot_lines(result: dict) -> list[str]:
    """The per-robot-count table and each learned row's ratio to the best baseline at every count."""
    per = by_robots(result)
    counts = sorted({n for rows in per.values() for n in rows})
    lines = ["", "Per robot count: mean D98 (rows of several units: the units' median in brackets) and S_o:", "",
             "| method | " + " | ".join(f"{n} robots: D98 | S_o" for n in counts) + " |",
             "|---" * (1 + 2 * len(counts)) + "|"]
    for name, rows in per.items():
        cells = []
        for n in counts:
            r = rows.get(n)
            med = f" ({r['units_median']:.1f})" if r and r["units"] > 1 else ""
            cells += [f"{r['d98']:.1f}{med}", f"{100 * r['overlap']:.1f}%"] if r else ["-", "-"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    ratios = against_best_baseline(result, per)
    if ratios:
        lines += ["", "Learned (units' median D98) against the best baseline at each robot count:", "",
                  "| learned | robots | best baseline | D98 ratio | S_o learned / baseline |", "|---|---|---|---|---|"]
        lines += [f"| {r['method']} | {r['robots']} | {r['baseline']} | {r['ratio']:.3f}x | "
                  f"{100 * r['overlap']:.1f}% / {100 * r['baseline_overlap']:.1f}% |" for r in ratios]
    return lines


def plot(path: Path, summary: dict) -> Path:
    """Mean D98 of every row with its interval."""
    plt = report._pyplot()
    names = list(summary)
    est = [summary[n]["d98"] for n in names]
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(names) + 1.2))
    y = np.arange(len(names))
    err = np.maximum(0.0, [[e.value - e.lo for e in est], [e.hi - e.value for e in est]])  # float noise aside
    ax.barh(y, [e.value for e in est], xerr=err, color="#4c72b0", capsize=3)
    ax.set_yticks(y, names)
    ax.invert_yaxis()
    ax.set_xlabel("mean D98 (cells), 95% bootstrap interval")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write(out: Path, result: dict, title: str, extra: dict) -> str:
    """OUT/generalization.md, OUT/generalization.json (every run) and OUT/generalization.png; the markdown."""
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(result, title)
    (out / "generalization.md").write_text(text + "\n")

    def plain(x):
        return x.__dict__ if isinstance(x, Estimate) else x

    per = by_robots(result)
    data = json.loads(json.dumps({**extra, **result, "by_robots": per,
                                  "against_best_baseline": against_best_baseline(result, per)}, default=plain))
    (out / "generalization.json").write_text(json.dumps(report._jsonable(data), indent=1))
    plot(out / "generalization.png", result["summary"])
    return text


def merge(results: list[dict], reps: int = 2000, seed: int = 0) -> dict:
    """One result from several runs of the same episodes (rows split across processes or hosts).

    Every run must list the same episodes; a row in several runs must have the same runs in each (it
    is kept once). Summaries and verdicts are recomputed from the runs, as :func:`evaluate` makes them.
    """
    if not results:
        raise ValueError("nothing to merge")
    episodes = results[0]["episodes"]
    key = [(e["map"], e["robots"], e["seed"]) for e in episodes]
    methods: dict[str, dict] = {}
    runs: list[dict] = []
    for i, r in enumerate(results):
        if [(e["map"], e["robots"], e["seed"]) for e in r["episodes"]] != key:
            raise ValueError(f"result {i + 1} ran other episodes than result 1: not comparable")
        for name, info in r["methods"].items():
            mine = [x for x in r["runs"] if x["method"] == name]
            if name in methods:
                kept = [x for x in runs if x["method"] == name]
                if [x["d98"] for x in kept] != [x["d98"] for x in mine]:
                    raise ValueError(f"row {name} differs between the results (other weights or code?)")
                continue
            methods[name] = info
            runs += mine
    rows = {n: Method(n, dict.fromkeys(info["units"]), info["kind"], info["of"]) for n, info in methods.items()}
    summary = {n: summarize(m, [x for x in runs if x["method"] == n], reps, seed) for n, m in rows.items()}
    verdicts = [compare(m, a, runs, reps, seed) for m in rows.values() if m.kind == "learned"
                for a in rows.values() if a.of == m.name]
    return {"summary": summary, "verdicts": verdicts, "runs": runs, "methods": methods, "episodes": episodes}


def stderr_progress(text: str) -> None:
    print(f"  {text}", file=sys.stderr, flush=True)


# --- command line ------------------------------------------------------------------------------------------


def parse_learned(spec: str) -> tuple[str, list[Path]]:
    """``NAME=DIR1,DIR2`` or ``NAME=GLOB`` -> (name, folders), one folder per training seed."""
    import glob

    name, sep, rest = spec.partition("=")
    if not sep or not name or not rest:
        raise ValueError(f"--learned {spec!r}: expected NAME=DIR1,DIR2,... or NAME=GLOB")
    dirs = [Path(p) for part in rest.split(",") for p in (sorted(glob.glob(part)) or [part])]
    return name, dirs


def default_methods() -> list[str]:
    """Every classical policy, its other tuning row where tuned.json has an entry, and the shipped actors."""
    from agents.policies import CLASSICAL
    from fleet.evaluate import with_tuning_rows

    return [*with_tuning_rows(CLASSICAL), "maddpg", "ddpg"]


def build_methods(names: list[str], learned_specs: list[str], weights: dict[str, Path | None]) -> list[Method]:
    """Rows from method names (``maddpg``/``ddpg``: the shipped actors, or ``weights``) and ``--learned`` specs."""
    methods = [learned(n, [weights[n]] if weights.get(n) else shipped(n)) if n in ("maddpg", "ddpg") else baseline(n)
               for n in names]
    return methods + [learned(*parse_learned(s)) for s in learned_specs]


def run(args) -> int:
    """``fleet eval --generalization``: load the maps, build the rows and ablations, run, print and write."""
    from world import splits
    from world.maps import MapError, load_map

    if args.maps:
        maps = [load_map(p) for p in sorted(Path(args.maps).glob("*.yaml"))]
        if not maps:
            raise MapError(f"{args.maps}: no .yaml maps")
        splits.check_unseen(maps, args.bench_dir)
        title = f"Maps in {args.maps}"
    else:
        held = splits.refs(args.split)
        unknown = sorted(set(args.test_maps or []) - {r.name for r in held})
        if unknown:
            raise MapError(f"not {args.split} maps: {', '.join(unknown)} ({args.split}: "
                           f"{', '.join(r.name for r in held)})")
        maps = [r.load(args.bench_dir) for r in held if not args.test_maps or r.name in args.test_maps]
        title = f"{args.split.capitalize()} maps of world.splits"
    robots = tuple(args.robots)
    eps = episodes(maps, robots, args.seeds)
    base = build_methods(args.methods or default_methods(), args.learned,
                         {"maddpg": args.maddpg_weights, "ddpg": args.ddpg_weights})
    methods: list[Method] = []
    search: list[Episode] = []
    if not args.no_ablations and any(m.kind == "learned" for m in base):
        val = [r.load(args.bench_dir) for r in splits.refs("validation")]
        per_seed = len(val) * len(robots)
        search = episodes(val, robots, -(-args.constant_episodes // per_seed))[: args.constant_episodes]
    for m in base:
        methods.append(m)
        if m.kind == "learned" and search:
            methods += ablations(m, search, args.inits, args.constant_grid, stderr_progress)
    result = evaluate(eps, methods, args.boot, args.boot_seed, stderr_progress)
    title += f": {', '.join(m.name for m in maps)}; {' and '.join(map(str, robots))} robots; {args.seeds} seed(s)"
    extra = {"protocol": __doc__, "constant_search_episodes": [list(e.key) for e in search]}
    text = write(args.out, result, title, extra)
    print(text)
    print(f"\ngeneralization.md, generalization.json (every run) and generalization.png in {args.out}/",
          file=sys.stderr)
    return 0
