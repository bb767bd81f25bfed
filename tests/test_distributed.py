"""Distributed training end to end: a trainer process, arena processes (world + robot processes), real Zenoh."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agents.actor_numpy import NumpyActor
from agents.candidates import N_FEATURES
from agents.observation import observation_vector
from fleet import messages as m
from fleet.train_robot import TrainingRobot
from fleet.transport import Node, free_port, make_config
from world.grid import FREE, OCCUPIED, UNKNOWN

from .conftest import FLEET, STARTS, wait_until
from .netns import netns_available, two_hosts

SHORT = ["--max-steps", "10"]


def env_args(room_yaml: Path, run: str) -> list[str]:
    return ["--map", str(room_yaml), "--starts", *STARTS, "--run", run, *SHORT]


def rows(out: Path) -> list[dict]:
    path = out / "train.csv"
    if not path.exists():
        return []
    with path.open() as f:
        return [r for r in csv.DictReader(f) if r.get("wall_s")]


def robot_pids(log: Path) -> list[int]:
    found = re.search(r"pids \[([\d, ]+)\]", log.read_text())
    return [int(x) for x in found.group(1).split(",")] if found else []


def dead(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.mark.slow
@pytest.mark.e2e
def test_distributed_training_end_to_end(tmp_path: Path, room_yaml: Path) -> None:
    out = tmp_path / "dist"
    p = subprocess.run([*FLEET, "train", "--distributed", "--arenas", "2", *env_args(room_yaml, "e2e"),
                        "--episodes", "8", "--eval-every", "4", "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    log = rows(out)
    assert [int(r["episode"]) for r in log] == list(range(1, 9))
    assert {r["arena"] for r in log} == {"0", "1"}  # both arenas fed the trainer
    assert all(r["eval_reward"] for r in log if int(r["episode"]) % 4 == 0)
    s = json.loads((out / "trainer.json").read_text())
    for a in s["arenas"].values():  # intact and in order: nothing missing, nothing reordered
        assert a["missing"] == 0 and a["out_of_order"] == 0
    assert sum(a["transitions"] for a in s["arenas"].values()) == s["transitions"]
    assert s["transitions"] >= sum(int(r["steps"]) for r in log)
    # One update per 4 transitions (the default utd, 0.25) once a batch of 50 is there.
    assert s["updates"] == int((s["transitions"] - 49) * 0.25 + 1e-9)
    assert s["rejected"] == 0
    for u in range(2):
        assert NumpyActor.load(out / f"actor_{u}.npz").obs_dim == 4 * 24**2 + 2
    assert (out / "checkpoint.pt").exists() and (out / "reward_curve.png").exists()
    for proc in s["arena_processes"]:
        assert proc["exit_code"] == 0 and dead(proc["pid"])
    for k in range(2):
        assert all(dead(pid) for pid in robot_pids(out / "logs" / f"arena{k}.log"))


def local_map() -> tuple[np.ndarray, tuple[int, int]]:
    grid = np.full((40, 40), UNKNOWN, np.uint8)
    grid[10:30, 10:30] = FREE
    grid[10, 10:30] = OCCUPIED
    return grid, (20, 20)


def weights(seed: int, version: int, obs_size: int = 4) -> m.Weights:
    rng = np.random.default_rng(seed)
    d = 4 * obs_size**2 + 2
    return m.weights_message(version, 0, "maddpg", obs_size, [rng.normal(size=(16, d)), rng.normal(size=(1, 16))],
                             [rng.normal(size=16), rng.normal(size=1)])


def test_weights_reach_a_robot_and_change_its_actions() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    grid, pose = local_map()
    known = np.flatnonzero(grid.ravel() != UNKNOWN)
    with Node(make_config("router", listen=[ep])) as node:
        node.subscribe(m.key("wt-a0", "robot", 0, "plan"), "plan")
        node.token(m.key("wt-a0", "alive", "world"))
        robot = subprocess.Popen([sys.executable, "-m", "fleet.train_robot", "--run", "wt", "--arena-run", "wt-a0",
                                  "--robot", "0", "--connect", ep], stderr=subprocess.PIPE, text=True)
        try:
            wait_until(lambda: node.alive_tokens(m.key("wt-a0", "alive", "robot", 0), timeout=0.5), 30, "robot")
            obs = observation_vector(grid, pose, 4)

            def ask(seq: int, w: m.Weights, cells: m.Cells) -> m.Plan:
                for _ in range(50):
                    node.put(m.key("wt", "train", "weights", 0), w)
                    time.sleep(0.1)  # the weights land before the decide (a tampered set gives no version to poll)
                    node.put(m.key("wt-a0", "robot", 0, "decide"),
                             m.Decide(0, seq, seq, 0, grid.shape, pose, cells, 4, 1, 10, 0.0))
                    item = node.inbox.get(timeout=2.0)
                    if item is not None:
                        return m.decode(item.payload, m.Plan)
                raise AssertionError("no plan")

            first = ask(1, weights(0, 10), m.Cells(known, grid.ravel()[known]))
            a = NumpyActor(weights(0, 10).weights, weights(0, 10).biases)
            assert first.weights_version == 10
            assert abs(first.action - float(a(obs)[0])) < 1e-5  # no noise asked: exactly the actor's direction
            assert first.path.size > 1  # a frontier was chosen and a path planned
            second = ask(2, weights(1, 20), m.Cells.empty())
            b = NumpyActor(weights(1, 20).weights, weights(1, 20).biases)
            assert second.weights_version == 20
            assert abs(second.action - float(b(obs)[0])) < 1e-5
            assert abs(second.action - first.action) > 1e-3
            tampered = weights(2, 30)
            tampered.weights[0][0, 0] += 1.0  # the checksum no longer matches
            third = ask(3, tampered, m.Cells.empty())
            assert third.weights_version == 20  # rejected: the robot kept its last good weights
            node.put(m.key("wt-a0", "robot", 0, "decide"),
                     m.Decide(0, 4, 4, 0, grid.shape, pose, m.Cells.empty(), 4, 1, 10, 0.0, done=True))
            assert robot.wait(timeout=20) == 0
        finally:
            if robot.poll() is None:
                robot.kill()
                robot.wait()


@pytest.mark.slow
@pytest.mark.e2e
def test_arena_death_new_arena_and_trainer_restart(tmp_path: Path, room_yaml: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "faults"
    env = env_args(room_yaml, "faults")
    trainer_cmd = [*FLEET, "trainer", "--listen", ep, "--episodes", "24", "--eval-every", "2", "--out", str(out),
                   "--quiet", *env]
    procs: dict[str, subprocess.Popen] = {}

    def arena(k: int) -> subprocess.Popen:
        procs[f"arena{k}"] = subprocess.Popen([*FLEET, "arena", "--connect", ep, "--arena", str(k), "--logs",
                                               str(tmp_path / "logs"), *env], stderr=subprocess.PIPE, text=True)
        return procs[f"arena{k}"]

    try:
        procs["trainer"] = subprocess.Popen(trainer_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        arena(0)
        arena(1)
        wait_until(lambda: len(rows(out)) >= 3, 120, "3 episodes")
        os.kill(procs["arena0"].pid, signal.SIGKILL)
        procs["arena0"].wait()
        n = len(rows(out))

        def from_arena(k: str) -> int:
            return sum(r["arena"] == k for r in rows(out)[n:])

        wait_until(lambda: from_arena("1") >= 3, 120, "training to go on without arena 0")
        late = from_arena("0")  # arena 0's episodes still in flight when it died (within its lead of 10 steps)
        assert late <= 2
        wait_until(lambda: from_arena("1") >= 5, 120, "more episodes from arena 1")
        assert from_arena("0") == late  # nothing more from the dead arena
        arena(2)
        wait_until(lambda: "2" in {r["arena"] for r in rows(out)}, 120, "the new arena's first episode")
        wait_until(lambda: (out / "checkpoint.pt").exists(), 60, "a checkpoint")
        os.kill(procs["trainer"].pid, signal.SIGKILL)
        procs["trainer"].wait()
        before = len(rows(out))
        # No event marks "paused": the arenas are watched for 2 s of the outage and must stay up throughout.
        gap_end = time.monotonic() + 2.0
        while time.monotonic() < gap_end:
            assert procs["arena1"].poll() is None and procs["arena2"].poll() is None  # paused, not gone
            time.sleep(0.1)
        procs["trainer"] = subprocess.Popen([*trainer_cmd, "--resume", str(out / "checkpoint.pt")],
                                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _, err = procs["trainer"].communicate(timeout=240)
        assert procs["trainer"].returncode == 0, err
        assert procs["arena1"].wait(timeout=30) == 0 and procs["arena2"].wait(timeout=30) == 0
        log = rows(out)
        assert int(log[-1]["episode"]) == 24
        assert len(log) > before  # the restarted trainer logged more episodes
        s = json.loads((out / "trainer.json").read_text())
        assert s["updates"] > 0 and all(a["out_of_order"] == 0 for a in s["arenas"].values())
        for pid in robot_pids(tmp_path / "logs" / "arena0-robot0.log") + [procs["arena0"].pid]:
            assert dead(pid)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()


@pytest.mark.slow
@pytest.mark.e2e
def test_one_arena_learns_like_in_process_training(tmp_path: Path, room_yaml: Path) -> None:
    common = [*env_args(room_yaml, "cmp")[:-2], "--max-steps", "20", "--episodes", "8", "--eval-every", "8",
              "--quiet", "--seed", "3"]
    p1 = subprocess.run([*FLEET, "train", *common, "--out", str(tmp_path / "inproc")], capture_output=True,
                        text=True, timeout=300)
    p2 = subprocess.run([*FLEET, "train", "--distributed", "--arenas", "1", *common, "--out", str(tmp_path / "dist")],
                        capture_output=True, text=True, timeout=300)
    assert p1.returncode == 0, p1.stderr
    assert p2.returncode == 0, p2.stderr
    a, b = rows(tmp_path / "inproc"), rows(tmp_path / "dist")
    assert len(a) == len(b) == 8
    ra, rb = np.mean([float(r["reward"]) for r in a]), np.mean([float(r["reward"]) for r in b])
    assert abs(ra - rb) < 0.35 * max(abs(ra), abs(rb))  # same setting and seed: the same scale of reward
    ca = [float(r["critic_loss"]) for r in a if r["critic_loss"]]
    cb = [float(r["critic_loss"]) for r in b if r["critic_loss"]]
    assert ca and cb  # both learned (updates ran)


@pytest.mark.skipif(bool(netns_available()), reason=netns_available() or "ok")
@pytest.mark.slow
@pytest.mark.e2e
def test_trainer_and_arenas_in_two_namespaces(tmp_path: Path, room_yaml: Path) -> None:
    procs: list[subprocess.Popen] = []
    with two_hosts("train", "10.212.0", procs) as (a, b):
        ep = "tcp/10.212.0.1:7448"
        out = tmp_path / "mh"
        env = env_args(room_yaml, "mh")
        trainer = subprocess.Popen(["ip", "netns", "exec", a, *FLEET, "trainer", "--listen", ep, "--episodes", "6",
                                    "--eval-every", "3", "--out", str(out), "--quiet", *env],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(trainer)
        for k in range(2):
            procs.append(subprocess.Popen(["ip", "netns", "exec", b, *FLEET, "arena", "--connect", ep, "--arena",
                                           str(k), *env], stdout=subprocess.PIPE, stderr=subprocess.PIPE))
        _, err = trainer.communicate(timeout=240)
        assert trainer.returncode == 0, err
        for p in procs[1:]:
            assert p.wait(timeout=30) == 0
        assert {r["arena"] for r in rows(out)} == {"0", "1"}


@pytest.mark.slow
@pytest.mark.e2e
def test_training_survives_malformed_traffic_on_every_key(tmp_path: Path, room_yaml: Path) -> None:
    from fleet.testing import fuzzing

    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "fuzz"
    proc = subprocess.Popen([*FLEET, "train", "--distributed", "--arenas", "1", "--listen", ep,
                             *env_args(room_yaml, "fz"), "--episodes", "6", "--eval-every", "3", "--out", str(out),
                             "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rng = np.random.default_rng(0)
    kinds: set[str] = set()
    sniffed: list[tuple[str, bytes]] = []
    try:
        with Node(make_config("client", connect=[ep])) as node:
            node.subscribe(m.key("fz", "train", "transition", "*"), "sniff")
            while proc.poll() is None:
                while (item := node.inbox.get(timeout=0)) is not None:
                    sniffed = [*sniffed[-2:], (item.key, item.payload)]
                for kind, key, payload in fuzzing.training_payloads("fz", [0], 2, rng, sniffed):
                    node.put_raw(key, payload)
                    kinds.add(kind)
                time.sleep(0.02)  # a round of bad messages every 20 ms while training runs
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert kinds >= set(fuzzing.TRAINING_KINDS) - {"forged_id"} | {"replay"}
    assert [int(r["episode"]) for r in rows(out)] == list(range(1, 7))  # training went on as normal
    s = json.loads((out / "trainer.json").read_text())
    assert s["rejected"] > 0 and s["arenas"]["0"]["out_of_order"] > 0  # replays counted and dropped
    assert s["updates"] == int((s["transitions"] - 49) * 0.25 + 1e-9)  # nothing bad reached the buffer
    assert all(p["exit_code"] == 0 for p in s["arena_processes"])
    arena_log = (out / "logs" / "arena0.log").read_text()
    assert "bad messages rejected" in arena_log and " 0 bad messages" not in arena_log
    for u in range(2):
        stats = json.loads((out / "logs" / f"arena0-robot{u}.log").read_text().strip().splitlines()[-1])
        assert stats["rejected"] > 0 and stats["decisions"] > 0


@pytest.mark.slow
@pytest.mark.e2e
@pytest.mark.parametrize("stay", [[], ["--stay-cost", "40"]], ids=["plain", "stay"])
def test_distributed_scorer_training_end_to_end(tmp_path: Path, room_yaml: Path, stay: list[str]) -> None:
    out = tmp_path / "scorer"
    p = subprocess.run([*FLEET, "train", "--algo", "scorer", "--distributed", "--arenas", "2",
                        *env_args(room_yaml, "sc"), "--episodes", "8", "--eval-every", "4", "--eval-episodes", "1",
                        "--batch-size", "16", "--out", str(out), "--quiet", *stay],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    log = rows(out)
    assert [int(r["episode"]) for r in log] == list(range(1, 9))
    # Eight episodes, as the MADDPG test runs: with 4, a fast arena could end them all before the other's first.
    assert {r["arena"] for r in log} == {"0", "1"}
    s = json.loads((out / "trainer.json").read_text())
    assert s["rejected"] == 0 and s["updates"] > 0
    for a in s["arenas"].values():  # both arenas fed the trainer, intact and in order
        assert a["transitions"] > 0 and a["missing"] == 0 and a["out_of_order"] == 0
    losses = [float(r["critic_loss"]) for r in log if r["critic_loss"]]
    assert losses and all(np.isfinite(losses))
    assert (out / "best" / "scorer.npz").exists() and (out / "checkpoint.pt").exists()
    e = subprocess.run([*FLEET, "explore", "--map", str(room_yaml), "--robots", "2", "--starts", *STARTS,
                        "--policy", "scorer", "--weights", str(out), "--out",
                        str(tmp_path / "run"), "--json", "--no-plot"], capture_output=True, text=True, timeout=300)
    assert e.returncode == 0, e.stderr
    assert json.loads(e.stdout.strip().splitlines()[-1])["coverage"] >= 0.98


class RecordingNode:
    """A stand-in for a Zenoh node: records what is put, subscribes to nothing."""

    def __init__(self) -> None:
        self.sent: list = []

    def subscribe(self, *args) -> None:
        pass

    watch_liveliness = token = subscribe

    def put(self, key: str, message) -> None:
        self.sent.append(message)


@pytest.mark.parametrize(("decide", "stay_cost"), [("step", 0.0), ("goal", 0.0), ("step", 40.0)])
def test_training_robot_chooses_as_in_process_training(decide: str, stay_cost: float) -> None:
    """A scorer robot process sees the candidates, keeps goals and acts as :class:`agents.scorer.Slot` does
    (a stay that in-process training overrules, the arena overrules the same way: the test above)."""
    from agents.env import parallel_env
    from agents.scorer import ScorerConfig, ScorerNet, Slot

    env = parallel_env(map="office", n_robots=2)
    env.track_changes = True
    slot = Slot(env, 12, seed=0, cfg=ScorerConfig(decide=decide, stay_cost=stay_cost))
    w = env.world
    truth = w.truth.cells.ravel()
    actor = ScorerNet().to_numpy()
    robots = [TrainingRobot(RecordingNode(), "t", "t-a0", u, seed=3) for u in range(2)]
    weights = m.scorer_weights_message(1, 0, actor.p, None, 12)
    kept = stays = 0
    for step in range(25):
        choice = np.zeros(2, int)
        for u, robot in enumerate(robots):
            robot.next_weights = weights
            ask = m.ScorerAsk(k_max=12, sensor_range=env.config.sensor_range, temperature=0.5, on_goal=decide == "goal",
                              stay_cost=stay_cost, mates=[w.poses[1 - u]],
                              claimed=[g for g in [slot.claimed[1 - u]] if g is not None])
            gained = np.concatenate(w.drain_changes(u))
            robot.decide(m.Decide(0, step, step, u, w.shape, w.poses[u], m.Cells(gained, truth[gained]), 8,
                                  env.config.min_frontier, env.config.max_moves, 0.0, scorer=ask))
            c = robot.node.sent[-1].scored
            assert np.array_equal(c.features, slot.cands[u].features) and np.array_equal(c.mask, slot.cands[u].mask)
            assert c.decided == bool(slot.deciding()[u])
            kept += not c.decided
            choice[u] = max(c.choice, 0)
        row, summary = slot.step(choice)
        for u, robot in enumerate(robots):
            c = robot.node.sent[-1].scored
            overruled = stay_cost > 0 and c.choice == 12 and slot.claimed[u] is not None
            stays += stay_cost > 0 and c.choice == 12 and not overruled
            want = c.features[0 if overruled else c.choice] if c.choice >= 0 else np.zeros(N_FEATURES, np.float32)
            assert np.array_equal(row["action"][u], want) and (overruled or c.goal == slot.claimed[u])
        if summary is not None:
            break
    assert kept > 0 if decide == "goal" else kept == 0
    assert stays > 0 if stay_cost else stays == 0


@pytest.mark.parametrize("scorer_arena", [False, True])
def test_training_robot_names_an_algorithm_mismatch(scorer_arena: bool) -> None:
    """A remote arena started without the trainer's --algo: the robot says so instead of rejecting every plan."""
    from agents.scorer import ScorerNet
    from fleet.train_robot import AlgoMismatch

    robot = TrainingRobot(RecordingNode(), "t", "t-a0", 0, seed=3)
    direction = m.weights_message(1, 0, "maddpg", 8, [np.zeros((2, 8), np.float32)], [np.zeros(2, np.float32)])
    scorer = m.scorer_weights_message(1, 0, ScorerNet().to_numpy().p, None, 12)
    robot.next_weights = direction if scorer_arena else scorer
    ask = m.ScorerAsk(k_max=12, sensor_range=6, temperature=0.5, on_goal=False, mates=[], claimed=[]) \
        if scorer_arena else None
    known = np.zeros((20, 20), np.uint8)
    with pytest.raises(AlgoMismatch, match="start the arena with the trainer's --algo"):
        robot.decide(m.Decide(0, 0, 0, 0, known.shape, (5, 5), m.Cells(np.zeros(0, np.int64), np.zeros(0, np.uint8)),
                              8, 5, 10, 0.0, scorer=ask))


def test_settle_stays_takes_robots_in_id_order() -> None:
    from agents.scorer_act import settle_stays

    assert settle_stays([True, True], [False, False], [True, True]) == [True, False]  # 1 would leave nobody
    assert settle_stays([True, True], [False, False], [False, False]) == [False, True]  # 0 goes, then 1 may stay
    assert settle_stays([False, True, True], [True, False, False], [False, False, False]) == [False, True, True]
    assert settle_stays([True, False], [False, False], [False, False]) == [False, False]


def test_an_arena_settles_stays_as_in_process_training() -> None:
    """Both robots choose to stay: robot 0 may (robot 1 held a goal), robot 1 may not and drives to its nearest."""
    from agents.scorer import ScorerConfig, Slot
    from fleet.arena import Arena, ArenaSettings

    arena = Arena(ArenaSettings(maps=["office"], algo="scorer", stay_cost=40.0, run="t", arena=0), RecordingNode())
    slot = Slot(arena.env, 12, cfg=ScorerConfig(stay_cost=40.0), seed=0)  # the arena's environment, reset
    slot.step(np.zeros(2, int))  # both now hold a goal
    arena.claimed = list(slot.claimed)
    chosen = []
    for u in range(2):
        c = arena.candidates(u)
        assert np.array_equal(c.features, slot.cands[u].features) and c.mask[12]
        chosen.append(m.ScorerChoice(choice=12, decided=True, goal=None, features=c.features, mask=c.mask))
    paths: list = [None, None]
    acted = arena.settle_stays(chosen, paths)
    row, _ = slot.step(np.array([12, 12]))
    assert acted == [12, 0] and paths[0] is None and arena.claimed[0] is None
    assert arena.claimed == slot.claimed and slot.paths[0] is None and tuple(paths[1][-1]) == slot.claimed[1]
    assert np.array_equal(row["action"][0], chosen[0].features[12])
    assert np.array_equal(row["action"][1], chosen[1].features[0])
