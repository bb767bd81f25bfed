"""Fast training: pooled observations, vectorised environments, the batched update, the update schedule."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.env import ExplorationEnv, parallel_env, plan_path
from agents.maddpg import Config, Trainer, train
from agents.navigation import cell_of, path_to, survey
from agents.observation import encode_map, select_frontier
from agents.vector_env import VectorEnv
from world.grid import FREE, OCCUPIED, UNKNOWN

from .conftest import open_room, small_env


def reference_encode_map(known: np.ndarray, positions: list, size: int) -> np.ndarray:
    """The first numpy version of :func:`encode_map` (float32 block means), kept as the definition."""
    h, w = known.shape
    bh, bw = math.ceil(h / size), math.ceil(w / size)

    def pool(mask: np.ndarray) -> np.ndarray:
        padded = np.zeros((bh * size, bw * size), dtype=np.float32)
        padded[:h, :w] = mask
        return padded.reshape(size, bh, size, bw).mean(axis=(1, 3))

    pos = np.zeros(known.shape, dtype=bool)
    for r, c in positions:
        pos[r, c] = True
    chans = [pool(known == FREE), pool(known == OCCUPIED), pool(known == UNKNOWN),
             np.minimum(pool(pos) * (bh * bw), 1.0)]
    return np.stack(chans).astype(np.float32)


def test_encoded_maps_equal_the_reference_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        h, w = (int(x) for x in rng.integers(1, 120, 2))
        size = int(rng.integers(1, 30))
        known = rng.integers(0, 3, (h, w)).astype(np.uint8)
        pos = [(int(rng.integers(h)), int(rng.integers(w))) for _ in range(int(rng.integers(0, 4)))]
        got, want = encode_map(known, pos, size), reference_encode_map(known, pos, size)
        assert got.dtype == want.dtype and np.array_equal(got, want), (h, w, size)


def test_vector_env_steps_exactly_as_single_envs() -> None:
    """Slot e of a vector of environments gives the transitions of environment e stepped alone, resets included."""
    make = [lambda s=s: ExplorationEnv([open_room()], small_env(max_steps=6).config, seed=s) for s in (3, 4, 5)]
    venv = VectorEnv([m() for m in make])
    singles = [m() for m in make]
    obs, state = venv.reset()
    for e, env in enumerate(singles):
        o, _ = env.reset()
        assert np.array_equal(obs[e], np.stack([o[a] for a in env.possible_agents]))
        assert np.array_equal(state[e], env.state())
    rng = np.random.default_rng(1)
    ended = 0
    for _ in range(20):
        actions = rng.uniform(-np.pi, np.pi, (3, 2)).astype(np.float32)
        st = venv.step(actions)
        ended += len(st.finished)
        for e, env in enumerate(singles):
            nxt, rew, term, trunc, _ = env.step({a: actions[e, u: u + 1] for u, a in enumerate(env.possible_agents)})
            assert np.array_equal(st.next_obs[e], np.stack([nxt[a] for a in env.possible_agents]))
            assert np.array_equal(st.next_state[e], env.state())
            assert np.array_equal(st.rewards[e], np.array([rew[a] for a in env.possible_agents], np.float32))
            assert st.terminated[e] == any(term.values())
            if any(term.values()) or any(trunc.values()):
                assert any(f["env"] == e for f in st.finished)
                o, _ = env.reset()
                assert np.array_equal(st.obs[e], np.stack([o[a] for a in env.possible_agents]))
    assert ended >= 3  # episodes of 6 decisions: every slot was reset at least once


def test_batched_actions_equal_each_robots_actor_alone() -> None:
    env = small_env()
    t = Trainer(Config(hidden=(16, 8)), 2, env.obs_dim, env.state_dim)
    obs = np.random.default_rng(0).random((5, 2, env.obs_dim)).astype(np.float32)
    batched = t.act(obs, explore=False)
    assert batched.shape == (5, 2)
    for u in range(2):
        alone = t.actor_numpy(u)(obs[:, u])[:, 0]
        assert np.abs(batched[:, u] - alone).max() < 1e-5


def test_critics_are_the_mlp_of_state_and_action_angles() -> None:
    """Robot u's critic is an MLP of (x, cos a, sin a) made of slice u of every layer."""
    env = small_env()
    t = Trainer(Config(hidden=(16, 8)), 2, env.obs_dim, env.state_dim)
    c = t.nets.critic
    x, a = torch.randn(2, 7, env.state_dim), torch.randn(2, 7, 2)
    with torch.no_grad():
        got = c(x, a)
        for u in range(2):
            w0 = torch.cat([c.first_x.weight[u], c.first_a.weight[u]])
            h = torch.relu(torch.cat([x[u], torch.cos(a[u]), torch.sin(a[u])], -1) @ w0 + c.first_x.bias[u])
            h = torch.relu(h @ c.layers[0].weight[u] + c.layers[0].bias[u])
            want = (h @ c.layers[1].weight[u] + c.layers[1].bias[u]).squeeze(-1)
            torch.testing.assert_close(got[u], want)


@pytest.mark.parametrize("algo", ["maddpg", "ddpg"])
def test_one_update_for_all_robots_keeps_them_independent(algo: str) -> None:
    """Robot 1's rewards never reach robot 0's networks in an update: the summed loss gives each robot its own
    gradient. (From the second update on, a MADDPG critic's target sees the other robots' updated target actors.)"""
    env = small_env()
    results = []
    for scale in (1.0, 50.0):
        t = Trainer(Config(algo=algo, hidden=(16, 8), batch_size=8, lr_actor=1e-2, lr_critic=1e-2), 2,
                    env.obs_dim, env.state_dim)
        rng = np.random.default_rng(0)
        for _ in range(16):
            t.buffer.add(rng.random((2, env.obs_dim)), rng.random(env.state_dim), rng.uniform(-3, 3, 2),
                         rng.random(2) * [1.0, scale], rng.random((2, env.obs_dim)), rng.random(env.state_dim), 0.0)
        for _ in range(1 if algo == "maddpg" else 3):
            t.update()
        results.append([p.detach().clone() for m in (t.nets.actor, t.nets.critic) for p in m.parameters()])
    for a, b in zip(*results, strict=True):
        assert torch.equal(a[0], b[0])  # robot 0: identical
    assert any(not torch.equal(a[1], b[1]) for a, b in zip(*results, strict=True))  # robot 1: changed


def test_updates_follow_the_update_to_data_ratio(tmp_path: Path) -> None:
    env = small_env()
    cfg = Config(episodes=6, eval_every=100, eval_episodes=1, batch_size=16, hidden=(8,), envs=3, utd=0.25)
    t = train(cfg, env, env, tmp_path)
    after_batch = t.env_steps - cfg.batch_size
    assert after_batch > 40
    # Updates lag one step of the 3 environments: at most 3 * 0.25 + 1 updates short, never ahead.
    assert after_batch * cfg.utd - 2 <= t.updates <= after_batch * cfg.utd + 1


def test_learner_thread_changes_nothing_but_speed(tmp_path: Path) -> None:
    env_cfg = small_env().config
    runs = []
    for overlap in (True, False):
        env = ExplorationEnv([open_room()], env_cfg, seed=0)
        cfg = Config(episodes=4, eval_every=100, eval_episodes=1, batch_size=16, hidden=(8,), envs=2, utd=0.5,
                     overlap=overlap)
        t = train(cfg, env, env, tmp_path / str(overlap))
        rows = list(csv.DictReader((tmp_path / str(overlap) / "train.csv").open()))
        runs.append(([p.detach().clone() for p in t.nets.actor.parameters()],
                     [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]))
    assert all(torch.equal(a, b) for a, b in zip(runs[0][0], runs[1][0], strict=True))
    assert runs[0][1] == runs[1][1]


def test_same_seed_same_training(tmp_path: Path) -> None:
    rows = []
    for k in range(2):
        env = ExplorationEnv([open_room()], small_env().config, seed=0)
        train(Config(episodes=3, eval_every=100, eval_episodes=1, batch_size=16, hidden=(8,), envs=2), env, env,
              tmp_path / str(k))
        rows.append([{k: v for k, v in r.items() if k != "wall_s"}
                     for r in csv.DictReader((tmp_path / str(k) / "train.csv").open())])
    assert rows[0] == rows[1]


def test_paper_schedule_is_one_env_one_update_per_transition() -> None:
    c = Config.paper()
    assert (c.envs, c.utd, c.batch_size, c.buffer_size) == (1, 1.0, 50, 3000)
    assert Config.paper(seed=3).seed == 3


def test_parallel_env_takes_map_names_and_paths(room_yaml: Path) -> None:
    env = parallel_env(map="office", n_robots=3, seed=1)
    obs, _ = env.reset()
    assert len(obs) == 3 and env.maps[0].name == "office"
    two = parallel_env(map=[room_yaml, "office"], n_robots=2, max_steps=5)
    assert [m.name for m in two.maps] == ["room", "office"] and two.config.max_steps == 5
    with pytest.raises(ValueError, match="no_such_map"):
        parallel_env(map="no_such_map")


@pytest.mark.slow
def test_train_json_summary_matches_train_csv(tmp_path: Path) -> None:
    p = subprocess.run([sys.executable, "-m", "fleet.cli", "train", "--map", "office", "--episodes", "3",
                        "--envs", "2", "--max-steps", "4", "--eval-every", "100", "--eval-episodes", "1",
                        "--out", str(tmp_path), "--quiet", "--json"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    last = list(csv.DictReader((tmp_path / "train.csv").open()))[-1]
    assert (summary["episodes"], summary["transitions"], summary["updates"]) == (
        int(last["episode"]), int(last["transitions"]), int(last["updates"]))
    assert summary["wall_s"] > float(last["wall_s"]) > 0
    assert summary["transitions_per_s"] == pytest.approx(summary["transitions"] / summary["wall_s"])
    assert (summary["envs"], summary["utd"], summary["device"]) == (2, 0.25, "cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without a GPU")
@pytest.mark.slow
def test_cuda_without_a_gpu_is_a_clear_error(tmp_path: Path) -> None:
    p = subprocess.run([sys.executable, "-m", "fleet.cli", "train", "--map", "office", "--episodes", "1",
                        "--device", "cuda", "--out", str(tmp_path), "--quiet"], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 2 and "no CUDA device" in p.stderr


def test_plan_path_equals_the_full_survey_rule() -> None:
    """The bounded search picks the goal and path the rule picks on a full survey of the map."""
    env = parallel_env(map="office", n_robots=2, seed=0)
    rng = np.random.default_rng(0)
    checked = 0
    for episode in range(3):
        env.reset(seed=episode)
        for _ in range(12):
            actions = rng.uniform(-np.pi, np.pi, 2)
            for u in range(2):
                known, pose = env.world.local_map(u), env.world.poses[u]
                for dw, iw in ((10.0, 0.0), (10.0, 0.02), (0.0, 0.0), (40.0, 0.1)):
                    s = survey(known, pose, 5)
                    k = select_frontier(s, pose, float(actions[u]), dw, iw)
                    want = None if k is None else path_to(s, cell_of(int(s.cluster_goal[k]), known.shape))
                    got = plan_path(known, pose, float(actions[u]), 5, dw, iw)
                    assert (got is None) == (want is None) and (got is None or np.array_equal(got, want))
                    checked += 1
            env.step({a: actions[u: u + 1] for u, a in enumerate(env.possible_agents)})
    assert checked == 3 * 12 * 2 * 4
