"""The soak script's short form: a free-running fleet with periodic kills and rejoins keeps its memory flat."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

SOAK = Path(__file__).resolve().parents[1] / "scripts" / "soak.py"


@pytest.mark.slow
@pytest.mark.e2e
def test_short_soak_holds_memory_and_drops_nothing() -> None:
    p = subprocess.run([sys.executable, str(SOAK), "--minutes", "0.45", "--robots", "4", "--map", "office",
                        "--kill-every", "8", "--warmup", "10", "--speed", "4"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "dropped (inbox full) 0" in p.stdout and "processes that died unasked: none" in p.stdout
    assert "1 kills" in p.stdout or "2 kills" in p.stdout or "3 kills" in p.stdout
