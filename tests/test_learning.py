"""The learning side: environment API, reward, angle rule, MADDPG/DDPG updates, export, checkpoints."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.actor_numpy import ActorFileError, NumpyActor
from agents.env import EnvConfig, ExplorationEnv
from agents.explore import Explorer
from agents.frontiers import unknown_within
from agents.maddpg import (
    CheckpointError,
    Config,
    ReplayBuffer,
    Trainer,
    actor_meta,
    deployed_run,
    evaluate_and_save,
    export_actors,
    flushed_denormals,
    soft_update,
    train,
)
from agents.navigation import survey
from agents.networks import Actors
from agents.observation import angle_gap, bearing, select_frontier
from agents.policies import make_policy
from agents.policies.base import Observation
from world.grid import FREE, OCCUPIED, UNKNOWN
from world.maps import load_map
from world.sim import World, WorldConfig

from .conftest import small_env


def test_pettingzoo_parallel_api() -> None:
    from pettingzoo.test import parallel_api_test

    parallel_api_test(small_env(starts=None), num_cycles=40)


def test_observation_state_action_shapes_and_ranges() -> None:
    env = small_env()
    obs, infos = env.reset(seed=1)
    assert set(obs) == {"robot_0", "robot_1"} and set(infos) == set(obs)
    for a, o in obs.items():
        assert o.shape == (4 * 8 * 8 + 2,) and o.dtype == np.float32
        assert env.observation_space(a).contains(o)
        assert env.action_space(a).shape == (1,)
        assert env.action_space(a).low[0] == pytest.approx(-math.pi)
    grid = obs["robot_0"][:-2].reshape(4, 8, 8)
    assert grid[3].sum() == 1.0  # exactly its own position, nobody else's
    np.testing.assert_allclose(obs["robot_0"][-2:], [3 / 29, 3 / 39], rtol=1e-6)
    s = env.state()
    assert s.shape == (env.state_dim,) and env.state_dim == 4 * 64 + 4
    assert s[3 * 64: 4 * 64].sum() == 2.0  # both robots in the state
    _, rew, term, trunc, info = env.step({a: np.array([0.0], np.float32) for a in env.agents})
    assert all(np.isfinite(r) for r in rew.values())
    assert all(isinstance(t, bool) for t in (*term.values(), *trunc.values()))
    assert all(i["distance"] >= 1.0 for i in info.values())


def test_reward_matches_eq3_on_a_hand_checked_step() -> None:
    env = small_env(penalty=2.0, max_moves=3)
    env.reset(seed=0)
    w = env.world
    known0, own0, dist0 = w.metrics.known, w.metrics.cells_observed.copy(), w.metrics.distance.copy()
    gains, overlaps = np.zeros(2), np.zeros(2)
    orig_move_all = w.move_all

    def move_all(targets):  # record g and o of every move as the environment makes it
        out = orig_move_all(targets)
        for u, sensed in enumerate(out):
            if sensed is not None:
                gains[u] += sensed.anyone
                overlaps[u] += sensed.own - sensed.anyone
        return out

    w.move_all = move_all
    w.walk = w._walk_steps  # the step-by-step walk, through the hook (the kernel walks in one call)
    _, rew, *_ = env.step({"robot_0": np.array([0.0], np.float32), "robot_1": np.array([math.pi], np.float32)})
    d = np.maximum(w.metrics.distance - dist0, 1.0)
    expected = gains / d - 2.0 * overlaps / d
    assert rew["robot_0"] == pytest.approx(expected[0]) and rew["robot_1"] == pytest.approx(expected[1])
    assert gains.sum() == w.metrics.known - known0 > 0
    assert (w.metrics.cells_observed - own0 == gains + overlaps).all()  # the hook saw every observation


def test_angle_rule_picks_the_cluster_in_that_direction() -> None:
    known = np.full((21, 21), UNKNOWN, dtype=np.uint8)
    known[10, :] = FREE  # a corridor: frontiers at both ends and along it
    known[9, :] = OCCUPIED
    known[11, :] = OCCUPIED
    known[10, 0] = known[10, 20] = UNKNOWN
    s = survey(known, (10, 10), 1)
    assert len(s) == 2
    east = select_frontier(s, (10, 10), 0.0)
    west = select_frontier(s, (10, 10), math.pi)
    assert east != west
    cells = [divmod(int(s.cluster_goal[k]), 21) for k in (east, west)]
    assert cells[0][1] > 10 > cells[1][1]
    assert select_frontier(s, (10, 10), -math.pi) == west  # -pi and pi are the same direction
    assert bearing((10, 10), np.array([[0, 10]]))[0] == pytest.approx(math.pi / 2)  # north
    assert angle_gap(np.array([3.1]), -3.1)[0] == pytest.approx(2 * math.pi - 6.2)


def test_angle_rule_trades_bearing_against_path_cost() -> None:
    known = np.full((21, 60), UNKNOWN, dtype=np.uint8)
    known[10, :] = FREE  # a corridor: one frontier at each end
    known[9, :] = OCCUPIED
    known[11, :] = OCCUPIED
    known[10, 0] = known[10, 59] = UNKNOWN
    pose = (10, 6)  # 5 cells from the west end, 52 from the east end
    s = survey(known, pose, 1)
    assert len(s) == 2
    west, east = sorted(range(2), key=lambda k: int(s.cluster_goal[k]) % 60)
    assert select_frontier(s, pose, 0.0, direction_weight=0.0) == west  # weight 0: the nearest, whatever the action
    assert select_frontier(s, pose, 0.0, direction_weight=1000.0) == east  # a large weight: the bearing decides
    # The default, 10 cells per radian: heading east is worth pi * 10 = 31 cells, not the 47-cell detour.
    assert select_frontier(s, pose, 0.0) == west
    assert select_frontier(s, (10, 40), math.pi) == west  # 39 vs 18 cells: the direction wins


def test_rule_information_term_prefers_the_frontier_that_reveals_more() -> None:
    known = np.full((21, 60), UNKNOWN, dtype=np.uint8)
    known[:, :30] = OCCUPIED  # the west is walled in: little left to see beyond the west end
    known[10, :] = FREE
    known[9, :] = OCCUPIED
    known[11, :] = OCCUPIED
    known[10, 0] = known[10, 59] = UNKNOWN
    pose = (10, 20)  # 19 cells from the west end, 38 from the east end
    s = survey(known, pose, 1)
    west, east = sorted(range(2), key=lambda k: int(s.cluster_goal[k]) % 60)
    assert select_frontier(s, pose, math.pi / 2, direction_weight=0.0) == west
    assert select_frontier(s, pose, math.pi / 2, direction_weight=0.0, info_weight=0.1) == east
    goals = np.array([divmod(int(g), 60) for g in s.cluster_goal])
    info = unknown_within(known, goals, 35)
    assert 0.1 * (info[east] - info[west]) > float(s.cluster_cost[east] - s.cluster_cost[west])  # worth the detour


def test_numpy_actor_matches_torch(tmp_path: Path) -> None:
    torch.manual_seed(0)
    actors = Actors(3, 50, (32, 16))
    x = torch.randn(200, 50)
    with torch.no_grad():
        ref = actors(x.expand(3, 200, 50)).numpy()[1]
    np_actor = actors.to_numpy(1, {"obs_size": 3})
    assert np.abs(np_actor(x.numpy())[:, 0] - ref).max() <= 1e-5
    loaded = NumpyActor.load(np_actor.save(tmp_path / "a.npz"))
    assert np.abs(loaded(x.numpy())[:, 0] - ref).max() <= 1e-5
    assert loaded.meta["obs_size"] == 3


def test_corrupt_actor_files_give_clear_errors(tmp_path: Path) -> None:
    good = Actors(1, 10, (8,)).to_numpy(0).save(tmp_path / "a.npz")
    raw = good.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ActorFileError, match="trunc.npz"):
        NumpyActor.load(tmp_path / "trunc.npz")
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["w0"] = arrays["w0"] + 1.0
    np.savez(tmp_path / "tampered.npz", **arrays)
    with pytest.raises(ActorFileError, match="checksum"):
        NumpyActor.load(tmp_path / "tampered.npz")
    np.savez(tmp_path / "pickle.npz", meta=np.array([{"evil": 1}], dtype=object))
    with pytest.raises(ActorFileError):
        NumpyActor.load(tmp_path / "pickle.npz")
    with pytest.raises(ActorFileError, match="not found"):
        NumpyActor.load(tmp_path / "missing.npz")


def test_soft_update_is_algorithm_1() -> None:
    a, b = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    ta, tb = a.weight.detach().clone(), b.weight.detach().clone()
    sa, sb = a.bias.detach().clone(), b.bias.detach().clone()
    soft_update(b, a, 0.6)
    torch.testing.assert_close(b.weight, 0.6 * ta + 0.4 * tb)
    torch.testing.assert_close(b.bias, 0.6 * sa + 0.4 * sb)


def test_paper_hyperparameters_are_the_defaults() -> None:
    c = Config()
    assert (c.lr_actor, c.lr_critic, c.noise_rate, c.tau, c.buffer_size, c.batch_size, c.episodes, c.eval_every) == (
        5e-5, 5e-5, 0.1, 0.6, 3000, 50, 1000, 10)


@pytest.mark.parametrize("algo", ["maddpg", "ddpg"])
@pytest.mark.slow
def test_short_training_run_learns(tmp_path: Path, algo: str) -> None:
    env = small_env()
    cfg = Config(algo=algo, episodes=1, batch_size=16, lr_actor=1e-3, lr_critic=1e-3, hidden=(32, 16))
    trainer = Trainer(cfg, 2, env.obs_dim, env.state_dim)
    before = [p.detach().clone() for p in trainer.nets.actor.parameters()]
    for _ in range(4):
        r = trainer.run_episode(env, learn=True)
    assert trainer.updates > 0 and r["critic_loss"] is not None
    assert trainer.buffer.count == trainer.env_steps > cfg.batch_size
    losses = [trainer.update()["critic_loss"] for _ in range(300)]
    assert np.mean(losses[-30:]) < np.mean(losses[:30])
    after = list(trainer.nets.actor.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))


def test_ddpg_critics_see_no_other_robot() -> None:
    env = small_env()
    ddpg = Trainer(Config(algo="ddpg", hidden=(16,)), 2, env.obs_dim, env.state_dim)
    maddpg = Trainer(Config(algo="maddpg", hidden=(16,)), 2, env.obs_dim, env.state_dim)
    # DDPG critic input: own observation + own action (cos, sin); MADDPG: global state + every action.
    assert (ddpg.nets.critic.in_dim, ddpg.nets.critic.act_dim) == (env.obs_dim, 1)
    assert (maddpg.nets.critic.in_dim, maddpg.nets.critic.act_dim) == (env.state_dim, 2)
    b = {k: torch.zeros(4, *v.shape[1:]) for k, v in ddpg.buffer.data.items()}
    b["obs"][:, 1] = 1.0  # robot 1's data changes ...
    x0, a0 = ddpg.critic_input(b, False)[0], ddpg.critic_actions(b["actions"])[0]
    b["obs"][:, 1] = 7.0
    b["actions"][:, 1] = 2.0
    assert torch.equal(x0, ddpg.critic_input(b, False)[0])  # ... robot 0's critic never sees it
    assert torch.equal(a0, ddpg.critic_actions(b["actions"])[0])
    assert not torch.equal(ddpg.critic_input(b, False)[1], x0)


@pytest.mark.slow
def test_checkpoint_round_trip_and_resume(tmp_path: Path) -> None:
    env, ev = small_env(), small_env()
    cfg = Config(episodes=2, eval_every=1, batch_size=8, hidden=(16, 8))
    t1 = train(cfg, env, ev, tmp_path / "run")
    ckpt = tmp_path / "run" / "checkpoint.pt"
    assert ckpt.exists() and (tmp_path / "run" / "actor_0.npz").exists()
    t2 = Trainer(cfg, 2, env.obs_dim, env.state_dim)
    t2.restore(ckpt)
    assert (t2.episode, t2.updates) == (t1.episode, t1.updates)
    for a, b in zip(t1.nets.critic.parameters(), t2.nets.critic.parameters(), strict=True):
        assert torch.equal(a, b)
    assert t2.rng.bit_generator.state == t1.rng.bit_generator.state
    assert (t2.best, t2.best_episode) == (t1.best, t1.best_episode) and t1.best_episode >= 1
    resumed = train(Config(episodes=3, eval_every=1, batch_size=8, hidden=(16, 8)), env, ev, tmp_path / "run",
                    resume=ckpt)
    assert resumed.episode == 3
    rows = (tmp_path / "run" / "train.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"]


def test_jittered_starts_move_fixed_starts_a_little_and_by_seed() -> None:
    env = small_env(start_jitter=2)
    truth = env.maps[0]
    seen = set()
    for seed in range(6):
        env.reset(seed=seed)
        starts = env.world.poses
        assert all(truth.cells[s] == FREE and max(abs(s[0] - b[0]), abs(s[1] - b[1])) <= 2
                   for s, b in zip(starts, env.config.starts, strict=True))
        env.reset(seed=seed)
        assert env.world.poses == starts  # the same seed: the same starts
        seen.add(tuple(starts))
    assert len(seen) > 1


def test_evaluation_runs_actors_as_fleet_eval_does(tmp_path: Path) -> None:
    """The figures that pick the best actors come from the same run as `fleet eval` makes of the exported files."""
    env = small_env(start_jitter=2)
    t = Trainer(Config(hidden=(16,), eval_episodes=2), 2, env.obs_dim, env.state_dim)
    export_actors(t, tmp_path, actor_meta(env))
    actors = [t.actor_numpy(u, actor_meta(env)) for u in range(2)]
    got = deployed_run(env, actors, seed=10_000)
    env.reset(seed=10_000)
    truth, starts = env.maps[0], list(env.world.poses)
    world = World(truth, starts, WorldConfig(env.config.sensor_range, 1))
    policies = [make_policy("learned", weights=tmp_path, robot=u) for u in range(2)]
    want = Explorer(world, policies).run().metrics
    assert (got["d98"], got["overlap"], got["coverage"]) == (want["d98"], want["overlap"], want["coverage"])
    figures = t.evaluate(env)
    assert figures["eval_d98"] == pytest.approx(np.mean([deployed_run(env, actors, 10_000 + i)["d98"]
                                                         for i in range(2)]))


@pytest.mark.slow
def test_validate_actors_script_runs_the_shipped_actors_as_deployed(room_yaml: Path) -> None:
    """scripts/validate_actors.py's figures are deployed runs from the paper's starts, jittered, seeds 20000+."""
    root = Path(__file__).resolve().parents[1]
    folder = root / "agents" / "trained" / "maddpg"
    p = subprocess.run([sys.executable, str(root / "scripts" / "validate_actors.py"), str(folder), "--runs", "2",
                        "--map", str(room_yaml)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    env = ExplorationEnv([load_map(room_yaml)], EnvConfig(starts=((60, 60), (150, 150)), start_jitter=5))
    actors = [NumpyActor.load(folder / f"actor_{u}.npz") for u in range(2)]
    d98 = np.mean([deployed_run(env, actors, 20_000 + i)["d98"] for i in range(2)])
    row = next(line for line in p.stdout.splitlines() if line.startswith(f"| {folder} |"))
    assert f"| 0 | {d98:.1f} ± " in row


def _ctrl_c_on_first_step(monkeypatch: pytest.MonkeyPatch) -> None:
    def interrupted(self: Explorer) -> bool:
        raise KeyboardInterrupt

    monkeypatch.setattr(Explorer, "step", interrupted)


def test_ctrl_c_ends_a_users_run_as_interrupted(monkeypatch: pytest.MonkeyPatch) -> None:
    """``stop_on_interrupt`` (``fleet explore``): Ctrl-C ends the run with what was explored so far."""
    env = small_env()
    truth, starts = env.draw(np.random.default_rng(0))
    explorer = Explorer(World(truth, starts), [make_policy("greedy") for _ in starts])
    _ctrl_c_on_first_step(monkeypatch)
    result = explorer.run(stop_on_interrupt=True)
    assert result.reason == "interrupted" and result.steps == 0


@pytest.mark.parametrize("job", ["maddpg_deployed", "scorer_deployed", "scorer_held_out", "protocol_episode"])
def test_ctrl_c_in_a_run_inside_a_job_stops_the_job(job: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every run inside a training or an evaluation passes Ctrl-C on, so the whole job stops, not just one run."""
    from agents import scorer
    from fleet.generalization import run_episode
    from world.splits import episodes

    env = small_env()
    ep = episodes([env.maps[0]], robots=(2,), seeds=1)[0]
    shipped = make_policy("scorer").actor
    run = {"maddpg_deployed": lambda: deployed_run(env, [Trainer(Config(hidden=(8,)), 2, env.obs_dim,
                                                                 env.state_dim).actor_numpy(u, actor_meta(env))
                                                         for u in range(2)], seed=10_000),
           "scorer_deployed": lambda: scorer.deployed_run(env, shipped, seed=10_000),
           "scorer_held_out": lambda: scorer.held_out_run(ep, shipped, min_frontier=1),
           "protocol_episode": lambda: run_episode(ep, lambda u, n: make_policy("greedy"))}[job]
    _ctrl_c_on_first_step(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        run()


def test_best_evaluation_actors_are_kept_apart(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """out/best holds the actors of the best evaluation so far: short of 98% counts first, then D98."""
    env = small_env()
    t = Trainer(Config(hidden=(8,)), 2, env.obs_dim, env.state_dim)
    figures = iter([{"eval_short": 1, "eval_d98": 50.0}, {"eval_short": 0, "eval_d98": 90.0},
                    {"eval_short": 0, "eval_d98": 120.0}, {"eval_short": 0, "eval_d98": None}])
    monkeypatch.setattr(Trainer, "evaluate", lambda self, _env, _run_map: next(figures))
    best = []
    for episode in (10, 20, 30, 40):
        t.episode = episode
        evaluate_and_save(t, env, tmp_path)
        best.append(NumpyActor.load(tmp_path / "best" / "actor_0.npz").meta["episode"])
    assert best == [10, 20, 20, 20] and t.best == (0, 90.0)
    assert NumpyActor.load(tmp_path / "actor_0.npz").meta["episode"] == 40  # the latest, as before


def test_corrupt_checkpoint_gives_clear_error(tmp_path: Path) -> None:
    env = small_env()
    t = Trainer(Config(hidden=(16,)), 2, env.obs_dim, env.state_dim)
    path = t.checkpoint(tmp_path / "c.pt")
    raw = path.read_bytes()
    (tmp_path / "bad.pt").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(CheckpointError, match="bad.pt"):
        t.restore(tmp_path / "bad.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError):
        t.restore(tmp_path / "junk.pt")
    other = Trainer(Config(hidden=(8,)), 2, env.obs_dim, env.state_dim)
    with pytest.raises(CheckpointError, match="hidden"):
        other.restore(path)


def test_learned_policy_runs_exported_actor(tmp_path: Path) -> None:
    env = small_env()
    t = Trainer(Config(hidden=(16,)), 2, env.obs_dim, env.state_dim)
    export_actors(t, tmp_path, {"obs_size": 8})
    env.reset(seed=0)
    pol = make_policy("learned", weights=tmp_path, robot=1)
    obs = Observation(1, env.world.poses[1], env.world.local_map(1))
    d = pol.decide(obs)
    assert d is not None and tuple(d.path[0]) == env.world.poses[1]
    # The same action as the environment would take from the torch actor.
    with torch.no_grad():
        a = float(t.act(np.stack([env.observe(0), env.observe(1)]), explore=False)[1])
    s = survey(obs.known, obs.pose, 5)
    k = select_frontier(s, obs.pose, a)
    assert d.goal == divmod(int(s.cluster_goal[k]), obs.known.shape[1])


def test_learned_policy_uses_the_rule_weight_its_actor_was_trained_with(tmp_path: Path) -> None:
    env = small_env()
    t = Trainer(Config(hidden=(16,)), 2, env.obs_dim, env.state_dim)
    export_actors(t, tmp_path, {"obs_size": 8, "direction_weight": 0.0})
    env.reset(seed=0)
    pol = make_policy("learned", weights=tmp_path, robot=0)
    assert (pol.direction_weight, pol.info_weight) == (0.0, 0.0)  # actors exported before the information term: 0
    export_actors(t, tmp_path / "info", {"obs_size": 8, "direction_weight": 0.0, "info_weight": 0.5})
    assert make_policy("learned", weights=tmp_path / "info", robot=0).info_weight == 0.5
    obs = Observation(0, env.world.poses[0], env.world.local_map(0))
    s = survey(obs.known, obs.pose, 5)
    d = pol.decide(obs)  # weight 0: the nearest cluster, whatever direction the actor gives
    assert d.goal == divmod(int(s.cluster_goal[int(np.argmin(s.cluster_cost))]), obs.known.shape[1])


def _flushes() -> bool:
    """Whether this thread flushes subnormal floats to zero now."""
    return float((torch.tensor([1e-39], dtype=torch.float32) * 1.0)[0]) == 0.0


def test_training_flushes_denormals_and_restores_them(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Subnormals (Adam's underflowing second moments) are flushed only while training runs, learner thread included."""
    seen: list[bool] = []
    in_updates: list[tuple[str, bool]] = []
    updates = Trainer._updates

    def watched(self: Trainer, k: int) -> None:
        in_updates.append((threading.current_thread().name, _flushes()))
        updates(self, k)

    monkeypatch.setattr(Trainer, "_updates", watched)
    assert not _flushes()
    trainer = train(Config(episodes=2, eval_every=2, eval_episodes=1, batch_size=8, hidden=(16, 8)), small_env(),
                    small_env(), tmp_path / "run", progress=lambda episode, row: seen.append(_flushes()))
    assert seen == [True, True] and trainer.updates > 0
    assert in_updates and all(flushed and name.startswith("learner") for name, flushed in in_updates)
    assert not _flushes()
    with flushed_denormals():
        assert _flushes()
    assert not _flushes()


def test_replay_buffer_over_given_tensors() -> None:
    """A buffer over given tensors (a learner process's shared memory) writes into them; wrong shapes are refused."""
    own = ReplayBuffer(4, 2, 3, 5)
    shared = ReplayBuffer(4, 2, 3, 5, data=own.data)
    shared.add(np.ones((2, 3)), np.ones(5), np.ones(2), np.ones(2), np.ones((2, 3)), np.ones(5), 0.0)
    assert own.data["obs"][0].sum().item() == 6.0 and shared.count == 1
    with pytest.raises(ValueError, match="do not fit"):
        ReplayBuffer(8, 2, 3, 5, data=own.data)
