"""The frontier scorer taught by rollouts: a centralised teacher that measures what D98 measures.

The critic of :mod:`agents.scorer` learns a discounted per-step reward, and on maps it never saw the
trained scorer is no better than its prior alone. This teacher asks the question D98 asks instead: at a
decision of robot u, for each of the prior's ``rollout_candidates`` best candidates, copy the whole
simulation (every robot's map, pose and plan: a centralised view, training only), send u there, let
every robot follow the prior from then on until the run reaches the target coverage, and count the
team's distance (Bertsekas' rollout algorithm; choosing the cheapest rollout is never worse than the
prior itself). The actor learns to rank the candidates as their rollouts did (cross-entropy against
``softmax(-(cost - least) / rollout_tau)`` on the rolled-out ones, nothing on the others), so a robot
still decides alone from its own features.

Decisions are labelled on the actor's own runs (DAgger: the states it will meet), each with chance
``label_prob``; the actor is the same :class:`~agents.scorer.ScorerNet` with the same prior, so its
export, numpy twin and fleet use are those of ``--algo scorer``.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from agents.candidates import candidate_set
from agents.env import ExplorationEnv
from agents.explore import ExploreConfig, Explorer, RunMap, run_in_turn
from agents.navigation import Surveyor
from agents.policies.scorer import Scorer
from agents.scorer import ScorerConfig, ScorerTrainer, evaluate_and_save, scorer_meta, start, team_cost
from agents.scorer_numpy import MASKED, prior_only
from world.sim import World, WorldConfig
from world.splits import Episode

ROLLOUT_FIELDS = ["episode", "labels", "rollouts", "prior_regret", "coverage", "d98", "loss", "eval_coverage",
                  "eval_d98", "eval_cost", "eval_overlap", "eval_short", "wall_s"]


def rollout_costs(explorer: Explorer, u: int, goals: list[tuple[int, int]], base: Scorer) -> list[float]:
    """The team's cost of each goal for robot ``u``: a copy of the run where u drives there, then every
    robot follows ``base`` to the end."""
    costs = []
    for goal in goals:
        twin = copy.deepcopy(explorer)
        for b in twin.brains:
            b.policy = base
        brain = twin.brains[u]
        obs = twin.observation(u)
        with Surveyor(obs.known, obs.pose, base.min_frontier_size) as sv:
            brain.decision = base.go_along(sv, goal)
        brain.next_index, brain.travelled = 1, 0.0
        costs.append(team_cost(twin.run().metrics))
    return costs


class Labeller:
    """Labels decisions of one run: each robot about to decide is labelled with chance ``label_prob``."""

    def __init__(self, cfg: ScorerConfig, base: Scorer, rng: np.random.Generator) -> None:
        self.cfg, self.base, self.rng = cfg, base, rng
        self.rows: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.rollouts = 0
        self.regret: list[float] = []

    def label(self, explorer: Explorer, u: int) -> None:
        """Roll out the prior's best candidates of robot u's coming decision; keep them with their costs."""
        obs = explorer.observation(u)
        mates = [obs.teammates[v] for v in sorted(obs.teammates)]
        claimed = [obs.claimed[v] for v in sorted(obs.claimed)]
        with Surveyor(obs.known, obs.pose, self.base.min_frontier_size) as sv:
            c = candidate_set(sv, mates, claimed, self.base.k_max, self.base.sensor_range)
        if c.count < 2:
            return
        prior = self.base.actor(c.features, c.mask)
        top = np.argsort(-np.where(c.mask, prior, MASKED), kind="stable")[: min(self.cfg.rollout_candidates, c.count)]
        costs = rollout_costs(explorer, u, [(int(c.goals[i, 0]), int(c.goals[i, 1])) for i in top], self.base)
        self.rollouts += len(top)
        self.regret.append(costs[0] - min(costs))
        self.rows.append((c.features, c.mask, top, np.asarray(costs)))

    def run(self, world: World, policies: list[Scorer], budget: ExploreConfig) -> dict:
        """One run of ``policies`` (the actor being taught), labelling as it goes; its metrics."""
        ex = Explorer(world, policies, budget)
        w = ex.world
        while w.steps < ex.max_steps and w.coverage < budget.target_coverage:
            for u in np.flatnonzero(w.alive):
                u = int(u)
                if ex.brains[u].needs_decision(ex.observation(u), int(w.map_version[u])) \
                        and self.rng.random() < self.cfg.label_prob:
                    self.label(ex, u)
            if not ex.step():
                break
        return w.metrics.summary()


def ranking_loss(scores: torch.Tensor, mask: torch.Tensor, top: torch.Tensor, costs: torch.Tensor,
                 valid: torch.Tensor, temperature: float, tau: float) -> torch.Tensor:
    """Cross-entropy of softmax(scores / T) over all of a decision's candidates against a target that puts
    softmax(-(cost - least) / tau) on the rolled-out ones and nothing on the rest (the prior ranked those
    lower, and the robot picks among all of them: left out of the loss, their scores would drift).

    ``scores`` and ``mask`` (B, K), ``top`` (B, C) candidate indices, ``costs`` (B, C), ``valid`` (B, C) for
    real entries.
    """
    least = costs.masked_fill(~valid, float("inf")).min(dim=1, keepdim=True).values
    weight = torch.softmax((-(costs - least) / tau).masked_fill(~valid, MASKED), dim=1) * valid
    target = torch.zeros_like(scores).scatter_add(1, top, weight)
    logp = torch.log_softmax(scores.masked_fill(~mask, MASKED) / temperature, dim=1)
    return -(target * logp.masked_fill(~mask, 0.0)).sum(dim=1).mean()


def fit(trainer: ScorerTrainer, rows: list, steps: int, rng: np.random.Generator) -> float:
    """``steps`` minibatch steps of :func:`ranking_loss` on every label so far; the last loss."""
    cfg, dev = trainer.cfg, trainer.device
    c_max = cfg.rollout_candidates
    n = len(rows)
    feats = torch.as_tensor(np.stack([r[0] for r in rows]), dtype=torch.float32, device=dev)
    mask = torch.as_tensor(np.stack([r[1] for r in rows]), device=dev)
    top = np.zeros((n, c_max), np.int64)
    costs = np.zeros((n, c_max))
    valid = np.zeros((n, c_max), bool)
    for i, (_, _, t, c) in enumerate(rows):
        top[i, : len(t)], costs[i, : len(c)], valid[i, : len(t)] = t, c, True
    top_t, costs_t, valid_t = (torch.as_tensor(x, device=dev) for x in (top, costs, valid))
    costs_t = costs_t.float()
    loss = float("nan")
    for _ in range(steps):
        idx = torch.as_tensor(rng.integers(0, n, size=min(cfg.batch_size, n)), device=dev)
        out = ranking_loss(trainer.actor(feats[idx], mask[idx]), mask[idx], top_t[idx], costs_t[idx],
                           valid_t[idx], cfg.temperature, cfg.rollout_tau)
        trainer.actor_opt.zero_grad()
        out.backward()
        trainer.actor_opt.step()
        trainer.updates += 1
        loss = float(out.detach())
    return loss


def train(cfg: ScorerConfig, env: ExplorationEnv, eval_env: ExplorationEnv, out: Path, *,
          resume: Path | None = None, progress: Callable[[int, dict], None] | None = None,
          held_out: list[Episode] | None = None, run_map: RunMap = run_in_turn) -> ScorerTrainer:
    """``cfg.episodes`` taught runs; ``train.csv``, ``checkpoint.pt``, ``scorer.npz`` (and ``best/``) in ``out``
    (``run_map`` spreads each evaluation's runs).

    The labels live in memory only: a resumed run keeps its actor and counters, not its labels.
    """
    trainer, log = start(cfg, env, out, resume, ROLLOUT_FIELDS)
    meta = scorer_meta(env, trainer)
    ec = env.config
    base = Scorer(ec.min_frontier, prior_only(trainer.numpy_actor(meta)))
    labeller = Labeller(cfg, base, np.random.default_rng([cfg.seed, 2]))
    draw = np.random.default_rng([cfg.seed, 3])
    t0 = time.perf_counter()
    while trainer.episode < cfg.episodes:
        actor = trainer.numpy_actor(meta)
        truth, starts = env.draw(draw)
        world = World(truth, starts, WorldConfig(ec.sensor_range, 1))
        before = (len(labeller.rows), labeller.rollouts, len(labeller.regret))
        m = labeller.run(world, [Scorer(ec.min_frontier, actor, robot=u) for u in range(len(starts))],
                         ExploreConfig(target_coverage=ec.target_coverage))
        loss = fit(trainer, labeller.rows, cfg.rollout_steps, trainer.sample_rng) if labeller.rows else None
        trainer.episode += 1
        regret = labeller.regret[before[2]:]
        row = {"episode": trainer.episode, "labels": len(labeller.rows) - before[0],
               "rollouts": labeller.rollouts - before[1],
               "prior_regret": float(np.mean(regret)) if regret else None, "coverage": m["coverage"],
               "d98": m["d98"], "loss": loss, "wall_s": time.perf_counter() - t0}
        if trainer.episode % cfg.eval_every == 0 or trainer.episode == cfg.episodes:
            row.update(evaluate_and_save(trainer, eval_env, out, held_out, run_map))
        log.write(row)
        if progress is not None:
            progress(trainer.episode, row)
    return trainer
