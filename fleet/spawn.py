"""Child processes of the fleet: how they are started and how they are stopped, in one place.

Every process that the launcher, an arena, the trainer or the dashboard starts is started by
:func:`spawn`: its own PID (``subprocess``, never fork), a session of its own (Ctrl-C in the
terminal reaches the parent only, which then stops its children in order instead of every
process dying at once), stdin from ``/dev/null``, stdout and stderr together into one log file
(or discarded). :func:`reap` waits for a group of them, then SIGTERMs, then SIGKILLs whatever
still runs; :func:`terminate` only asks (SIGTERM) and does not wait.

It imports nothing else from the package.
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping
from pathlib import Path

REAP_AFTER_TERM_S = 3.0  # how long :func:`reap` waits after its SIGTERM before it SIGKILLs


def python_module(module: str, *args: str) -> list[str]:
    """The command line that runs ``python -m module args...`` with this interpreter."""
    return [sys.executable, "-m", module, *args]


def spawn(argv: list[str], log: Path | None = None, env: Mapping[str, str] | None = None) -> subprocess.Popen:
    """Start ``argv`` in a new session, its stdout and stderr in ``log`` (truncated; ``None``: discarded).

    ``env`` is the child's whole environment (``None``: this process's). The log file is the child's
    own: the parent's handle is closed once the child holds it.
    """
    if log is None:
        return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                stdin=subprocess.DEVNULL, start_new_session=True, env=env)
    with log.open("w") as f:
        return subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env=env)


def reap(procs: Iterable[subprocess.Popen], grace_s: float = 10.0) -> None:
    """Wait up to ``grace_s`` for every process; then SIGTERM, then SIGKILL, whatever still runs.

    After the SIGTERM each process gets :data:`REAP_AFTER_TERM_S` more (and every wait at least 0.1 s),
    so ``grace_s=0`` stops them at once but still lets them leave cleanly.
    """
    procs = list(procs)
    deadline = time.monotonic() + grace_s
    for sig in (None, signal.SIGTERM, signal.SIGKILL):
        for p in procs:
            if p.poll() is None and sig is not None:
                p.send_signal(sig)
        for p in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
        if all(p.poll() is not None for p in procs):
            return
        deadline = time.monotonic() + REAP_AFTER_TERM_S


def terminate(procs: Iterable[subprocess.Popen]) -> None:
    """SIGTERM every process that still runs, without waiting for any."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
