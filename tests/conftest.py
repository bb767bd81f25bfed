"""Shared fixtures and helpers: the Explore-Bench maps, the paper's setting, the fleet CLI, and polling."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from agents.env import EnvConfig, ExplorationEnv
from world.grid import OCCUPIED
from world.maps import GroundTruth

EXPLORE_BENCH = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench"
PAPER_STARTS = [(60, 60), (150, 150)]
STARTS = [f"{r},{c}" for r, c in PAPER_STARTS]  # the paper's starts as ``--starts`` arguments
FLEET = [sys.executable, "-m", "fleet.cli"]
# The metrics a fleet run must share with the in-process run of the same setting.
COMPARED = ("coverage", "d90", "d98", "overlap", "steps", "distance", "explore_bench_robot0_moves_98", "decisions",
            "stays")


def explore_bench_maps() -> list[Path]:
    return sorted(EXPLORE_BENCH.glob("*.yaml"))


@pytest.fixture(scope="session")
def room_yaml() -> Path:
    path = EXPLORE_BENCH / "room.yaml"
    if not path.exists():
        pytest.skip(f"Explore-Bench maps not found at {EXPLORE_BENCH}")
    return path


def run_fleet(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``fleet ARGS...`` in a child process, its output captured."""
    return subprocess.run([*FLEET, *args], capture_output=True, text=True, timeout=timeout)


def last_json(p: subprocess.CompletedProcess) -> dict:
    """The JSON object on the last line of a ``--json`` run's output."""
    return json.loads(p.stdout.strip().splitlines()[-1])


def trajectories(path: Path) -> list[tuple[str, ...]]:
    """The rows of a run's ``trajectories.csv``."""
    with (path / "trajectories.csv").open() as f:
        return [tuple(row) for row in csv.reader(f)]


def wait_until(predicate: Callable[[], object], timeout: float = 20.0, what: str = "the condition",
               interval: float = 0.05) -> None:
    """Poll ``predicate`` until it is truthy; fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(interval)


def open_room(h: int = 30, w: int = 40) -> GroundTruth:
    """A walled room with a long wall across the middle."""
    cells = np.zeros((h, w), dtype=np.uint8)
    cells[0, :] = cells[-1, :] = cells[:, 0] = cells[:, -1] = OCCUPIED
    cells[h // 2, 5: w - 5] = OCCUPIED
    return GroundTruth(cells, 0.1, "test_room")


def small_env(**kw) -> ExplorationEnv:
    """A two-robot training environment on :func:`open_room` with an 8x8 observation."""
    cfg = EnvConfig(**{"obs_size": 8, "sensor_range": 6, "max_steps": 30, "starts": ((3, 3), (26, 36)), **kw})
    return ExplorationEnv([open_room()], cfg, seed=0)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every e2e test is slow too, so ``-m "not slow"`` never starts a fleet."""
    bad = [i.nodeid for i in items if i.get_closest_marker("e2e") and not i.get_closest_marker("slow")]
    if bad:
        raise pytest.UsageError("e2e tests must be marked slow as well: " + ", ".join(bad))
