"""A run's outputs, written by the one function both ``fleet explore`` and the world process use."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from fleet import report
from world.grid import FREE, OCCUPIED


def _run() -> tuple[dict, list[list[tuple[int, int]]], list[tuple[int, float, float]], np.ndarray]:
    """A small two-robot run: metrics, trails, curve and fused map."""
    metrics = {"map_name": "tiny", "policy": "greedy", "coverage": 0.5, "distance": 3.0, "overlap": 0.25,
               "d90": None, "wall_s": float("inf")}
    trails = [[(1, 1), (1, 2), (2, 2)], [(3, 3), (3, 4)]]
    curve = [(0, 0.0, 0.1), (1, 2.0, 0.3), (2, 3.0, 0.5)]
    fused = np.full((5, 6), FREE, dtype=np.uint8)
    fused[0] = OCCUPIED
    return metrics, trails, curve, fused


def test_write_run_writes_every_output_and_reads_back(tmp_path: Path) -> None:
    metrics, trails, curve, fused = _run()
    out = tmp_path / "new" / "run"
    goals = [(0, 0, (1, 3)), (0, 1, (3, 5)), (2, 0, None)]
    report.write_run(out, metrics, trails, curve, fused, fused, clock="lockstep", goals=goals)
    assert sorted(p.name for p in out.iterdir()) == ["coverage.csv", "coverage.png", "fused_map.npy", "goals.csv",
                                                     "map.png", "metrics.json", "trajectories.csv"]
    assert report.read_goals(out / "goals.csv") == goals
    assert (out / "goals.csv").read_text().splitlines() == ["step,robot,row,col", "0,0,1,3", "0,1,3,5", "2,0,,"]
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["policy"] == "greedy" and saved["wall_s"] is None  # non-finite floats become null
    assert report.read_trajectories(out / "trajectories.csv") == trails
    with (out / "coverage.csv").open() as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["step", "distance", "coverage"] and rows[-1] == ["2", "3.0000", "0.500000"]
    assert np.array_equal(np.load(out / "fused_map.npy", allow_pickle=False), fused)
    assert (out / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_goal_log_keeps_only_changes() -> None:
    log = report.GoalLog()
    log.update(1, {0: None, 1: (2, 2)})
    log.update(2, {0: (4, 4), 1: (2, 2)})
    log.update(3, {0: None, 1: (2, 2)})
    assert log.rows == [(1, 1, (2, 2)), (2, 0, (4, 4)), (3, 0, None)]


def test_goal_log_goes_on_from_its_saved_state() -> None:
    """A restarted world's log keeps the goals before the crash and records only changes after it."""
    log = report.GoalLog()
    log.update(1, {0: (4, 4), 1: None})
    log.update(2, {0: (5, 5), 1: (2, 2)})
    again = report.GoalLog.restore(json.loads(json.dumps(log.state())))
    assert again.rows == log.rows
    again.update(3, {0: (5, 5), 1: None})
    assert again.rows[-1] == (3, 1, None) and len(again.rows) == len(log.rows) + 1


def test_write_run_without_a_known_map_writes_no_plots(tmp_path: Path) -> None:
    metrics, trails, curve, fused = _run()
    report.write_run(tmp_path, metrics, trails, curve, fused, None)
    assert not (tmp_path / "map.png").exists() and not (tmp_path / "coverage.png").exists()
    assert (tmp_path / "metrics.json").exists() and (tmp_path / "fused_map.npy").exists()
