"""scripts/angle_ceiling.py: the angle rule steered by the scorer, by constants and with its angle off."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_angle_ceiling_rows_and_weight_zero() -> None:
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "angle_ceiling.py"), "--only", "gen17_100x118",
                        "--robots", "2", "--direction-weight", "0", "30", "--grid", "2"],
                       capture_output=True, text=True, timeout=300, check=True)
    lines = [json.loads(x) for x in p.stdout.strip().splitlines()]
    rows = {(r["weight"], r["method"]): r for r in lines[:-1]}
    assert set(rows) == {(w, m) for w in (0.0, 30.0) for m in ("actor", "oracle", "constant", "rule-only")}
    # With weight 0 the angle plays no part: every row is the rule alone, to the digit.
    assert len({rows[0.0, m]["d98"] for m in ("actor", "oracle", "constant", "rule-only")}) == 1
    assert rows[30.0, "rule-only"] == dict(rows[0.0, "rule-only"], weight=30.0)  # rule-only ignores the weight
    assert rows[30.0, "oracle"]["d98"] != rows[0.0, "oracle"]["d98"]  # with a weight the scorer steers
    (s0, s30) = lines[-1]["summary"]
    assert s0["oracle_vs_best_ablation"] == 1.0 and s0["episodes"] == s30["episodes"] == 1
    assert s30["oracle_vs_best_ablation"] == pytest.approx(
        rows[30.0, "oracle"]["d98"] / min(rows[30.0, "constant"]["d98"], rows[30.0, "rule-only"]["d98"]), abs=1e-4)
