"""The frontier scorer: candidate features, numpy == torch, files, CTDE training, fleet explore / up."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from agents.actor_numpy import ActorFileError
from agents.candidates import FAR, N_FEATURES, observe
from agents.policies import make_policy
from agents.policies.base import Observation
from agents.scorer import ScorerConfig, ScorerCritics, ScorerNet, ScorerTrainer, Slot, best_choice, step_slots, train
from agents.scorer_numpy import MASKED, NumpyScorer
from world.grid import FREE, UNKNOWN

from .conftest import COMPARED, STARTS, last_json, run_fleet, small_env, trajectories


def hand_map() -> np.ndarray:
    """20 x 30, all known free but for columns 15.. and the top-left corner rows 0-1, columns 0-4."""
    known = np.full((20, 30), FREE, np.uint8)
    known[:, 15:] = UNKNOWN
    known[:2, :5] = UNKNOWN
    return known


def test_candidate_features_on_a_hand_made_map() -> None:
    r = 6
    c = observe(hand_map(), (10, 2), [(10, 8)], [(7, 14)], min_frontier=5, k_max=4, sensor_range=r)
    assert c.count == 2 and c.mask.tolist() == [True, True, False, False]
    assert c.goals[:2].tolist() == [[2, 2], [10, 14]] and (c.goals[2:] == -1).all()
    corner, east = c.features[0], c.features[1]
    np.testing.assert_allclose(east, [12 / r, 50 / 113, math.log1p(20) / 5, 1.0, 0.0, 6 / r, 3 / r, 0.5,
                                      (12 - 8) / r], atol=1e-6)
    unknown_near_corner = 0  # rows 0-1, columns 0-4 within 6 cells of (2, 2)
    for dr in range(-2, 0):
        for dc in range(-2, 3):
            unknown_near_corner += dr * dr + dc * dc <= r * r
    np.testing.assert_allclose(corner, [8 / r, unknown_near_corner / 113, math.log1p(8) / 5, 0.0, 1.0, 10 / r,
                                        13 / r, 0.0, 0.0], atol=1e-6)
    assert (c.features[2:] == 0).all()
    alone = observe(hand_map(), (10, 2), [], [], min_frontier=5, k_max=1, sensor_range=r)
    assert alone.count == 1 and alone.features[0, 5] == FAR and alone.features[0, 6] == FAR
    assert alone.features[0, 7] == 0.0


@pytest.mark.parametrize("k", [1, 3, 12, 20])
def test_numpy_scorer_equals_torch(k: int) -> None:
    torch.manual_seed(k)
    net = ScorerNet(N_FEATURES, 16)
    rng = np.random.default_rng(k)
    feats = rng.normal(size=(6, k, N_FEATURES)).astype(np.float32)
    mask = rng.random((6, k)) < 0.6
    mask[:, 0] = True
    mask[1] = False  # a set without candidates stays finite
    with torch.no_grad():
        want = net(torch.from_numpy(feats), torch.from_numpy(mask)).numpy()
    got = net.to_numpy()(feats, mask)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got[mask], want[mask], atol=1e-5, rtol=1e-5)
    assert (got[~mask] == MASKED).all()
    one = net.to_numpy()
    for b in range(6):  # one set at a time, as a robot runs it: the same scores
        np.testing.assert_allclose(one(feats[b], mask[b])[mask[b]], want[b][mask[b]], atol=1e-5, rtol=1e-5)
        assert one.choose(feats[b], mask[b]) == (None if not mask[b].any() else int(np.argmax(want[b])))


def test_file_round_trip_and_tampering(tmp_path: Path) -> None:
    actor = ScorerNet(N_FEATURES, 8).to_numpy({"k_max": 5})
    path = actor.save(tmp_path / "scorer.npz")
    back = NumpyScorer.load(path)
    feats, mask = np.random.default_rng(0).normal(size=(5, N_FEATURES)), np.ones(5, bool)
    np.testing.assert_allclose(back(feats, mask), actor(feats, mask), atol=1e-6)
    assert back.meta["k_max"] == 5 and back.meta["format"] == "fleet-scorer-v1"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["o_b"] = arrays["o_b"] + 1.0
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ActorFileError, match="checksum"):
        NumpyScorer.load(tmp_path / "bad.npz")
    (tmp_path / "cut.npz").write_bytes(path.read_bytes()[:100])
    with pytest.raises(ActorFileError):
        NumpyScorer.load(tmp_path / "cut.npz")


@pytest.mark.parametrize("w_info,w_prox", [(0.02, 150.0), (0.2, 10.0), (0.001, 400.0)])
def test_cost_function_prior_chooses_as_the_cost_function(w_info: float, w_prox: float) -> None:
    """With every cluster a candidate, the prior's best candidate is the cost function's cluster."""
    from agents.candidates import candidate_set
    from agents.navigation import Surveyor
    from agents.policies.cost_function import CostFunction
    from agents.scorer import cost_function_prior
    from world.maps import load_map, random_starts
    from world.sim import World

    truth = load_map("office")
    world = World(truth, random_starts(truth, 2, np.random.default_rng(0)))
    r = world.config.sensor_range
    cf = CostFunction(w_info=w_info, w_prox=w_prox, sensor_range=r)
    prior = cost_function_prior(r, {"w_info": w_info, "w_prox": w_prox})
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(10):
        claimed = [world.poses[1]]
        with Surveyor(world.local_map(0), world.poses[0], 5) as sv:
            survey = sv.nearest(64)
            c = candidate_set(sv, [world.poses[1]], claimed, 64, r)
            if c.count == 0:
                break
            if sv.complete:
                want = tuple(survey.goals[int(np.argmin(cf.scores(survey, claimed)))])
                got = int(np.argmax((c.features @ prior)[: c.count]))
                assert tuple(c.goals[got]) == want
                checked += 1
            path = sv.path(tuple(int(x) for x in c.goals[rng.integers(c.count)]))[0]
        for cell in path[1:30]:
            world.move(0, tuple(cell))
        world.end_step()
    assert checked >= 3


def test_scorer_with_a_prior_starts_as_the_prior_and_keeps_it(tmp_path: Path) -> None:
    from agents.scorer import cost_function_prior

    prior = cost_function_prior()
    net = ScorerNet(N_FEATURES, 16, prior)
    rng = np.random.default_rng(1)
    feats = rng.random((4, 7, N_FEATURES)).astype(np.float32)
    mask = np.ones((4, 7), bool)
    with torch.no_grad():
        want = net(torch.from_numpy(feats), torch.from_numpy(mask)).numpy()
    np.testing.assert_allclose(want, feats @ prior.astype(np.float32), atol=1e-5)  # the head starts at zero
    torch.nn.init.uniform_(net.p["s2_w"], -0.5, 0.5)
    with torch.no_grad():
        want = net(torch.from_numpy(feats), torch.from_numpy(mask)).numpy()
    back = NumpyScorer.load(net.to_numpy({"k_max": 7}).save(tmp_path / "scorer.npz"))
    np.testing.assert_allclose(back.meta["prior"], prior, rtol=1e-6)
    np.testing.assert_allclose(back(feats, mask), want, atol=1e-5, rtol=1e-5)
    from agents.actor_numpy import save_arrays
    from agents.scorer_numpy import FORMAT, PARAMS

    for junk in ([1.0, "x"], [1.0] * 3, [float("nan")] * N_FEATURES):
        bad = save_arrays(tmp_path / "bad.npz", back.p, dict(back.meta, prior=junk, format=FORMAT), list(PARAMS))
        with pytest.raises(ActorFileError, match="prior"):
            NumpyScorer.load(bad)
    with pytest.raises(ValueError, match="prior"):
        ScorerConfig(prior="magic")


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    env = small_env()
    cfg = ScorerConfig(envs=1, batch_size=8, scorer_hidden=16, hidden=(32, 16), prior="cost_function")
    a = ScorerTrainer(cfg, 2, env.state_dim)
    slots = [Slot(env, cfg.k_max, seed=0)]
    for _ in range(12):
        step_slots(a, slots, learn=True)
    assert a.updates > 0
    a.checkpoint(tmp_path / "checkpoint.pt")
    b = ScorerTrainer(cfg, 2, env.state_dim)
    b.restore(tmp_path / "checkpoint.pt")
    for k in ("actor", "critic", "actor_target", "critic_target"):
        for x, y in zip(getattr(a, k).parameters(), getattr(b, k).parameters(), strict=True):
            assert torch.equal(x, y)
    assert (b.updates, b.env_steps) == (a.updates, a.env_steps)
    assert b.rng.bit_generator.state == a.rng.bit_generator.state


def test_decide_goal_keeps_each_goal_until_reached_as_deployed_robots_do() -> None:
    from agents.env import parallel_env
    from agents.frontiers import is_frontier

    env = parallel_env(map="office", n_robots=2)  # goals beyond one step's 10 cells (not so in small_env)
    slot = Slot(env, 12, seed=0, cfg=ScorerConfig(decide="goal"))
    assert slot.deciding().all()  # no goal yet
    slot.step(np.zeros(2, int))
    goals, w = list(slot.claimed), env.world
    kept = 0
    for _ in range(30):
        deciding = slot.deciding()
        for u in range(2):  # a robot decides exactly when its goal is reached or no longer a frontier
            assert deciding[u] == (slot.paths[u] is None or len(slot.paths[u]) < 2
                                   or not is_frontier(w.local_map(u), slot.claimed[u]))
        before = list(slot.claimed)
        row, summary = slot.step(np.ones(2, int))  # a robot that keeps its goal ignores the choice
        if summary is not None:
            break
        for u in range(2):
            if not deciding[u]:
                kept += 1
                assert slot.claimed[u] == before[u] and row["decided"][u] == 0.0
            if slot.paths[u] is not None:
                assert tuple(slot.paths[u][0]) == tuple(w.poses[u]) and tuple(slot.paths[u][-1]) == slot.claimed[u]
    assert kept > 0 and goals[0] is not None


def test_team_reward_is_the_travel_plus_the_coverage_potential() -> None:
    env = small_env()
    cfg = ScorerConfig(reward="team", gamma=0.9, progress_weight=50.0)
    slot = Slot(env, 12, seed=0, cfg=cfg)
    w = env.world
    for _ in range(5):
        cov0, dist0 = w.coverage, w.metrics.distance.copy()
        row, summary = slot.step(np.zeros(2, int))
        if summary is not None:
            break
        travel = (w.metrics.distance - dist0).sum() / (2 * env.config.max_moves)
        expected = 50.0 * (0.9 * w.coverage - cov0) - travel
        np.testing.assert_allclose(row["rewards"], [expected, expected], rtol=1e-5)
        assert travel > 0
    with pytest.raises(ValueError, match="reward"):
        ScorerConfig(reward="distance")


def test_the_actor_learns_only_where_its_robot_decided() -> None:
    env = small_env()
    cfg = ScorerConfig(envs=1, batch_size=8, utd=0.0001, scorer_hidden=16, hidden=(32, 16), prior="cost_function")
    t = ScorerTrainer(cfg, 2, env.state_dim)
    slots = [Slot(env, cfg.k_max, seed=0, cfg=cfg)]
    for _ in range(12):
        step_slots(t, slots, learn=True)
    t.buffer.data["decided"].zero_()  # as if no robot had chosen in any stored state
    before = [p.detach().clone() for p in t.actor.parameters()]
    critic = [p.detach().clone() for p in t.critic.parameters()]
    t.update()
    assert all(torch.equal(x, y) for x, y in zip(before, t.actor.parameters(), strict=True))
    assert any(not torch.equal(x, y) for x, y in zip(critic, t.critic.parameters(), strict=True))


def test_judge_candidates_is_the_critic_at_each_real_candidate() -> None:
    """Q_u with robot u's action each candidate (the others' executed) equals the critic on that joint action."""
    torch.manual_seed(0)
    n, b, k, f, state_dim = 3, 5, 4, N_FEATURES, 7
    critic = ScorerCritics(n, state_dim, f, (16, 8))
    state, actions, feats = torch.randn(b, state_dim), torch.randn(b, n, f), torch.randn(b, n, k, f)
    got = critic.judge_candidates(critic.state_part(state), actions, feats)
    assert got.shape == (n, b, k)
    for u in range(n):
        for j in range(k):
            joint = actions.clone()
            joint[:, u] = feats[:, u, j]
            assert torch.allclose(got[u, :, j], critic(state, joint)[u], atol=1e-5)


def test_best_choice_takes_the_highest_scoring_candidates_features() -> None:
    feats = torch.arange(2 * 3 * 4 * 2, dtype=torch.float32).view(2, 3, 4, 2)
    scores = torch.tensor([[[0.0, 5.0, 1.0, -1.0]] * 3, [[9.0, 0.0, 1.0, 2.0]] * 3])
    got = best_choice(scores, feats)
    assert torch.equal(got[0], feats[0, :, 1]) and torch.equal(got[1], feats[1, :, 0])


@pytest.mark.parametrize("gradient", ["relaxed", "expected"])
def test_training_fits_the_critic_and_moves_the_actor_either_gradient(gradient: str) -> None:
    env = small_env()
    cfg = ScorerConfig(envs=1, batch_size=16, utd=0.0001, scorer_hidden=16, hidden=(32, 16), seed=1,
                       choice_gradient=gradient, stay_cost=100.0)
    t = ScorerTrainer(cfg, 2, env.state_dim)
    slots = [Slot(env, cfg.k_max, seed=0, cfg=cfg)]
    for _ in range(20):
        step_slots(t, slots, learn=True)
    before = [p.detach().clone() for p in t.actor.parameters()]
    losses = [t.update()["critic_loss"] for _ in range(60)]
    assert np.mean(losses[-5:]) < np.mean(losses[:5])
    assert any(not torch.equal(x, y) for x, y in zip(before, t.actor.parameters(), strict=True))
    with pytest.raises(ValueError, match="choice_gradient"):
        ScorerConfig(choice_gradient="sampled")


@pytest.mark.slow
def test_training_fits_the_critic_and_moves_the_actor() -> None:
    env = small_env()
    cfg = ScorerConfig(envs=2, batch_size=32, utd=0.0001, scorer_hidden=16, hidden=(64, 32), seed=3)
    t = ScorerTrainer(cfg, 2, env.state_dim)
    slots = [Slot(env, cfg.k_max, seed=0), Slot(small_env(), cfg.k_max, seed=1)]
    for _ in range(40):  # fill the buffer (with utd ~0: no updates yet)
        step_slots(t, slots, learn=True)
    before = [p.detach().clone() for p in t.actor.parameters()]
    losses = [t.update()["critic_loss"] for _ in range(150)]
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])
    assert any(not torch.equal(x, y) for x, y in zip(before, t.actor.parameters(), strict=True))


def test_train_exports_a_scorer_that_runs_as_a_policy(tmp_path: Path) -> None:
    env = small_env()
    cfg = ScorerConfig(episodes=2, envs=2, batch_size=16, eval_every=2, eval_episodes=1, scorer_hidden=16,
                       hidden=(32, 16))
    trainer = train(cfg, env, small_env(), tmp_path)
    assert trainer.episode == 2 and (tmp_path / "scorer.npz").exists() and (tmp_path / "best" / "scorer.npz").exists()
    assert (tmp_path / "train.csv").read_text().count("\n") == 3
    policy = make_policy("scorer", weights=tmp_path)
    known = hand_map()
    d = policy.decide(Observation(0, (10, 2), known, {1: (10, 8)}, {1: (7, 14)}))
    assert d is not None and tuple(d.path[0]) == (10, 2) and d.goal in ((2, 2), (10, 14))


@pytest.fixture(params=["plain", "stay"])
def weights(tmp_path: Path, request: pytest.FixtureRequest) -> Path:
    """An untrained scorer; ``stay``: the cost function's prior alone with a stay option (robots do stay)."""
    torch.manual_seed(0)
    if request.param == "plain":
        ScorerNet(N_FEATURES, 16).to_numpy({"k_max": 12}).save(tmp_path / "w" / "scorer.npz")
    else:
        stay_scorer(40.0).save(tmp_path / "w" / "scorer.npz")  # on room, 2 robots: about 500 stays
    return tmp_path / "w"


@pytest.mark.slow
@pytest.mark.e2e
def test_fleet_up_equals_fleet_explore(tmp_path: Path, room_yaml: Path, weights: Path) -> None:
    common = ["--map", str(room_yaml), "--starts", *STARTS, "--policy", "scorer", "--weights", str(weights),
              "--json", "--no-plot"]
    ex = run_fleet("explore", *common, "--out", str(tmp_path / "explore"))
    up = run_fleet("up", *common, "--out", str(tmp_path / "up"), "--quiet")
    assert ex.returncode == 0, ex.stderr
    assert up.returncode == 0, up.stderr
    a, b = last_json(ex), last_json(up)
    assert a["coverage"] >= 0.98
    for k in COMPARED:
        assert a[k] == b[k], k
    assert trajectories(tmp_path / "explore") == trajectories(tmp_path / "up")
    assert b["clock"] == "lockstep" and b["rejected_total"] == 0
    assert [r["stays"] for r in a["robots"]] == [r["stays"] for r in b["robots"]]
    assert (a["stays"] > 0) == ("stay_cost" in NumpyScorer.load(weights / "scorer.npz").meta)


@pytest.mark.slow
def test_fleet_train_algo_scorer_then_explore(tmp_path: Path, room_yaml: Path) -> None:
    out = tmp_path / "train"
    p = run_fleet("train", "--algo", "scorer", "--map", str(room_yaml), "--episodes", "2", "--envs", "2",
                  "--eval-every", "2", "--eval-episodes", "1", "--max-steps", "5", "--out", str(out), "--quiet",
                  "--json")
    assert p.returncode == 0, p.stderr
    assert last_json(p)["episodes"] == 2 and (out / "scorer.npz").exists() and (out / "checkpoint.pt").exists()
    ex = run_fleet("explore", "--map", str(room_yaml), "--policy", "scorer", "--weights", str(out), "--json",
                   "--no-plot", "--out", str(tmp_path / "explore"))
    assert ex.returncode == 0, ex.stderr
    assert last_json(ex)["coverage"] >= 0.98


def test_evaluation_runs_reach_the_target_past_the_training_step_limit() -> None:
    """A training episode of one decision cannot explore the room; the evaluation's deployed run must,
    or every evaluation ties at "all runs short" and the best checkpoint is never selected."""
    from agents.scorer import deployed_run

    env = small_env(max_steps=1, max_moves=2)
    actor = ScorerNet(N_FEATURES, 8).to_numpy({"k_max": 12, "sensor_range": 6, "min_frontier": 5})
    run = deployed_run(env, actor, seed=10_000)
    assert run["d98"] is not None and run["coverage"] >= env.config.target_coverage


def test_best_is_the_least_evaluation_cost_a_short_run_counting_its_whole_distance(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Runs short of 98% are map-bound (unreachable free cells): they count their whole distance, as the
    protocol's D98 does, instead of ranking first and tying every evaluation."""
    import agents.scorer as scorer

    env = small_env()
    t = ScorerTrainer(ScorerConfig(eval_episodes=2, scorer_hidden=8, hidden=(8,)), 2, env.state_dim)
    runs = iter([{"d98": 100.0}, {"d98": None, "distance": 500.0},   # cost 300: kept
                 {"d98": 90.0}, {"d98": 110.0},                       # cost 100: kept
                 {"d98": None, "distance": 150.0}, {"d98": 40.0}])    # cost 95, one short: kept
    monkeypatch.setattr(scorer, "deployed_run", lambda *a: {"coverage": 0.97, "overlap": 0.1, **next(runs)})
    best = []
    for episode in (10, 20, 30):
        t.episode = episode
        figures = scorer.evaluate_and_save(t, env, tmp_path)
        best.append(NumpyScorer.load(tmp_path / "best" / "scorer.npz").meta["episode"])
    assert best == [10, 20, 30] and figures["eval_cost"] == 95.0 and figures["eval_short"] == 1
    assert figures["eval_d98"] == 40.0 and t.best == (0, 95.0)


def test_held_out_episodes_select_the_best_checkpoint(tmp_path: Path) -> None:
    """With held-out episodes the evaluation runs those (as the protocol runs them), not the env's draws."""
    from agents.scorer import evaluate_and_save, held_out_run, team_cost
    from world.splits import episodes

    from .conftest import open_room

    env = small_env()
    t = ScorerTrainer(ScorerConfig(eval_episodes=1, scorer_hidden=8, hidden=(8,)), 2, env.state_dim)
    held_out = episodes([open_room()], (2, 3), seeds=1)
    figures = evaluate_and_save(t, env, tmp_path, held_out)
    actor = NumpyScorer.load(tmp_path / "scorer.npz")
    want = np.mean([team_cost(held_out_run(ep, actor, env.config.min_frontier)) for ep in held_out])
    assert figures["eval_cost"] == pytest.approx(want)
    assert "2 held-out episodes" in NumpyScorer.load(tmp_path / "best" / "scorer.npz").meta["selected_by"]
    with pytest.raises(ValueError, match="select_on"):
        ScorerConfig(select_on="test")


def stay_scorer(stay_cost: float, path_cost_only: bool = False) -> NumpyScorer:
    """A prior alone (network head zero) with the stay option at ``stay_cost`` cells: the cost function's, or
    ``path_cost_only`` (minus the path cost: it stays exactly when every frontier is farther than ``stay_cost``)."""
    from agents.scorer import cost_function_prior

    prior = cost_function_prior()
    if path_cost_only:
        prior = np.eye(N_FEATURES)[0] * -1.0
    return ScorerNet(N_FEATURES, 16, prior).to_numpy({"k_max": 12, "stay_cost": stay_cost})


def test_the_stay_row_is_the_last_and_offered_only_while_a_teammate_holds_a_goal() -> None:
    r = 6
    c = observe(hand_map(), (10, 2), [(10, 8)], [(7, 14)], min_frontier=5, k_max=4, sensor_range=r, stay_cost=30)
    assert c.features.shape == (5, N_FEATURES) and c.mask.tolist() == [True, True, False, False, True]
    assert c.count == 2 and c.is_stay(4) and not c.is_stay(1) and c.goals[4].tolist() == [10, 2]
    np.testing.assert_allclose(c.features[4], [30 / r, 0, 0, 0, 0, 6 / r, math.hypot(3, 12) / r, 0, 0], atol=1e-6)
    plain = observe(hand_map(), (10, 2), [(10, 8)], [(7, 14)], min_frontier=5, k_max=4, sensor_range=r)
    np.testing.assert_array_equal(c.features[:4], plain.features)  # the frontier rows are unchanged
    alone = observe(hand_map(), (10, 2), [(10, 8)], [], min_frontier=5, k_max=4, sensor_range=r, stay_cost=30)
    assert not alone.mask[4] and alone.count == 2


def test_a_scorer_stays_when_every_frontier_costs_more_than_the_stay_cost() -> None:
    from agents.brain import Brain
    from agents.policies.scorer import Scorer

    obs = Observation(0, (10, 2), hand_map(), {1: (10, 8)}, {1: (7, 14)})  # frontiers 8 and 12 cells away
    d = Scorer(5, stay_scorer(7.5, path_cost_only=True)).decide(obs)
    assert d is not None and d.stay and d.goal == (10, 2)
    go = Scorer(5, stay_scorer(8.5, path_cost_only=True)).decide(obs)
    assert go is not None and not go.stay and go.goal == (2, 2)
    alone = Scorer(5, stay_scorer(7.5, path_cost_only=True)).decide(Observation(0, (10, 2), hand_map(), {1: (10, 8)},
                                                                               {}))
    assert alone is not None and not alone.stay  # nobody else explores: never stays
    brain = Brain(Scorer(5, stay_scorer(7.5, path_cost_only=True)))
    assert brain.plan(obs, 0) is None and brain.staying and brain.goal is None  # teammates see no goal
    assert brain.needs_decision(obs, 0)  # it decides again at the next step


def test_a_step_where_only_stayers_are_left_goes_on_and_they_explore() -> None:
    """Robot 0 stays while robot 1 holds a goal; robot 1 then finds nothing: the run must not end there."""
    from agents.explore import Explorer
    from agents.policies.base import Decision, Policy
    from agents.policies.scorer import Scorer
    from world.maps import GroundTruth
    from world.sim import World

    class Nothing(Policy):
        def decide(self, obs):
            return None

    cells = np.zeros((20, 150), np.uint8)
    cells[0, :] = cells[-1, :] = cells[:, 0] = cells[:, -1] = 1
    world = World(GroundTruth(cells, 0.1, "box"), [(10, 3), (10, 145)])
    ex = Explorer(world, [Scorer(5, stay_scorer(1e-3, path_cost_only=True)), Nothing()])
    d = make_policy("greedy").decide(ex.observation(1))
    ex.brains[1].decision = Decision(d.goal, d.path[:2], 1.0)  # robot 1 holds a frontier goal, one move left
    assert ex.step() and world.poses[0] == (10, 3) and ex.brains[0].staying  # 0 stays, 1 moves
    assert ex.step() and world.poses[0] == (10, 3)  # 1 has nothing now; 0 stayed: still a step
    assert ex.step() and world.poses[0] != (10, 3) and not ex.brains[0].staying  # nobody holds a goal: 0 goes


def test_training_with_stay_never_leaves_every_robot_still() -> None:
    env = small_env()
    cfg = ScorerConfig(stay_cost=50.0)
    slot = Slot(env, 12, seed=0, cfg=cfg)
    assert not any(c.mask[-1] for c in slot.cands)  # no goal is claimed before the first step
    slot.step(np.zeros(2, int))
    assert all(c.mask[-1] and c.is_stay(12) for c in slot.cands)
    row, _ = slot.step(np.full(2, 12))  # both choose to stay: robot 0 may (1 holds a goal), then 1 may not
    assert slot.paths[0] is None and slot.claimed[0] is None and row["action"][0, 0] == np.float32(50.0 / 6)
    assert slot.claimed[1] is not None and row["action"][1, 0] != np.float32(50.0 / 6)
    t = ScorerTrainer(ScorerConfig(envs=1, batch_size=4, utd=1.0, scorer_hidden=16, hidden=(32, 16), stay_cost=50.0,
                                   prior="cost_function"), 2, env.state_dim)
    for _ in range(6):
        step_slots(t, [slot], learn=True)
    assert t.buffer.data["feats"].shape[2] == 13 and t.updates > 0
    from agents.scorer import scorer_meta

    assert scorer_meta(env, t)["stay_cost"] == 50.0


def test_stay_trains_with_the_critic_and_distributed_decides_every_step(tmp_path: Path) -> None:
    for extra in (["--teacher", "rollout"], ["--distributed", "--decide", "goal"]):
        p = run_fleet("train", "--algo", "scorer", "--stay-cost", "50", *extra, "--map", "office",
                      "--episodes", "1", "--out", str(tmp_path / "t"), "--quiet")
        assert p.returncode == 2 and "--stay-cost trains with the critic teacher only" in p.stderr


def test_settle_stays_never_leaves_a_stayer_without_a_holder_and_never_all() -> None:
    """Every stay that stands had another robot holding a goal at its turn; if all chose to stay, one goes."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from agents.scorer_act import settle_stays

    flags = st.lists(st.booleans(), min_size=1, max_size=8)

    @settings(max_examples=300, deadline=None)
    @given(flags, st.data())
    def check(stay: list[bool], data) -> None:
        n = len(stay)
        after = data.draw(st.lists(st.booleans(), min_size=n, max_size=n))
        before = data.draw(st.lists(st.booleans(), min_size=n, max_size=n))
        stands = settle_stays(stay, after, before)
        holds = list(before)
        for u in range(n):
            assert not stands[u] or (stay[u] and any(h for v, h in enumerate(holds) if v != u))
            holds[u] = (stay[u] and not stands[u]) or (not stay[u] and after[u])
        if all(stay):
            assert not all(stands)

    check()
