"""``fleet eval``: the paper's Table I and Fig. 6, for every method, in process.

``--table1``: Explore-Bench ``room``, 2 robots at (60,60) and (150,150), 35-cell
sensor. Seed 0 uses those starts exactly; seed k > 0 draws each start from the free
cells within 5 cells of them, so ``--seeds K`` shows how sensitive each method is
to where the robots start (every method is deterministic given its starts).
``--maps DIR``: every map in a folder, random free starts per seed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.explore import Explorer
from agents.policies import make_policy
from fleet import report
from fleet.workers import fork_map
from world.grid import Cell
from world.maps import GroundTruth, jittered_starts, load_map, random_starts
from world.sim import World

PAPER_STARTS: list[Cell] = [(60, 60), (150, 150)]
METHODS = ["maddpg", "cost_function", "greedy", "ddpg", "coordinated", "coordinated_assignment", "mmpf"]
UNTUNED = "@untuned"  # NAME@untuned: the policy with its constructor's defaults, not agents/policies/tuned.json
PAPER_TABLE = {"maddpg": (404.4, 525.4, 0.129), "cost_function": (464.2, 568.4, 0.187),
               "greedy": (673.2, 865.2, 0.463), "ddpg": (852.4, 1013.0, 0.689)}


@dataclass
class Run:
    method: str
    map: str
    seed: int
    metrics: dict
    trails: list[list[Cell]]
    curve: list[tuple[int, float, float]]
    known: np.ndarray


def run_one(truth: GroundTruth, starts: list[Cell], method: str, weights: dict[str, Path | None]) -> Run:
    world = World(truth, starts)
    base = method.partition("@")[0]
    policies = [make_policy(method, robot=u, weights=weights.get(base)) for u in range(len(starts))]
    result = Explorer(world, policies).run()
    return Run(method, truth.name, -1, result.to_dict(), result.trails, result.curve, world.known_map())


def with_tuning_rows(names: list[str] | tuple[str, ...]) -> list[str]:
    """Each name, and beside each one tuned on the training maps its other row: ``NAME@untuned`` where the
    tuned values were adopted as defaults, ``NAME@tuned`` where they were not."""
    from agents.policies import tuned

    out = []
    for name in names:
        out.append(name)
        if tuned.tuned_params(name):
            out.append(f"{name}{UNTUNED}" if tuned.adopted(name) else f"{name}@tuned")
    return out


def default_methods() -> list[str]:
    """Every method and its other tuning row (:func:`with_tuning_rows`)."""
    return with_tuning_rows(METHODS)


def summarize(runs: list[Run]) -> dict:
    def stat(key: str) -> dict:
        vals = [r.metrics[key] for r in runs]
        ok = [v for v in vals if v is not None]
        return {"mean": float(np.mean(ok)) if ok else None, "std": float(np.std(ok)) if ok else None,
                "missing": len(vals) - len(ok)}

    return {"d90": stat("d90"), "d98": stat("d98"), "overlap": stat("overlap"), "runs": len(runs)}


def fmt(s: dict, pct: bool = False) -> str:
    if s["mean"] is None:
        return "not reached"
    k = 100 if pct else 1
    text = f"{k * s['mean']:.1f} ± {k * s['std']:.1f}{'%' if pct else ''}"
    return text + (f" ({s['missing']} runs never reached it)" if s["missing"] else "")


def table(summary: dict[str, dict], paper: bool) -> str:
    head = "| method | D90 | D98 | S_o |" + (" paper D90 / D98 / S_o |" if paper else "")
    lines = [head, "|---|---|---|---|" + ("---|" if paper else "")]
    for method, s in summary.items():
        row = f"| {method} | {fmt(s['d90'])} | {fmt(s['d98'])} | {fmt(s['overlap'], pct=True)} |"
        if paper:
            p = PAPER_TABLE.get(method.partition("@")[0])
            row += f" {p[0]} / {p[1]} / {100 * p[2]:.1f}% |" if p else " - |"
        lines.append(row)
    return "\n".join(lines)


def evaluate(maps: list[tuple[GroundTruth, list[Cell] | None]], methods: list[str], seeds: int, out: Path,
             weights: dict[str, Path | None], progress=None, workers: int | None = None) -> dict:
    """Run every method on every (map, starts) for ``seeds`` seeds, on ``workers`` forked processes (default:
    one per core; the runs are deterministic, so the results are one process's); figures into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(method, truth, base, seed) for method in methods for truth, base in maps for seed in range(seeds)]

    def one(i: int) -> Run:
        method, truth, base, seed = jobs[i]
        starts = (jittered_starts(truth, base, seed) if base is not None
                  else random_starts(truth, 2, np.random.default_rng(seed)))
        run = run_one(truth, starts, method, weights)
        run.seed = seed
        return run

    def done(i: int, _run: Run) -> None:
        if progress is not None:
            progress(jobs[i][0], jobs[i][1].name, jobs[i][3])

    runs: dict[str, list[Run]] = {m: [] for m in methods}
    for job, run in zip(jobs, fork_map(one, len(jobs), workers, done), strict=True):
        runs[job[0]].append(run)
    for method in methods:
        first = runs[method][0]
        m = first.metrics
        title = (f"{method} on {first.map} (seed 0): D90 {m['d90'] or float('nan'):.0f}, "
                 f"D98 {m['d98'] or float('nan'):.0f}, S_o {m['overlap']:.1%}")
        report.plot_map(out / f"fig6_{method}.png", first.known, first.trails, title)
    report.plot_curves(out / "coverage_vs_distance.png", {m: r[0].curve for m, r in runs.items()},
                       f"{maps[0][0].name}, seed 0")
    summary = {m: summarize(r) for m, r in runs.items()}
    result = {"summary": summary, "seeds": seeds, "maps": [t.name for t, _ in maps],
              "runs": [{"method": r.method, "map": r.map, "seed": r.seed,
                        **{k: r.metrics[k] for k in ("d90", "d98", "overlap", "coverage", "steps", "reason")}}
                       for rs in runs.values() for r in rs]}
    (out / "eval.json").write_text(json.dumps(report._jsonable(result), indent=2))
    return result


def table1_maps(room: Path) -> list[tuple[GroundTruth, list[Cell] | None]]:
    return [(load_map(room), PAPER_STARTS)]


def folder_maps(folder: Path) -> list[tuple[GroundTruth, list[Cell] | None]]:
    return [(load_map(p), None) for p in sorted(folder.glob("*.yaml"))]
