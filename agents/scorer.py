"""The frontier scorer, trained with a centralised critic (CTDE): the torch actor, critics and training loop.

- **Actor** (:class:`ScorerNet`, numpy twin :class:`~agents.scorer_numpy.NumpyScorer`): scores
  the ``k_max`` candidate frontiers of one robot from their features (:mod:`agents.candidates`)
  with a per-candidate MLP, one single-head masked self-attention layer and a score head. One
  weight set for every robot (parameter sharing): the robots are alike and their features are
  robot-relative (teammates enter as distances), so one actor serves any number of robots and
  learns from all of their transitions. Execution: the highest score.
- **Relaxed choice**: a choice among candidates is discrete; MADDPG needs a differentiable action.
  The action is the feature vector of the chosen candidate. Exploring, a robot samples a candidate
  from ``softmax(scores / temperature)`` (Gumbel-max); the buffer stores the executed candidate's
  features. In the actor update, robot u's action is the softmax-weighted feature vector (the
  gradient reaches the scores), the others' the executed ones, as MADDPG's Eq. (5) replaces only
  robot u's action; the target actor's softmax-weighted features give the bootstrapped actions.
- **Critics** (CTDE, training only): one per robot (rewards are per robot), Q_u(s, a_1..a_n) with
  s the environment's global state (:meth:`agents.env.ExplorationEnv.state`) and a_v robot v's
  action as above; all robots' critics in one module with a robot axis (:class:`agents.networks.Linears`).
- **Stepping**: each robot's chosen candidate is its goal; the environment plans the optimal path
  there (:meth:`agents.env.ExplorationEnv.advance`). Teammates' poses are the true ones, their
  claimed goals those they chose at the previous step (what a fleet shares). ``decide="step"``
  re-decides every environment step (``max_moves`` cells); ``decide="goal"`` only when a robot has
  reached its goal or its goal is no longer a frontier, as deployed robots do (:class:`agents.brain.Brain`);
  then the actor learns only from the states where its robot decided.
- **Rewards**: ``reward="gain"`` is the environment's per-robot reward (the paper's Eq. 3: cells
  revealed per cell travelled, minus the overlap penalty). ``reward="team"`` is one reward for every
  robot that values the distance to the target coverage, as D98 does: ``-sum_u d_u / (n max_moves)``
  (the team's travel this step) plus the potential-based shaping ``k (gamma cov' - cov)`` on the
  coverage (``k`` = ``progress_weight``); shaping of this form leaves the best policy unchanged (Ng,
  Harada and Russell, ICML 1999) and gives the critic a signal at every step.

Distributed training (``fleet train --algo scorer --distributed``) runs the same steps in arena and robot
processes (:mod:`agents.scorer_act` holds what both share) and this module's :class:`ScorerTrainer` in the trainer.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import nn

from agents.adam import FusedAdam
from agents.candidates import FEATURES, N_FEATURES, Candidates, candidate_rows, observe
from agents.config import ScorerConfig
from agents.env import ExplorationEnv
from agents.explore import ExploreConfig, Explorer, RunMap, run_in_turn
from agents.frontiers import disk_cells
from agents.maddpg import (
    CheckpointError,
    TrainLog,
    flushed_denormals,
    load_checkpoint,
    log_episodes,
    note_losses,
    owed_updates,
    resolve_device,
    save_checkpoint,
    soft_update,
)
from agents.networks import Linears
from agents.policies.scorer import Scorer
from agents.scorer_act import kept_choice, needs_decision, rest_of_path, sample_choice, settle_stays, team_reward
from agents.scorer_numpy import MASKED, PARAMS, NumpyScorer, param_shapes
from agents.vector_env import episode_summary
from world.sensor import DEFAULT_RANGE
from world.sim import World, WorldConfig
from world.splits import Episode

CHECKPOINT_FORMAT = "fleet-scorer-checkpoint-v1"
TRAIN_FIELDS = ["episode", "env", "reward", "coverage", "d98", "overlap", "steps", "transitions", "updates",
                "critic_loss", "actor_loss", "eval_coverage", "eval_d98", "eval_cost", "eval_overlap", "eval_short",
                "wall_s"]


def cost_function_prior(sensor_range: int = DEFAULT_RANGE, params: dict | None = None,
                        untuned: bool = False) -> np.ndarray:
    """The cost function's choice as a linear score on the candidate features (higher is better).

    Its cost ``d - w_info * I + w_prox * overlap``, divided by the sensor range R and negated, in the
    features' units: ``-cost/R + w_info * disk(R) / R * info - w_prox / R * overlap``. ``params``: its
    weights (default: the tuned ones, ``agents/policies/tuned.json``, adopted or not, unless ``untuned``;
    else its constructor's). Exact when its radius ``r`` equals the robots' sensor range; otherwise the
    features use R, not r.
    """
    from agents.policies import make_policy

    cf = make_policy("cost_function@untuned" if untuned else "cost_function@tuned", **(params or {}))
    r = float(sensor_range)
    w = np.zeros(N_FEATURES)
    w[FEATURES.index("cost")] = -1.0
    w[FEATURES.index("info")] = cf.w_info * disk_cells(sensor_range) / r
    w[FEATURES.index("overlap")] = -cf.w_prox / r
    return w


class ScorerNet(nn.Module):
    """Scores (B, K) for candidate features (B, K, F) and mask (B, K); the same maths as NumpyScorer.

    With a ``prior`` (one fixed weight per feature) the score is the prior's plus the network's, and
    the score head starts at zero, so the untrained actor chooses as the prior does.
    """

    def __init__(self, n_features: int = N_FEATURES, hidden: int = 64, prior: np.ndarray | None = None) -> None:
        super().__init__()
        shapes = param_shapes(n_features, hidden)
        self.p = nn.ParameterDict()
        for name in PARAMS:  # uniform within 1 / sqrt(fan-in), as torch.nn.Linear
            bound = 0.0 if prior is not None and name.startswith("s2") else 1.0 / math.sqrt(
                n_features if name.startswith("e1") else hidden)
            self.p[name] = nn.Parameter(torch.empty(shapes[name]).uniform_(-bound, bound))
        self.register_buffer("prior", torch.zeros(n_features) if prior is None
                             else torch.as_tensor(np.asarray(prior, np.float32)))  # saved in checkpoints

    def forward(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        p = self.p
        e = torch.relu(torch.relu(features @ p["e1_w"] + p["e1_b"]) @ p["e2_w"] + p["e2_b"])
        q, k, v = e @ p["q_w"], e @ p["k_w"], e @ p["v_w"]
        logits = (q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])).masked_fill(~mask[..., None, :], MASKED)
        h = e + (torch.softmax(logits, dim=-1) @ v) @ p["o_w"] + p["o_b"]
        s = (torch.relu(h @ p["s1_w"] + p["s1_b"]) @ p["s2_w"] + p["s2_b"]).squeeze(-1) + features @ self.prior
        return s.masked_fill(~mask, MASKED)

    def to_numpy(self, meta: dict | None = None) -> NumpyScorer:
        """The actor as plain arrays (what robots run), its prior in the meta."""
        meta = dict(meta or {})
        if bool(self.prior.any()):
            meta["prior"] = [float(w) for w in self.prior.cpu()]
        return NumpyScorer({k: self.p[k].detach().cpu().numpy() for k in PARAMS}, meta)


class ScorerCritics(nn.Module):
    """Q_u(s, a_1..a_n) for every robot u: state (B, S), actions (B, n, F) -> (n, B).

    The first layer reads the state and the actions, in that order, as one input; :meth:`state_part` and
    :meth:`judge` split it into its state rows and its action rows (the same layer), so that the actor
    update, whose gradient reaches the actions only, computes no gradient through the state's rows.
    """

    def __init__(self, n: int, state_dim: int, n_features: int, hidden: tuple[int, ...] = (128, 64)) -> None:
        super().__init__()
        self.n, self.state_dim = n, state_dim
        sizes = [state_dim + n * n_features, *hidden, 1]
        self.layers = nn.ModuleList(Linears(n, a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True))

    def forward(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        x = torch.cat([state, actions.flatten(1)], dim=-1)
        return self._rest(self.layers[0](x.unsqueeze(0).expand(self.n, *x.shape)))

    def state_part(self, state: torch.Tensor) -> torch.Tensor:
        """The first layer's state rows and bias applied to the state (B, S): (n, B, hidden)."""
        first = self.layers[0]
        return torch.baddbmm(first.bias, state.unsqueeze(0).expand(self.n, *state.shape),
                             first.weight[:, :self.state_dim])

    def judge(self, state_part: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q from :meth:`state_part` and per-robot joint actions (n, B, n F) (each robot's own joint action)."""
        return self._rest(state_part + torch.bmm(actions, self.layers[0].weight[:, self.state_dim:]))

    def judge_candidates(self, state_part: torch.Tensor, actions: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        """Q_u with robot u's action each of its candidates, the others' the executed ones: (n, B, K).

        ``actions`` (B, n, F) executed, ``feats`` (B, n, K, F) every robot's candidate features. One first-layer
        product for the executed joint action; robot u's own rows of it swapped for each candidate's.
        """
        n, (b, _, k, f) = self.n, feats.shape
        w = self.layers[0].weight[:, self.state_dim:]  # (n, n F, H): critic u's action rows
        own = w.view(n, n, f, -1)[torch.arange(n), torch.arange(n)]  # (n, F, H): critic u's rows for robot u
        executed = torch.bmm(actions.flatten(1).unsqueeze(0).expand(n, b, n * f), w)  # (n, B, H)
        executed = executed - torch.bmm(actions.transpose(0, 1), own)  # without u's own action
        cand = torch.bmm(feats.transpose(0, 1).reshape(n, b * k, f), own).view(n, b, k, -1)
        x = (state_part + executed).unsqueeze(2) + cand
        return self._rest(x.view(n, b * k, -1)).view(n, b, k)

    def _rest(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers[1:]:
            x = layer(torch.relu(x))
        return x.squeeze(-1)


def soft_choice(scores: torch.Tensor, features: torch.Tensor, temperature: float) -> torch.Tensor:
    """The relaxed action: softmax(scores / T)-weighted candidate features (..., K, F) -> (..., F)."""
    return (torch.softmax(scores / temperature, dim=-1).unsqueeze(-1) * features).sum(-2)


def best_choice(scores: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """The features of each highest-scoring candidate (..., K, F) -> (..., F) (a set without any: row 0, zeros)."""
    idx = scores.argmax(dim=-1)[..., None, None].expand(*scores.shape[:-1], 1, features.shape[-1])
    return features.gather(-2, idx).squeeze(-2)


class Buffer:
    """Transitions in preallocated tensors, oldest overwritten first (fields named in ``shapes``)."""

    def __init__(self, size: int, shapes: dict[str, tuple[int, ...]], device: torch.device) -> None:
        self.size, self.count, self.pos = size, 0, 0
        self.data = {k: torch.zeros((size, *s), dtype=torch.float32, device=device) for k, s in shapes.items()}

    def add(self, rows: dict[str, np.ndarray]) -> None:
        """k transitions: each array's first axis is the transition."""
        k = len(next(iter(rows.values())))
        idx = torch.from_numpy((self.pos + np.arange(k)) % self.size)
        for name, t in self.data.items():
            t[idx.to(t.device)] = torch.as_tensor(np.asarray(rows[name], np.float32)).to(t.device)
        self.pos = int((self.pos + k) % self.size)
        self.count = min(self.count + k, self.size)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        idx = torch.from_numpy(rng.integers(0, self.count, size=batch))
        return {k: t[idx.to(t.device)] for k, t in self.data.items()}


class ScorerTrainer:
    """The shared scorer actor, per-robot centralised critics, their targets, buffer and counters."""

    def __init__(self, cfg: ScorerConfig, n: int, state_dim: int, sensor_range: int = DEFAULT_RANGE) -> None:
        torch.manual_seed(cfg.seed)
        self.cfg, self.n, self.state_dim = cfg, n, state_dim
        self.device = resolve_device(cfg.device)
        self.rng = np.random.default_rng(cfg.seed)
        self.sample_rng = np.random.default_rng([cfg.seed, 1])
        f, k = N_FEATURES, candidate_rows(cfg.k_max, cfg.stay_cost)
        prior = None if cfg.prior == "none" else cost_function_prior(sensor_range,
                                                                       untuned=cfg.prior.endswith("@untuned"))
        self.actor = ScorerNet(f, cfg.scorer_hidden, prior).to(self.device)
        self.critic = ScorerCritics(n, state_dim, f, cfg.hidden).to(self.device)
        self.actor_target = ScorerNet(f, cfg.scorer_hidden, prior).to(self.device)
        self.critic_target = ScorerCritics(n, state_dim, f, cfg.hidden).to(self.device)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.actor_opt = FusedAdam(self.actor.parameters(), lr=cfg.lr_actor)
        self.critic_opt = FusedAdam(self.critic.parameters(), lr=cfg.lr_critic)
        self.buffer = Buffer(cfg.buffer_size, {
            "state": (state_dim,), "feats": (n, k, f), "mask": (n, k), "action": (n, f), "rewards": (n,),
            "next_state": (state_dim,), "next_feats": (n, k, f), "next_mask": (n, k), "done": (),
            "decided": (n,)}, self.device)
        self._eye = torch.eye(n, device=self.device)
        self.episode = self.updates = self.env_steps = 0
        self.update_credit = 0.0
        self.best: tuple[int, float] = (1 << 30, float("inf"))
        self.best_episode = -1
        self._losses: list[dict[str, float]] = []

    PARTS = ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt")

    def choose(self, feats: np.ndarray, mask: np.ndarray, explore: bool) -> np.ndarray:
        """Candidate indices (...,) for candidate sets (..., K, F): argmax, or with ``explore`` a sample
        from softmax(scores / T) (Gumbel-max); a set without candidates gets index 0 (unused)."""
        with torch.no_grad():
            s = self.actor(torch.from_numpy(feats).to(self.device), torch.from_numpy(mask).to(self.device))
            s = s.cpu().numpy().astype(np.float64)
        return sample_choice(s, mask, self.cfg.temperature, self.rng) if explore else np.argmax(s, axis=-1)

    def update(self) -> dict[str, float]:
        """One step of every robot's critic and of the shared actor, then soft target updates."""
        cfg, b = self.cfg, self.buffer.sample(self.cfg.batch_size, self.sample_rng)
        mask, next_mask = b["mask"] > 0.5, b["next_mask"] > 0.5
        expected = cfg.choice_gradient == "expected"
        with torch.no_grad():
            nxt_scores = self.actor_target(b["next_feats"], next_mask)
            nxt = best_choice(nxt_scores, b["next_feats"]) if expected else soft_choice(
                nxt_scores, b["next_feats"], cfg.temperature)
            y = cfg.reward_scale * b["rewards"].T + cfg.gamma * (1.0 - b["done"]) * self.critic_target(
                b["next_state"], nxt)
        critic_loss = ((self.critic(b["state"], b["action"]) - y) ** 2).mean(dim=1)
        self.critic_opt.zero_grad()
        critic_loss.sum().backward()
        self.critic_opt.step()

        scores = self.actor(b["feats"], mask)  # (B, n, K)
        for p in self.critic.parameters():
            p.requires_grad_(False)
        with torch.no_grad():
            state_part = self.critic.state_part(b["state"])
        if expected:  # sum_k pi_u(k) Q_u(s, candidate k, the others' executed actions): real actions only
            probs = torch.softmax(scores / cfg.temperature, dim=-1).transpose(0, 1)  # (n, B, K)
            with torch.no_grad():
                q = self.critic.judge_candidates(state_part, b["action"], b["feats"])
            value = (probs * q).sum(-1)
        else:
            mine = soft_choice(scores, b["feats"], cfg.temperature)  # (B, n, F)
            eye = self._eye[:, None, :, None]  # robot u's critic: u's action relaxed, the others' executed
            joint = b["action"].unsqueeze(0) * (1.0 - eye) + mine.unsqueeze(0) * eye  # (n, B, n, F)
            value = self.critic.judge(state_part, joint.flatten(2))
        weight = b["decided"].T  # (n, B): robot u's actor learns where u chose (every state with decide="step")
        actor_loss = -(value * weight).sum(dim=1) / weight.sum(dim=1).clamp(min=1.0)
        self.actor_opt.zero_grad()
        actor_loss.sum().backward()
        self.actor_opt.step()
        for p in self.critic.parameters():
            p.requires_grad_(True)
        soft_update(self.critic_target, self.critic, cfg.tau)
        soft_update(self.actor_target, self.actor, cfg.tau)
        self.updates += 1
        return {"critic_loss": float(critic_loss.detach().mean()), "actor_loss": float(actor_loss.detach().mean())}

    def numpy_actor(self, meta: dict | None = None) -> NumpyScorer:
        return self.actor.to_numpy(meta)

    def checkpoint(self, path: Path) -> Path:
        """Networks, optimizers, counters and RNG states (read back with ``weights_only``)."""
        blob = {"format": CHECKPOINT_FORMAT, "config": json.dumps(asdict(self.cfg)), "n": self.n,
                "counters": [self.episode, self.updates, self.env_steps, self.best_episode],
                "best": list(self.best), "update_credit": self.update_credit,
                "numpy_rng": json.dumps(self.rng.bit_generator.state),
                "sample_rng": json.dumps(self.sample_rng.bit_generator.state), "torch_rng": torch.get_rng_state(),
                "nets": {k: getattr(self, k).state_dict() for k in self.PARTS}}
        return save_checkpoint(blob, path)

    def restore(self, path: Path) -> None:
        """Load a :meth:`checkpoint` (never unpickling arbitrary objects)."""
        blob = load_checkpoint(path, CHECKPOINT_FORMAT)
        if blob["n"] != self.n:
            raise CheckpointError(f"{path}: holds {blob['n']} robots, this run has {self.n}")
        try:
            for k in self.PARTS:
                getattr(self, k).load_state_dict(blob["nets"][k])
        except (RuntimeError, KeyError, ValueError) as exc:
            raise CheckpointError(f"{path}: networks do not fit this run ({exc})") from None
        self.episode, self.updates, self.env_steps, self.best_episode = (int(x) for x in blob["counters"])
        self.best = (int(blob["best"][0]), float(blob["best"][1]))
        self.update_credit = float(blob["update_credit"])
        self.rng.bit_generator.state = json.loads(blob["numpy_rng"])
        self.sample_rng.bit_generator.state = json.loads(blob["sample_rng"])
        torch.set_rng_state(blob["torch_rng"])


class Slot:
    """One environment in training: its current candidate sets, the goals its robots claimed and their paths.

    ``cfg`` says when robots re-decide and which reward they learn from (:class:`ScorerConfig`'s
    ``decide``, ``reward``; default: every step, the environment's reward).
    """

    def __init__(self, env: ExplorationEnv, k_max: int, seed: int | None = None,
                 cfg: ScorerConfig | None = None) -> None:
        self.env, self.k_max = env, k_max
        self.cfg = cfg or ScorerConfig(k_max=k_max)
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        self.env.reset(seed=seed)
        n = self.env.config.n_robots
        self.claimed: list[tuple[int, int] | None] = [None] * n
        self.paths: list[np.ndarray | None] = [None] * n  # what is left of each robot's path, pose first
        self.returns = np.zeros(n)
        self.cands = self.observe()

    def observe(self) -> list[Candidates]:
        """Every robot's candidates: its own map and pose, the teammates' poses and claimed goals."""
        w, cfg = self.env.world, self.env.config
        out = []
        for u in range(w.n):
            mates = [w.poses[v] for v in range(w.n) if v != u]
            claimed = [g for v, g in enumerate(self.claimed) if v != u and g is not None]
            out.append(observe(w.local_map(u), w.poses[u], mates, claimed, cfg.min_frontier, self.k_max,
                               cfg.sensor_range, self.cfg.stay_cost))
        return out

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.stack([c.features for c in self.cands]), np.stack([c.mask for c in self.cands])

    def deciding(self) -> np.ndarray:
        """(n,) True for the robots that choose a goal this step (all of them with ``decide="step"``)."""
        w = self.env.world
        if self.cfg.decide == "step":
            return np.ones(w.n, bool)
        return np.array([needs_decision(p, w.local_map(u), self.claimed[u]) for u, p in enumerate(self.paths)])

    def kept_action(self, u: int) -> np.ndarray:
        """A robot that keeps its goal: the features of the candidate whose goal is nearest to it."""
        c = self.cands[u]
        k = kept_choice(c, self.claimed[u])
        return c.features[k] if k >= 0 else np.zeros(c.features.shape[-1], np.float32)

    def step(self, choice: np.ndarray) -> tuple[dict, dict | None]:
        """Every robot drives toward its goal (chosen now if it decides); the transition's arrays and a
        summary if the episode ended."""
        env, w, cfg = self.env, self.env.world, self.cfg
        feats, mask = self.arrays()
        state = env.state()
        decided = self.deciding()
        action = np.zeros((w.n, feats.shape[-1]), np.float32)
        choice = np.asarray(choice, int)
        chose = [bool(decided[u] and c.mask[choice[u]]) for u, c in enumerate(self.cands)]
        stay = [chose[u] and c.is_stay(int(choice[u])) for u, c in enumerate(self.cands)]
        stands = settle_stays(stay, [chose[u] or self.claimed[u] is not None for u in range(w.n)],
                              [g is not None for g in self.claimed])
        for u, c in enumerate(self.cands):
            k = 0 if stay[u] and not stands[u] else int(choice[u])  # a stay that does not stand: the nearest
            if not decided[u]:
                action[u] = self.kept_action(u)
            elif stay[u] and stands[u]:
                self.paths[u], self.claimed[u], action[u] = None, None, c.features[k]
            elif c.mask[k]:
                self.paths[u] = c.paths[k]
                action[u] = c.features[k]
                self.claimed[u] = (int(c.goals[k, 0]), int(c.goals[k, 1]))
            else:
                self.paths[u] = None
        cov0, dist0 = w.coverage, w.metrics.distance.copy()
        _, rew, term, trunc, _ = env.advance(list(self.paths))
        if cfg.reward == "team":
            rewards = np.full(w.n, team_reward(float((w.metrics.distance - dist0).sum()), w.n, env.config.max_moves,
                                               cov0, w.coverage, cfg.gamma, cfg.progress_weight), np.float32)
        else:
            rewards = np.array([rew[a] for a in env.possible_agents], np.float32)
        self.paths = [None if p is None else rest_of_path(p, w.poses[u]) for u, p in enumerate(self.paths)]
        done, ended = any(term.values()), any(term.values()) or any(trunc.values())
        self.returns += rewards
        next_state = env.state()
        self.cands = self.observe()
        nf, nm = self.arrays()
        row = {"state": state, "feats": feats, "mask": mask, "action": action, "rewards": rewards,
               "next_state": next_state, "next_feats": nf, "next_mask": nm, "done": np.float32(done),
               "decided": decided.astype(np.float32)}
        summary = episode_summary(env, self.returns) if ended else None
        if ended:
            self.reset()
        return row, summary


def step_slots(trainer: ScorerTrainer, slots: list[Slot], learn: bool) -> list[dict]:
    """One step of every environment (one batched actor call), its updates; the episodes that ended."""
    feats, mask = (np.stack(x) for x in zip(*(s.arrays() for s in slots), strict=True))
    choice = trainer.choose(feats, mask, explore=learn)
    rows, finished = [], []
    for e, slot in enumerate(slots):
        row, summary = slot.step(choice[e])
        rows.append(row)
        if summary is not None:
            finished.append({"env": e, **summary})
    if learn:
        trainer.buffer.add({k: np.stack([r[k] for r in rows]) for k in rows[0]})
        trainer.env_steps += len(slots)
        if trainer.buffer.count >= trainer.cfg.batch_size:
            trainer.update_credit += len(slots) * trainer.cfg.utd
            trainer._losses.extend(trainer.update() for _ in range(owed_updates(trainer)))
    note_losses(finished, trainer._losses)
    return finished


def scorer_meta(env: ExplorationEnv, trainer: ScorerTrainer) -> dict:
    """What a robot running the exported scorer needs to know, and where it came from."""
    meta = {"algo": "scorer", "k_max": trainer.cfg.k_max, "sensor_range": env.config.sensor_range,
            "min_frontier": env.config.min_frontier, "episode": trainer.episode}
    if trainer.cfg.stay_cost > 0:
        meta["stay_cost"] = trainer.cfg.stay_cost
    return meta


def team_cost(result: dict) -> float:
    """What a run cost the team, as the protocol counts D98: its D98, or its whole distance when it never
    got there (on many maps free cells that no path reaches keep the coverage below 98%)."""
    return float(result["d98"] if result["d98"] is not None else result["distance"])


def deployed_run(env: ExplorationEnv, actor: NumpyScorer, seed: int) -> dict:
    """One run of the scorer as robots run it (:class:`Scorer` in an :class:`Explorer`), ``env.reset(seed)``'s draw,
    to the target coverage (only :func:`~agents.explore.default_max_steps` as a safety net: the training
    episodes' step limit stops big maps short of 98%, and then every evaluation ties and none is selected)."""
    cfg = env.config
    truth, starts = env.draw(np.random.default_rng(seed))
    world = World(truth, starts, WorldConfig(cfg.sensor_range, 1))
    policies = [Scorer(cfg.min_frontier, actor, robot=u) for u in range(len(starts))]
    return Explorer(world, policies, ExploreConfig(target_coverage=cfg.target_coverage)).run().metrics


def held_out_run(ep: Episode, actor: NumpyScorer, min_frontier: int) -> dict:
    """One held-out episode run as the protocol runs it (``fleet.generalization.run_episode``'s world and budget)."""
    policies = [Scorer(min_frontier, actor, robot=u) for u in range(ep.robots)]
    return Explorer(World(ep.truth, list(ep.starts)), policies).run().metrics


def evaluate_and_save(trainer: ScorerTrainer, eval_env: ExplorationEnv, out: Path,
                      held_out: list[Episode] | None = None, run_map: RunMap = run_in_turn) -> dict:
    """Deployed noise-free runs on fixed seeds of ``eval_env`` (or on the ``held_out`` episodes, when given),
    spread by ``run_map``; checkpoint, export (the best so far also to ``out/best``)."""
    meta = scorer_meta(eval_env, trainer)
    actor = trainer.numpy_actor(meta)
    if held_out:
        runs = run_map(lambda i: held_out_run(held_out[i], actor, eval_env.config.min_frontier), len(held_out))
    else:
        runs = run_map(lambda i: deployed_run(eval_env, actor, 10_000 + i), trainer.cfg.eval_episodes)
    d98 = [r["d98"] for r in runs if r["d98"] is not None]
    figures = {"eval_coverage": float(np.mean([r["coverage"] for r in runs])),
               "eval_d98": float(np.mean(d98)) if d98 else None,
               "eval_cost": float(np.mean([team_cost(r) for r in runs])),
               "eval_overlap": float(np.mean([r["overlap"] for r in runs])),
               "eval_short": sum(r["d98"] is None for r in runs)}
    score = (0, figures["eval_cost"])  # the trainer keeps (runs short, D98) pairs; here the short ones count too
    if score < trainer.best:
        trainer.best, trainer.best_episode = score, trainer.episode
        where = f"{len(held_out)} held-out episodes" if held_out else f"{len(runs)} evaluation runs"
        trainer.numpy_actor({**meta, "selected_by": f"least mean D98 of {where}, a run short of 98% counting "
                             f"its whole distance: {score[1]:.1f}"}).save(out / "best" / "scorer.npz")
    trainer.checkpoint(out / "checkpoint.pt")
    actor.save(out / "scorer.npz")
    return figures


def start(cfg: ScorerConfig, env: ExplorationEnv, out: Path, resume: Path | None,
          fields: list[str]) -> tuple[ScorerTrainer, TrainLog]:
    """A trainer (restored from ``resume`` if given) and its ``out/train.csv`` log with ``fields``."""
    torch.set_num_threads(cfg.torch_threads)
    out.mkdir(parents=True, exist_ok=True)
    trainer = ScorerTrainer(cfg, env.config.n_robots, env.state_dim, env.config.sensor_range)
    if resume is not None:
        trainer.restore(resume)
    return trainer, TrainLog(out / "train.csv", fields, append=resume is not None)


def train(cfg: ScorerConfig, env: ExplorationEnv, eval_env: ExplorationEnv, out: Path, *,
          resume: Path | None = None, progress: Callable[[int, dict], None] | None = None,
          held_out: list[Episode] | None = None, run_map: RunMap = run_in_turn) -> ScorerTrainer:
    """Train ``cfg.episodes`` episodes; ``train.csv``, ``checkpoint.pt``, ``scorer.npz`` (and ``best/``) in ``out``;
    ``run_map`` spreads each evaluation's runs (the same results however)."""
    trainer, log = start(cfg, env, out, resume, TRAIN_FIELDS)
    envs = [env] + [ExplorationEnv(env.maps, env.config, seed=[cfg.seed, e]) for e in range(1, cfg.envs)]
    slots = [Slot(e, cfg.k_max, cfg=cfg) for e in envs]
    with flushed_denormals():
        log_episodes(trainer, lambda: step_slots(trainer, slots, learn=True),
                     lambda: evaluate_and_save(trainer, eval_env, out, held_out, run_map), log, progress,
                     time.perf_counter())
    return trainer

