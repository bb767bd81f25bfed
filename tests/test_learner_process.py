"""The learner in a child process (fleet.learner): the learner thread's results exactly, resume, errors, exits."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.env import ExplorationEnv
from agents.explore import RunMap, run_in_turn
from agents.maddpg import Config, Trainer, train
from fleet import learner
from fleet.learner import LearnerError, ProcessLearner
from fleet.workers import cores

from .conftest import FLEET, open_room, small_env, wait_until

CFG = {"eval_every": 2, "eval_episodes": 1, "batch_size": 16, "hidden": (8,), "envs": 2, "utd": 0.5}


def run(out: Path, runner, episodes: int = 4, resume: Path | None = None, run_map: RunMap = run_in_turn,
        **kw) -> Trainer:
    """A short training run on the small room, with the learner thread (``runner`` None) or ``runner``, its
    evaluations' runs spread by ``run_map``."""
    env = ExplorationEnv([open_room()], small_env().config, seed=0)
    return train(Config(episodes=episodes, **{**CFG, **kw}), env, small_env(), out, resume=resume, runner=runner,
                 run_map=run_map)


def rows(out: Path) -> list[dict]:
    """``train.csv`` without its wall times."""
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader((out / "train.csv").open())]


def same(a, b) -> bool:
    """Whether two checkpoint contents are equal, tensor for tensor."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    return a == b


def assert_same_outputs(a: Path, b: Path) -> None:
    """The same train.csv, exported actors (last and best) and checkpoint in run directories ``a`` and ``b``."""
    assert rows(a) == rows(b)
    for name in ("actor_0.npz", "actor_1.npz", "best/actor_0.npz", "best/actor_1.npz"):
        x, y = np.load(a / name), np.load(b / name)
        assert x.files == y.files and all(np.array_equal(x[k], y[k]) for k in x.files), name
    x, y = (torch.load(p / "checkpoint.pt", weights_only=True) for p in (a, b))
    assert same(x, y)


def test_process_learner_gives_the_learner_threads_results(tmp_path: Path) -> None:
    thread, process = run(tmp_path / "thread", None), run(tmp_path / "process", ProcessLearner)
    assert process.updates == thread.updates > 0 and process.runner is None  # closed
    assert_same_outputs(tmp_path / "thread", tmp_path / "process")
    assert any(r["critic_loss"] for r in rows(tmp_path / "process"))


def test_process_learner_spawned_gives_the_same_results(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A spawned child (as for a GPU: the tensors cross by their shared-memory handles) learns the same."""
    monkeypatch.setattr(learner, "start_method", lambda device, threads=1: "spawn")
    run(tmp_path / "thread", None, episodes=2)
    run(tmp_path / "spawn", ProcessLearner, episodes=2)
    assert_same_outputs(tmp_path / "thread", tmp_path / "spawn")


def test_process_learner_resumes_as_the_thread_does(tmp_path: Path) -> None:
    for name, runner in (("thread", None), ("process", ProcessLearner)):
        run(tmp_path / name, runner, episodes=2)
        shutil.copy(tmp_path / name / "checkpoint.pt", tmp_path / f"{name}.pt")
        resumed = run(tmp_path / name, runner, episodes=4, resume=tmp_path / f"{name}.pt")
        assert resumed.episode == 4
    assert [r["episode"] for r in rows(tmp_path / "process")] == ["1", "2", "3", "4"]
    assert_same_outputs(tmp_path / "thread", tmp_path / "process")


def filled_trainer() -> Trainer:
    """A trainer whose buffer holds a batch of random transitions."""
    env = small_env()
    t = Trainer(Config(hidden=(8,), batch_size=16), 2, env.obs_dim, env.state_dim)
    rng = np.random.default_rng(0)
    shapes = [(2, env.obs_dim), (env.state_dim,), (2,), (2,), (2, env.obs_dim), (env.state_dim,), ()]
    t.buffer.add_block(*(rng.random((20, *s), dtype=np.float32) for s in shapes))
    return t


def test_a_learner_that_dies_is_a_clear_error() -> None:
    t = filled_trainer()
    runner = ProcessLearner(t)
    try:
        runner.start(2)
        assert len(runner.finish()) == 2
        os.kill(runner.process.pid, signal.SIGKILL)
        runner.process.join(5)
        with pytest.raises(LearnerError, match=r"learner process \(pid \d+\) died \(signal 9\)"):
            runner.start(1)
            runner.finish()
    finally:
        runner.close()


def test_an_error_in_the_learner_is_raised_in_the_parent() -> None:
    t = filled_trainer()
    t.buffer.count = 0  # nothing to sample: the child's update raises
    runner = ProcessLearner(t)
    try:
        runner.start(1)
        with pytest.raises(LearnerError, match=r"(?s)learner process failed:.*Traceback.*ValueError"):
            runner.finish()
        runner.process.join(5)
        assert runner.process.exitcode == 1
    finally:
        runner.close()


def test_an_out_of_turn_reply_is_a_clear_error() -> None:
    runner = ProcessLearner(filled_trainer())
    try:
        runner.start(1)  # its reply is "updated", not the "state" that pull() waits for
        with pytest.raises(LearnerError, match="replied 'updated' to a 'state' request"):
            runner.pull()
    finally:
        runner.close()


def test_no_shared_memory_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def full(self: torch.Tensor) -> torch.Tensor:
        raise RuntimeError("No space left on device")

    monkeypatch.setattr(torch.Tensor, "share_memory_", full)
    with pytest.raises(LearnerError, match="no shared memory for the replay buffer.*--learner-thread"):
        ProcessLearner(filled_trainer())


def gone(pid: int) -> bool:
    """Whether process ``pid`` has exited (a zombie nobody reaped counts)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in "ZX"
    except (FileNotFoundError, ProcessLookupError):
        return True


ORPHAN = """
import os, signal
from tests.test_learner_process import filled_trainer
from fleet.learner import ProcessLearner
runner = ProcessLearner(filled_trainer())
print(runner.process.pid, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_the_learner_exits_when_its_parent_dies() -> None:
    root = Path(__file__).resolve().parent.parent
    p = subprocess.run([sys.executable, "-c", ORPHAN], capture_output=True, text=True, timeout=60, cwd=root,
                       env={**os.environ, "PYTHONPATH": str(root)})
    assert p.returncode == -signal.SIGKILL, p.stderr
    pid = int(p.stdout.split()[0])
    wait_until(lambda: gone(pid), 10, f"the orphaned learner {pid} to exit")


@pytest.mark.slow
def test_ctrl_c_stops_training_and_its_learner(tmp_path: Path) -> None:
    """Ctrl-C (SIGINT to the whole process group): exit 130 with the checkpoint's note, no learner left behind."""
    p = subprocess.Popen([*FLEET, "train", "--map", "office", "--episodes", "1000", "--max-steps", "6",
                          "--eval-every", "1", "--eval-episodes", "1", "--out", str(tmp_path), "--quiet"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=_hear_ctrl_c)
    try:
        wait_until((tmp_path / "checkpoint.pt").exists, 120, "the first checkpoint", interval=0.2)
        assert len(_members(p.pid)) == 2  # fleet train and its learner
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        p.kill()
    assert p.returncode == 130 and "interrupted" in err, err
    for pid in _members(p.pid):
        wait_until(lambda pid=pid: gone(pid), 10, f"process {pid} of the training's group to exit")


def _members(group: int) -> list[int]:
    """The processes of process group ``group``, exited ones included until they are reaped."""
    return [int(d.name) for d in Path("/proc").iterdir() if d.name.isdigit() and _group(d) == group]


def _hear_ctrl_c() -> None:
    """SIGINT back to its default in the child: a shell's background job (how tests may run) ignores it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _group(proc: Path) -> int | None:
    """The process group of the process at ``/proc/PID`` (None once it is gone)."""
    try:
        return int((proc / "stat").read_text().rsplit(")", 1)[1].split()[2])
    except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
        return None


@pytest.mark.slow
def test_fleet_train_learns_the_same_in_a_learner_process_and_thread(tmp_path: Path) -> None:
    common = ["train", "--map", "office", "--episodes", "3", "--envs", "2", "--max-steps", "6", "--batch-size", "8",
              "--eval-every", "2", "--eval-episodes", "1", "--quiet"]
    for name, extra in (("process", []), ("thread", ["--learner-thread"])):
        p = subprocess.run([*FLEET, *common, "--out", str(tmp_path / name), *extra], capture_output=True, text=True,
                           timeout=300)
        assert p.returncode == 0, p.stderr
    assert_same_outputs(tmp_path / "process", tmp_path / "thread")
    assert int(rows(tmp_path / "process")[-1]["updates"]) > 0


def _updated_weights(threads: list[int]) -> list[torch.Tensor]:
    """Room-sized networks after updates whose phases ran on the given thread counts, in turn."""
    n, obs_dim, state_dim = 2, 2306, 2308
    t = Trainer(Config(batch_size=50), n, obs_dim, state_dim)
    rng = np.random.default_rng(0)
    shapes = [(n, obs_dim), (state_dim,), (n,), (n,), (n, obs_dim), (state_dim,), ()]
    t.buffer.add_block(*(rng.random((200, *s), dtype=np.float32) for s in shapes))
    turn = iter(threads * 100)
    t.phase_hook = lambda: torch.set_num_threads(next(turn))
    before = torch.get_num_threads()
    try:
        for _ in range(6):
            t.update()
    finally:
        torch.set_num_threads(before)
    return [p.detach().clone() for part in (t.nets.actor, t.nets.critic) for p in part.parameters()]


def test_an_update_does_not_depend_on_its_thread_count() -> None:
    """What lets the learner process widen to every core whenever the parent waits (ThreadSwitch)."""
    one = _updated_weights([1])
    for schedule in ([2], [1, 2, 2, 1], [2, 1]):
        assert all(torch.equal(a, b) for a, b in zip(one, _updated_weights(schedule), strict=True))


def test_thread_switch_widens_while_the_parent_waits() -> None:
    import ctypes

    idle, before = ctypes.c_byte(0), torch.get_num_threads()
    switch = learner.ThreadSwitch(idle, 1)
    try:
        switch()
        assert torch.get_num_threads() == 1
        idle.value = 1
        switch()
        assert torch.get_num_threads() == max(1, cores())
        idle.value = 0
        switch()
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_more_torch_threads_spawn_the_learner() -> None:
    """A forked child's OpenMP regions on more than one thread would wait forever for the parent's workers:
    with more than one torch thread (or a GPU) the learner is spawned."""
    assert learner.start_method(torch.device("cpu"), 1) == "fork"
    assert learner.start_method(torch.device("cpu"), 2) == "spawn"
    assert learner.start_method(torch.device("cuda"), 1) == "spawn"


def test_fleet_train_with_two_torch_threads_finishes(tmp_path: Path) -> None:
    """It hung before the learner was spawned for more threads."""
    p = subprocess.run([*FLEET, "train", "--map", "office", "--episodes", "2", "--envs", "2", "--max-steps", "6",
                        "--batch-size", "8", "--eval-every", "2", "--eval-episodes", "1", "--quiet", "--torch-threads",
                        "2", "--out", str(tmp_path)], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    assert int(rows(tmp_path)[-1]["updates"]) > 0


def test_a_forked_learner_widens_only_when_told() -> None:
    """Library callers (a process that may hold OpenMP workers, like this test run) get a one-thread child."""
    for widen in (False, True):
        t = filled_trainer()
        runner = learner.ProcessLearner(t, widen=widen)
        try:
            assert runner.widens is widen
        finally:
            runner.close()
