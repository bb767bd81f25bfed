"""A learner's evaluation runs spread over this machine's cores (an :data:`agents.explore.RunMap`).

During an evaluation the environments stand still and the learner process has nothing to do, so one core
would do all the work. :func:`fork_map` forks its workers when it is called: each run sees the parent as it
is (the actors just exported, the maps, the trainer) without anything being sent to it, and only the runs'
results (small dicts of figures) come back. The runs are independent and deterministic, so the results are
those of running them one after another, in the same order.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
from collections.abc import Callable

from agents.explore import run_in_turn

_RUN: Callable[[int], dict] | None = None  # the run the forked workers call (set just before they fork)
PR_SET_PDEATHSIG = 1


def cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def fork_map(run: Callable[[int], dict], n: int, workers: int | None = None) -> list[dict]:
    """``[run(0), ..., run(n - 1)]`` on up to ``workers`` (default: every core) forked processes; here, in
    turn, when only one would work. An error in a run is raised here."""
    global _RUN
    workers = min(workers or cores(), n)
    if workers < 2:
        return run_in_turn(run, n)
    _RUN = run
    try:
        with mp.get_context("fork").Pool(workers, initializer=_die_with_parent) as pool:
            return pool.map(_call, range(n), chunksize=1)
    finally:
        _RUN = None


def _call(i: int) -> dict:
    assert _RUN is not None  # set before the fork
    return _RUN(i)


def _die_with_parent() -> None:
    """A worker ends when the process that forked it does (Linux), so that a parent killed mid-evaluation
    leaves no worker holding its pipes (the learner process waits for its pipe to close)."""
    with contextlib.suppress(OSError, AttributeError):  # not Linux: the workers end with the pool
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
