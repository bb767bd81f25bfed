"""scripts/decision_sensitivity.py: a forked child that takes the scorer's own pick reproduces the parent's run."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_children_follow_each_candidate_and_reproduce_the_pick(tmp_path: Path) -> None:
    out = tmp_path / "probe.json"
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "decision_sensitivity.py"), "--only", "office",
                        "--seeds", "1", "--prob", "0.004", "--top", "3", "--rerun-base", "--out", str(out)],
                       capture_output=True, text=True, timeout=300, check=True)
    data = json.loads(out.read_text())
    figures = data["summary"]
    assert json.loads(p.stdout.strip().splitlines()[-1])["decisions"] == figures["decisions"]
    records = data["records"]
    assert figures["decisions"] == len(records) >= 1
    done, total = figures["reruns_identical"].split("/")
    assert done == total == str(len(records))  # the same seed, the same choices: the same D98
    for r in records:
        assert str(r["base"]) not in r["d98"] and 1 <= len(r["d98"]) <= 2  # the two others of the top three
        assert r["rerun_d98"] == r["base_d98"] > 0
    changes = [d / r["base_d98"] - 1 for r in records for d in r["d98"].values()]
    assert figures["alternatives"] == len(changes)
    assert figures["best_of_tried_mean"] == pytest.approx(
        sum(min(0.0, *[d / r["base_d98"] - 1 for d in r["d98"].values()]) for r in records) / len(records))
