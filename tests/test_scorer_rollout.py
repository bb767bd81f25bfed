"""The scorer's rollout teacher: rollouts measure D98 of the real continuation, the loss ranks, training moves."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from agents.env import parallel_env
from agents.explore import Explorer
from agents.policies import make_policy
from agents.policies.scorer import Scorer
from agents.scorer import ScorerConfig, ScorerNet
from agents.scorer_rollout import Labeller, prior_only, ranking_loss, rollout_costs, team_cost, train
from world.sim import World

from .conftest import small_env


def prior_scorer() -> Scorer:
    net = ScorerNet(prior=np.array([-1.0, 2.0, 0, 0, 0, 0, 0, -0.5, 0]))
    return Scorer(5, prior_only(net.to_numpy({"k_max": 12, "sensor_range": 35})))


def test_the_rollout_of_the_priors_own_choice_is_the_run_itself() -> None:
    env = parallel_env(map="office", n_robots=2)
    truth, starts = env.draw(np.random.default_rng(0))
    base = prior_scorer()
    whole = team_cost(Explorer(World(truth, starts), [base, base]).run().metrics)
    ex = Explorer(World(truth, starts), [base, base])
    for _ in range(40):
        ex.step()
    poses, known, dist = list(ex.world.poses), ex.world.local.copy(), ex.world.metrics.distance.copy()
    u = next(u for u in range(2) if ex.brains[u].needs_decision(ex.observation(u), int(ex.world.map_version[u])))
    own = base.decide(ex.observation(u)).goal
    assert rollout_costs(ex, u, [own], base) == [whole]  # the prior's own pick continues the very same run
    labeller = Labeller(ScorerConfig(teacher="rollout"), base, np.random.default_rng(0))
    labeller.label(ex, u)
    _, mask, top, costs = labeller.rows[0]
    assert costs[0] == whole and len(top) == 3 and mask[top].all()  # the first rollout is the prior's pick
    assert labeller.regret == [whole - costs.min()]
    assert ex.world.poses == poses and np.array_equal(ex.world.local, known)  # the run itself is untouched
    assert np.array_equal(ex.world.metrics.distance, dist)


def test_the_ranking_loss_pulls_the_cheapest_rollout_up() -> None:
    scores = torch.zeros(1, 5, requires_grad=True)
    mask = torch.tensor([[True, True, True, True, False]])  # candidate 4 is padding
    top = torch.tensor([[2, 0, 3]])
    costs = torch.tensor([[410.0, 400.0, 600.0]])
    valid = torch.tensor([[True, True, False]])  # the third rollout is padding
    loss = ranking_loss(scores, mask, top, costs, valid, temperature=1.0, tau=25.0)
    loss.backward()
    g = scores.grad[0]
    assert g[0] < g[2] < 0  # both rolled out: pulled up, the cheaper (400 cells) more
    assert g[1] > 0 and g[3] > 0 and g[4] == 0  # never rolled out: pushed down; padding untouched
    far = torch.tensor([[1000.0, 400.0, 600.0]])  # so much dearer that the target is all on candidate 0
    assert float(ranking_loss(torch.tensor([[30.0, 0, 0, 0, 0]]), mask, top, far, valid, 1.0, 25.0)) < 1e-6
    assert float(ranking_loss(torch.tensor([[0.0, 0, 30.0, 0, 0]]), mask, top, far, valid, 1.0, 25.0)) > 29.0


def test_a_short_rollout_training_moves_the_actor_and_exports_a_policy(tmp_path: Path) -> None:
    env = small_env(sensor_range=35)
    cfg = ScorerConfig(teacher="rollout", episodes=2, eval_every=2, eval_episodes=1, scorer_hidden=16,
                       hidden=(32, 16), label_prob=0.5, rollout_steps=5, prior="cost_function")
    trainer = train(cfg, env, small_env(sensor_range=35), tmp_path)
    assert trainer.episode == 2 and trainer.updates == 10
    rows = (tmp_path / "train.csv").read_text().splitlines()
    assert len(rows) == 3 and int(rows[1].split(",")[1]) > 0  # labels in the first run
    policy = make_policy("scorer", weights=tmp_path)
    fresh = ScorerNet(prior=trainer.actor.prior.numpy())
    assert not torch.equal(fresh.p["s2_w"], trainer.actor.p["s2_w"])  # the zero-initialised head moved
    assert policy.actor.n_features == fresh.p["e1_w"].shape[0]
