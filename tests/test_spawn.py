"""fleet.spawn: children in sessions of their own, logged, and reaped (SIGTERM, then SIGKILL)."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

from fleet.spawn import python_module, reap, spawn, terminate


def _py(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def test_spawn_logs_in_a_session_of_its_own(tmp_path: Path) -> None:
    log = tmp_path / "child.log"
    log.write_text("old contents\n")
    p = spawn(_py("import os, sys; print('out', os.environ.get('SPAWN_T')); print('err', file=sys.stderr); "
                  "print(sys.stdin.read() == '')"), log, env={**os.environ, "SPAWN_T": "here"})
    assert os.getsid(p.pid) == p.pid and os.getpgid(p.pid) == p.pid
    assert p.wait(timeout=30) == 0
    assert log.read_text().split() == ["out", "here", "err", "True"]  # truncated; stderr with stdout; no stdin


def test_spawn_without_a_log_discards_the_output() -> None:
    p = spawn(_py("print('x' * 100000)"))
    assert p.wait(timeout=30) == 0


def test_reap_waits_then_terminates_then_kills(tmp_path: Path) -> None:
    done = spawn(_py("pass"))
    polite = spawn(_py("import time; time.sleep(60)"))
    stubborn = spawn(_py("import signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                         "print('ready', flush=True); time.sleep(60)"), tmp_path / "stubborn.log")
    while "ready" not in (tmp_path / "stubborn.log").read_text():
        time.sleep(0.05)
    t0 = time.monotonic()
    reap([done, polite, stubborn], grace_s=0.5)
    assert time.monotonic() - t0 < 20
    assert done.returncode == 0
    assert polite.returncode == -signal.SIGTERM
    assert stubborn.returncode == -signal.SIGKILL


def test_terminate_does_not_wait() -> None:
    p = spawn(python_module("fleet.spawn"))  # imports and ends at once: nothing runs by then
    q = spawn(_py("import time; time.sleep(60)"))
    p.wait(timeout=30)
    terminate([p, q])
    assert q.wait(timeout=30) == -signal.SIGTERM
