"""Shared fixtures: where the Explore-Bench maps are, and the paper's setting."""

from __future__ import annotations

from pathlib import Path

import pytest

EXPLORE_BENCH = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench"
PAPER_STARTS = [(60, 60), (150, 150)]


def explore_bench_maps() -> list[Path]:
    return sorted(EXPLORE_BENCH.glob("*.yaml"))


@pytest.fixture
def room_yaml() -> Path:
    path = EXPLORE_BENCH / "room.yaml"
    if not path.exists():
        pytest.skip(f"Explore-Bench maps not found at {EXPLORE_BENCH}")
    return path
