"""Evaluation runs on forked workers (fleet.workers): the runs in turn's results, in order, for every learner."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents import scorer
from agents.explore import run_in_turn
from agents.scorer import ScorerConfig, ScorerTrainer
from fleet.workers import fork_map
from world.splits import episodes

from .conftest import open_room, small_env, wait_until
from .test_learner_process import assert_same_outputs, gone, run


def test_fork_map_runs_in_other_processes_and_keeps_the_order() -> None:
    parent = os.getpid()
    got = fork_map(lambda i: {"i": i, "square": i * i, "pid": os.getpid()}, 7, workers=2)
    assert [g["i"] for g in got] == list(range(7)) and [g["square"] for g in got] == [i * i for i in range(7)]
    assert parent not in {g["pid"] for g in got}
    assert fork_map(lambda i: {"pid": os.getpid()}, 1) == [{"pid": parent}]  # one run: no worker to fork


def test_an_error_in_a_run_is_raised_here() -> None:
    def run_(i: int) -> dict:
        if i == 2:
            raise ValueError("run 2 failed")
        return {}

    with pytest.raises(ValueError, match="run 2 failed"):
        fork_map(run_, 4, workers=2)


def test_maddpg_training_evaluated_on_workers_gives_the_same_results(tmp_path: Path) -> None:
    run(tmp_path / "in-turn", None, eval_episodes=3)
    run(tmp_path / "workers", None, eval_episodes=3, run_map=lambda f, n: fork_map(f, n, workers=2))
    assert_same_outputs(tmp_path / "in-turn", tmp_path / "workers")
    assert all(r["eval_reward"] for r in csv.DictReader((tmp_path / "workers" / "train.csv").open())
               if r["episode"] in ("2", "4"))


@pytest.mark.parametrize("held_out", [False, True])
def test_scorer_evaluated_on_workers_gives_the_same_figures_and_best(tmp_path: Path, held_out: bool) -> None:
    env = small_env()
    eps = episodes([open_room()], (2, 3), seeds=1) if held_out else None
    figures = {}
    for name, run_map in (("in-turn", run_in_turn), ("workers", lambda f, n: fork_map(f, n, workers=2))):
        t = ScorerTrainer(ScorerConfig(eval_episodes=3, scorer_hidden=8, hidden=(8,)), 2, env.state_dim)
        figures[name] = scorer.evaluate_and_save(t, env, tmp_path / name, eps, run_map)
        assert t.best == (0, figures[name]["eval_cost"])
    assert figures["in-turn"] == figures["workers"]
    a, b = (np.load(tmp_path / name / "best" / "scorer.npz") for name in ("in-turn", "workers"))
    assert all(np.array_equal(a[k], b[k]) for k in a.files)


KILLED_MID_EVALUATION = """
import os, signal, sys, time
from fleet.workers import fork_map

def run(i):
    os.write(1, f"{os.getpid()}\\n".encode())  # one write: the two workers' lines never interleave
    if i == 0:
        time.sleep(0.5)  # both workers have started
        os.kill(os.getppid(), signal.SIGKILL)
    time.sleep(60)
    return {}

fork_map(run, 2, workers=2)
"""


def test_workers_end_when_their_parent_is_killed() -> None:
    root = Path(__file__).resolve().parent.parent
    p = subprocess.run([sys.executable, "-c", KILLED_MID_EVALUATION], capture_output=True, text=True, timeout=60,
                       cwd=root, env={**os.environ, "PYTHONPATH": str(root)})
    assert p.returncode == -signal.SIGKILL, p.stderr
    pids = [int(x) for x in p.stdout.split()]
    assert len(pids) == 2
    for pid in pids:
        wait_until(lambda pid=pid: gone(pid), 10, f"worker {pid} to exit")


def test_table1_on_workers_equals_one_process(tmp_path: Path, room_yaml: Path) -> None:
    from fleet.evaluate import evaluate, table1_maps

    seen: list[tuple] = []
    runs = {w: evaluate(table1_maps(room_yaml), ["greedy", "cost_function@untuned"], 2, tmp_path / str(w), {},
                        progress=lambda *a: seen.append(a), workers=w) for w in (1, 2)}
    assert runs[1] == runs[2] and len(runs[2]["runs"]) == 4
    assert seen[:4] == seen[4:] == [("greedy", "room", 0), ("greedy", "room", 1), ("cost_function@untuned", "room", 0),
                                    ("cost_function@untuned", "room", 1)]
