"""Run outputs: ``metrics.json``, ``trajectories.csv``, ``goals.csv``, ``coverage.csv``, ``fused_map.npy``,
``map.png``, ``coverage.png``.

``map.png`` shows the final fused map with each robot's trajectory in its own
colour, like the seed paper's Fig. 6; ``coverage.png`` the coverage-vs-distance curve.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from world.grid import FREE, OCCUPIED, Cell

ROBOT_COLOURS = ["#1f5bd8", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf",
                 "#bcbd22", "#7f7f7f"]


def colour(u: int) -> str:
    return ROBOT_COLOURS[u % len(ROBOT_COLOURS)]


def write_metrics(out: Path, metrics: dict) -> Path:
    """``metrics.json``, written atomically (a crash never leaves half a file)."""
    path = out / "metrics.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_jsonable(metrics), indent=2) + "\n")
    tmp.replace(path)
    return path


def write_trajectories(out: Path, trails: list[list[Cell]]) -> Path:
    """One row per robot per step: ``robot, step, row, col``."""
    path = out / "trajectories.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["robot", "step", "row", "col"])
        for u, trail in enumerate(trails):
            w.writerows((u, k, r, c) for k, (r, c) in enumerate(trail))
    return path


def read_trajectories(path: Path) -> list[list[Cell]]:
    """Inverse of :func:`write_trajectories`."""
    trails: dict[int, list[Cell]] = {}
    with path.open() as f:
        for row in csv.DictReader(f):
            trails.setdefault(int(row["robot"]), []).append((int(row["row"]), int(row["col"])))
    return [trails[u] for u in sorted(trails)]


GoalChange = tuple[int, int, Cell | None]  # (step, robot, goal or None): a robot's goal from that step on


class GoalLog:
    """Each robot's goal over a run, kept as changes (``goals.csv``): what the explorer or the world knew."""

    def __init__(self) -> None:
        self.rows: list[GoalChange] = []
        self.now: dict[int, Cell | None] = {}

    def update(self, step: int, goals: dict[int, Cell | None]) -> None:
        """The robots' goals at ``step`` (robot -> cell or ``None``); only changes are kept (none at first)."""
        for u, goal in goals.items():
            cell = None if goal is None else (int(goal[0]), int(goal[1]))
            if self.now.get(u) != cell:
                self.rows.append((int(step), int(u), cell))
                self.now[u] = cell

    def state(self) -> list[list]:
        """The changes as JSON-able rows ``[step, robot, [row, col] or None]`` (a world's saved state keeps them)."""
        return [[s, u, None if g is None else list(g)] for s, u, g in self.rows]

    @classmethod
    def restore(cls, rows: list[list]) -> GoalLog:
        """A log that goes on from :meth:`state`'s rows (a restarted world keeps the goals before its crash)."""
        log = cls()
        for step, u, g in rows:
            log.update(int(step), {int(u): None if g is None else (int(g[0]), int(g[1]))})
        return log


def write_goals(out: Path, changes: list[GoalChange]) -> Path:
    """``goals.csv``: one row per goal change, ``step, robot, row, col`` (row and col empty: no goal from then)."""
    path = out / "goals.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "robot", "row", "col"])
        w.writerows((k, u, *(("", "") if g is None else g)) for k, u, g in changes)
    return path


def read_goals(path: Path) -> list[GoalChange]:
    """Inverse of :func:`write_goals`."""
    with path.open() as f:
        return [(int(r["step"]), int(r["robot"]), None if r["row"] == "" else (int(r["row"]), int(r["col"])))
                for r in csv.DictReader(f)]


def write_curve(out: Path, curve: list[tuple[int, float, float]]) -> Path:
    """The coverage-vs-distance curve: ``step, distance, coverage``."""
    path = out / "coverage.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "distance", "coverage"])
        w.writerows((s, f"{d:.4f}", f"{c:.6f}") for s, d, c in curve)
    return path


def write_fused_map(out: Path, fused: np.ndarray) -> Path:
    """``fused_map.npy``: the final fused map (uint8 cell states; load with ``np.load``, no pickle)."""
    path = out / "fused_map.npy"
    np.save(path, np.ascontiguousarray(fused, dtype=np.uint8), allow_pickle=False)
    return path


def write_run(out: Path, metrics: dict, trails: list[list[Cell]], curve: list[tuple[int, float, float]],
              fused: np.ndarray, known: np.ndarray | None, clock: str = "",
              goals: list[GoalChange] | None = None) -> None:
    """Every output of one run into ``out``, the same for ``fleet explore`` and the world process.

    ``known`` is the final known map for ``map.png``; ``None`` writes no plots. ``clock`` (the world
    process's lockstep or realtime) goes into the plots' title. ``goals`` (a :class:`GoalLog`'s rows)
    is written as ``goals.csv`` so that ``fleet export`` can draw them; ``None`` writes none.
    """
    out.mkdir(parents=True, exist_ok=True)
    write_metrics(out, metrics)
    write_trajectories(out, trails)
    if goals is not None:
        write_goals(out, goals)
    write_curve(out, curve)
    write_fused_map(out, fused)
    if known is None:
        return
    how = f" ({clock})" if clock else ""
    title = (f"{metrics['map_name']}, {metrics['policy']}, {len(trails)} robots{how}: coverage "
             f"{metrics['coverage']:.1%}, D={metrics['distance']:.0f}, S_o={metrics['overlap']:.1%}")
    plot_map(out / "map.png", known, trails, title)
    plot_curves(out / "coverage.png", {metrics["policy"]: curve}, title)


def plot_map(path: Path, known: np.ndarray, trails: list[list[Cell]], title: str = "") -> Path:
    """Final map (free white, occupied black, unknown grey) with every trajectory (Fig. 6 style)."""
    plt = _pyplot()

    img = np.full(known.shape + (3,), 0.62)
    img[known == FREE] = 1.0
    img[known == OCCUPIED] = 0.0
    h, w = known.shape
    fig, ax = plt.subplots(figsize=(6, 6 * h / w + 0.4), dpi=120)
    ax.imshow(img, interpolation="nearest")
    for u, trail in enumerate(trails):
        t = np.asarray(trail)
        ax.plot(t[:, 1], t[:, 0], color=colour(u), lw=1.2, label=f"robot {u}")
        ax.plot(t[0, 1], t[0, 0], "o", color=colour(u), ms=5)
        ax.plot(t[-1, 1], t[-1, 0], "s", color=colour(u), ms=5)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)
    if trails:
        ax.legend(loc="upper right", fontsize=7, ncol=max(1, math.ceil(len(trails) / 8)))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_curves(path: Path, curves: dict[str, list[tuple[int, float, float]]], title: str = "") -> Path:
    """Coverage against summed travel distance, one line per run (label -> curve)."""
    plt = _pyplot()

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for i, (label, curve) in enumerate(curves.items()):
        c = np.asarray(curve, dtype=float).reshape(-1, 3)
        ax.plot(c[:, 1], 100 * c[:, 2], color=colour(i), lw=1.5, label=label)
    for th in (90, 98):
        ax.axhline(th, color="0.6", lw=0.8, ls="--")
    ax.set_xlabel("summed travel distance D (cells)")
    ax.set_ylabel("coverage (%)")
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_training(csv_path: Path, path: Path, title: str = "", column: str = "reward",
                  label: str = "episode reward (mean over robots)") -> Path:
    """The reward curve (like the paper's Fig. 5): episode rewards (or another ``column`` of train.csv),
    their running mean, evaluations; episodes without a value (an empty cell) are left out."""
    plt = _pyplot()

    with csv_path.open() as f:
        rows = [r for r in csv.DictReader(f) if r.get(column)]
    ep = np.array([int(r["episode"]) for r in rows])
    rew = np.array([float(r[column]) for r in rows])
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    ax.plot(ep, rew, color="0.75", lw=0.8, label=label)
    k = max(1, len(rew) // 50)
    if len(rew) >= k:
        run = np.convolve(rew, np.ones(k) / k, mode="valid")
        spread = np.sqrt(np.maximum(np.convolve(rew**2, np.ones(k) / k, mode="valid") - run**2, 0.0))
        ax.fill_between(ep[k - 1:], run - spread, run + spread, color=colour(0), alpha=0.18, lw=0,
                        label=f"± 1 std over {k} episodes")
        ax.plot(ep[k - 1:], run, color=colour(0), lw=1.5, label=f"running mean ({k} episodes)")
    ev = [(int(r["episode"]), float(r["eval_reward"]), float(r["eval_reward_std"] or 0)) for r in rows
          if r.get("eval_reward")]
    if ev:
        e = np.array(ev)
        ax.errorbar(e[:, 0], e[:, 1], yerr=e[:, 2], fmt="o", ms=2.5, color=colour(1), lw=0.8, label="evaluation")
    ax.set_xlabel("episode")
    ax.set_ylabel(column)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend (imported late: plotting is optional work)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _jsonable(x):
    """Numpy scalars and tuples to plain JSON types; non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
