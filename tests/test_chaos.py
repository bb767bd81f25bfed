"""The chaos script's short form: fleets with random SIGKILLs and rejoins lose no map data and leave nothing behind."""

from __future__ import annotations

from pathlib import Path

import pytest

from fleet.testing.chaos import chaos, summary


@pytest.mark.slow
@pytest.mark.e2e
def test_chaos_runs_complete_and_lose_no_cells(tmp_path: Path) -> None:
    reports = chaos(3, seed=1, out=tmp_path)
    s = summary(reports)
    assert s["kills"] >= 3 and s["rejoins"] >= 1  # the seed gives real faults in every run
    assert s["survivor_runs_not_completed"] == 0
    assert s["cells_lost"] == 0 and s["cells_published"] > 0
    assert s["leftover_processes"] == 0
    assert not s["failed_runs"]
