"""Egocentric observations: robot-centred crops at several scales, the same meaning on any map."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.actor_numpy import NumpyActor
from agents.env import EnvConfig, ExplorationEnv
from agents.maddpg import Config, Trainer, actor_meta, export_actors
from agents.navigation import survey
from agents.observation import ObsSpec, egocentric_vector, observation_vector, select_frontier
from agents.policies import make_policy
from agents.policies.base import Observation
from fleet import messages as m
from world.grid import UNKNOWN

from .conftest import open_room


def reference(known: np.ndarray, pose: tuple[int, int], size: int, scales: tuple[int, ...]) -> np.ndarray:
    """The egocentric encoding, one cell at a time: what the padded-window kernel must reproduce."""
    h, w = known.shape
    out = np.zeros((len(scales), 3, size, size), np.float32)
    for i, s in enumerate(scales):
        r0, c0 = pose[0] - size * s // 2, pose[1] - size * s // 2
        for br in range(size):
            for bc in range(size):
                for r in range(r0 + br * s, r0 + (br + 1) * s):
                    for c in range(c0 + bc * s, c0 + (bc + 1) * s):
                        if 0 <= r < h and 0 <= c < w:
                            out[i, known[r, c], br, bc] += 1
        out[i] /= np.float32(s * s)
    return out.ravel()


def random_map(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    return rng.integers(0, 3, (h, w)).astype(np.uint8)


def test_encode_matches_the_cell_by_cell_reference_near_borders_too() -> None:
    rng = np.random.default_rng(0)
    for trial in range(40):
        h, w = (int(v) for v in rng.integers(1, 60, 2))
        size, scales = int(rng.integers(1, 7)), tuple(int(s) for s in rng.choice([1, 2, 3, 4, 8], rng.integers(1, 4)))
        known = random_map(rng, h, w)
        corners = [(0, 0), (h - 1, w - 1), (0, w - 1), (h - 1, 0)]
        pose = corners[trial % 4] if trial < 8 else (int(rng.integers(h)), int(rng.integers(w)))
        got = egocentric_vector(known, pose, size, scales)
        np.testing.assert_array_equal(got, reference(known, pose, size, scales))


def test_same_surroundings_give_the_same_observation_anywhere_on_any_map() -> None:
    rng = np.random.default_rng(1)
    size, scales = 8, (1, 2, 8)
    half = size * max(scales) // 2  # 32: the largest crop's reach
    patch = random_map(rng, 2 * half, 2 * half)
    obs, pooled = [], []
    for shape, centre in (((300, 300), (60, 60)), ((300, 300), (200, 230)), ((70, 90), (35, 40))):
        known = random_map(rng, *shape)
        known[centre[0] - half:centre[0] + half, centre[1] - half:centre[1] + half] = patch
        obs.append(egocentric_vector(known, centre, size, scales))
        pooled.append(observation_vector(known, centre, size))
    np.testing.assert_array_equal(obs[0], obs[1])
    np.testing.assert_array_equal(obs[0], obs[2])
    assert not np.array_equal(pooled[0], pooled[1])  # the paper's observation: absolute, so it differs


def test_outside_the_map_is_none_of_the_three_states() -> None:
    known = np.zeros((10, 10), np.uint8)
    v = egocentric_vector(known, (0, 0), 4, (4,)).reshape(3, 4, 4)
    assert v[0, 2:, 2:].min() == 1.0 and v[:, :2, :].sum() == 0.0 and v[:, :, :2].sum() == 0.0


def ego_env(**kw) -> ExplorationEnv:
    cfg = EnvConfig(**{"obs": "egocentric", "obs_size": 8, "obs_scales": (1, 4), "sensor_range": 6,
                       "max_steps": 30, "starts": ((3, 3), (26, 36)), **kw})
    return ExplorationEnv([open_room()], cfg, seed=0)


def test_env_obs_dim_space_and_encoding() -> None:
    env = ego_env()
    assert env.obs_dim == 3 * 2 * 8**2 and env.observation_space("robot_0").shape == (env.obs_dim,)
    obs, _ = env.reset(seed=1)
    for u, a in enumerate(env.possible_agents):
        assert obs[a].shape == (env.obs_dim,) and obs[a].dtype == np.float32 and 0 <= obs[a].min() <= obs[a].max() <= 1
        np.testing.assert_array_equal(obs[a], egocentric_vector(env.world.local_map(u), env.world.poses[u], 8, (1, 4)))
    assert env.state().shape == (env.state_dim,)  # the critic's state: as for pooled
    assert ExplorationEnv([open_room()], EnvConfig(obs_size=8)).obs_dim == 4 * 8**2 + 2  # pooled: unchanged
    with pytest.raises(ValueError, match="observation kind"):
        ExplorationEnv([open_room()], EnvConfig(obs="polar"))
    with pytest.raises(ValueError, match="scales"):
        ExplorationEnv([open_room()], EnvConfig(obs="egocentric", obs_scales=()))


@pytest.mark.slow
def test_learned_policy_with_an_egocentric_actor_decides_as_the_env_encodes(tmp_path: Path) -> None:
    env = ego_env()
    t = Trainer(Config(hidden=(16,)), 2, env.obs_dim, env.state_dim)
    export_actors(t, tmp_path, actor_meta(env))
    assert NumpyActor.load(tmp_path / "actor_1.npz").meta["obs_scales"] == [1, 4]
    env.reset(seed=0)
    for _ in range(3):
        env.step({a: np.array([0.5]) for a in env.agents})
    pol = make_policy("learned", weights=tmp_path, robot=1)
    assert pol.obs == env.obs_spec
    obs = Observation(1, env.world.poses[1], env.world.local_map(1))
    with torch.no_grad():
        a = float(t.act(np.stack([env.observe(0), env.observe(1)]), explore=False)[1])
    s = survey(obs.known, obs.pose, 5)
    assert pol.decide(obs).goal == divmod(int(s.cluster_goal[select_frontier(s, obs.pose, a)]), obs.known.shape[1])
    actor = NumpyActor.load(tmp_path / "actor_0.npz")
    NumpyActor(actor.weights, actor.biases, {**actor.meta, "obs_scales": [1]}).save(tmp_path / "bad" / "actor_0.npz")
    with pytest.raises(ValueError, match="actor takes 384 inputs, the egocentric 8x8 at scales \\[1\\] observation"):
        make_policy("learned", weights=tmp_path / "bad")


class FakeNode:
    """Just enough of a Zenoh node for a TrainingRobot: it keeps what the robot puts."""

    def __init__(self) -> None:
        self.sent: list[object] = []

    def subscribe(self, *args) -> None:
        pass

    watch_liveliness = token = subscribe

    def put(self, key: str, message: object) -> None:
        self.sent.append(message)


def test_training_robot_encodes_as_the_env() -> None:
    from fleet.train_robot import TrainingRobot

    env = ego_env()
    env.reset(seed=2)
    spec, u = env.obs_spec, 1
    rng = np.random.default_rng(3)
    w = m.decode(m.encode(m.weights_message(5, u, "maddpg", spec.size, [rng.normal(size=(16, env.obs_dim)),
                                            rng.normal(size=(1, 16))], [np.zeros(16), np.zeros(1)],
                                            spec.kind, spec.scales)), m.Weights)
    local = env.world.local_map(u)
    cells = np.flatnonzero(local.ravel() != UNKNOWN)
    d = m.decode(m.encode(m.Decide(0, 0, 1, u, local.shape, env.world.poses[u], m.Cells(cells, local.ravel()[cells]),
                                   spec.size, 5, 10, 0.0, obs=spec.kind, obs_scales=spec.scales)), m.Decide,
                 shape=local.shape)
    robot = TrainingRobot(FakeNode(), "r", "r-a0", u)
    robot.next_weights = w
    robot.decide(d)
    np.testing.assert_array_equal(robot.local, local)
    plan = robot.node.sent[-1]
    assert plan.action == pytest.approx(float(NumpyActor(w.weights, w.biases)(env.observe(u))[0]), abs=1e-6)
    robot.next_weights = m.weights_message(6, u, "maddpg", spec.size, w.weights, w.biases, "egocentric", (4, 1))
    with pytest.raises(ValueError, match="the arena asks for the egocentric 8x8 at scales \\[1, 4\\]"):
        robot.decide(d)


def test_messages_carry_the_observation_kind_backward_compatibly() -> None:
    import msgpack

    w = m.weights_message(1, 0, "maddpg", 2, [np.ones((3, 18))], [np.zeros(3)])
    body = msgpack.unpackb(m.encode(w))
    del body["obs"], body["obs_scales"]  # a trainer from before egocentric observations
    old = m.decode(msgpack.packb(body), m.Weights)
    assert (old.obs, old.obs_scales) == ("pooled", ())
    for bad in ({"obs": "polar"}, {"obs": "egocentric", "obs_scales": []}, {"obs_scales": [1.5]},
                {"obs": "egocentric", "obs_scales": [0]}):
        with pytest.raises(m.MessageError):
            m.decode(msgpack.packb({**body, **bad}), m.Weights)


def test_arenas_get_the_observation_kind() -> None:
    from fleet.arena import add_arena_arguments
    from fleet.cli import add_training_arguments, training_arguments

    train = argparse.ArgumentParser()
    add_training_arguments(train)
    t = train.parse_args(["--obs", "egocentric", "--obs-scales", "2", "8", "--obs-size", "12"])
    arena = argparse.ArgumentParser()
    add_arena_arguments(arena)
    a = arena.parse_args([*training_arguments(t), "--connect", "tcp/127.0.0.1:1"])
    assert (a.obs, a.obs_scales, a.obs_size) == ("egocentric", [2, 8], 12)


@pytest.mark.slow
def test_fleet_train_egocentric(tmp_path: Path) -> None:
    out = tmp_path / "ego"
    p = subprocess.run([sys.executable, "-m", "fleet.cli", "train", "--map", "office", "--obs", "egocentric",
                        "--obs-size", "8", "--obs-scales", "1", "4", "--episodes", "2", "--max-steps", "4",
                        "--eval-episodes", "1", "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    actor = NumpyActor.load(out / "actor_0.npz")
    assert actor.obs_dim == 3 * 2 * 8**2 and ObsSpec.from_meta(actor.meta) == ObsSpec("egocentric", 8, (1, 4))
    assert json.loads((out / "train_config.json").read_text())["env"]["obs"] == "egocentric"
    assert make_policy("learned", weights=out).obs.kind == "egocentric"
    bad = subprocess.run([sys.executable, "-m", "fleet.cli", "train", "--obs", "egocentric", "--obs-scales", "999"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "scales" in bad.stderr and "Traceback" not in bad.stderr
