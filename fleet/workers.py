"""Independent runs spread over this machine's cores: a learner's evaluations (an
:data:`agents.explore.RunMap`), ``fleet eval``'s Table I and the generalization protocol.

During a training's evaluation the environments stand still and the learner process has nothing to do, and
an evaluation job is many runs on one core. :func:`fork_map` forks its workers when it is called: each run
sees the parent as it is (the actors just exported, the maps, the trainer) without anything being sent to
it, and only the runs' results (figures, a run's record) come back, from these workers only. The runs are
independent and deterministic, so the results are those of running them one after another, in order.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")
_RUN: Callable[[int], object] | None = None  # the run the forked workers call (set just before they fork)
PR_SET_PDEATHSIG = 1


def cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def fork_map(run: Callable[[int], T], n: int, workers: int | None = None,
             done: Callable[[int, T], None] | None = None) -> list[T]:
    """``[run(0), ..., run(n - 1)]`` on up to ``workers`` (default: every core) forked processes; here, in
    turn, when only one would work. ``done(i, result)`` is called here as each result comes, in order (for
    progress). An error in a run is raised here."""
    global _RUN
    workers = min(workers or cores(), n)
    if workers < 2:
        return [_noted(i, run(i), done) for i in range(n)]
    _RUN = run
    try:
        with mp.get_context("fork").Pool(workers, initializer=_die_with_parent) as pool:
            return [_noted(i, r, done) for i, r in enumerate(pool.imap(_call, range(n), chunksize=1))]
    finally:
        _RUN = None


def _noted(i: int, result: T, done: Callable[[int, T], None] | None) -> T:
    if done is not None:
        done(i, result)
    return result


def _call(i: int) -> object:
    assert _RUN is not None  # set before the fork
    return _RUN(i)


def _die_with_parent() -> None:
    """A worker ends when the process that forked it does (Linux), so that a parent killed mid-evaluation
    leaves no worker holding its pipes (the learner process waits for its pipe to close)."""
    with contextlib.suppress(OSError, AttributeError):  # not Linux: the workers end with the pool
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
