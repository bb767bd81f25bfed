"""MADDPG for multi-robot exploration (the seed paper's Algorithm 1), and the DDPG baseline.

Read top to bottom: the hyperparameters (:class:`Config`, the paper's values as
defaults), the replay buffer, one learner per robot, the update, the training loop.

- MADDPG (CTDE): per robot an actor pi_u(o_u) and a centralized critic
  Q_u(s, a_1..a_U) that sees the global state and every action, during training only.
- DDPG: the same actors, but each critic sees only its own observation and action
  (no information exchange between robots).

Target networks are soft-updated exactly as Algorithm 1 writes it,
``theta' = tau * theta + (1 - tau) * theta'`` with tau = 0.6. Exploration noise is
Gaussian: ``a + noise_rate * pi * N(0, 1)``, wrapped to [-pi, pi] (noise_rate
scales the action range, as in the common MADDPG implementation the paper builds on).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from agents.actor_numpy import NumpyActor
from agents.env import ExplorationEnv
from agents.explore import ExploreConfig, Explorer
from agents.networks import Actor, Critic
from agents.policies.learned import Learned
from world.sim import World, WorldConfig

CHECKPOINT_FORMAT = "fleet-maddpg-checkpoint-v1"


@dataclass
class Config:
    """Training hyperparameters; defaults are the paper's (Section IV-C)."""

    algo: str = "maddpg"  # or "ddpg"
    episodes: int = 1000
    lr_actor: float = 5e-5
    lr_critic: float = 5e-5
    gamma: float = 0.95
    tau: float = 0.6
    noise_rate: float = 0.1
    buffer_size: int = 3000
    batch_size: int = 50
    eval_every: int = 10
    eval_episodes: int = 5  # per evaluation; with fixed starts the evaluation jitters them (see fleet train)
    hidden: tuple[int, ...] = (128, 64)
    seed: int = 0
    torch_threads: int = 1

    def __post_init__(self) -> None:
        if self.algo not in ("maddpg", "ddpg"):
            raise ValueError(f"algo must be maddpg or ddpg, got {self.algo!r}")
        self.hidden = tuple(self.hidden)


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded; the message says why."""


class ReplayBuffer:
    """Transitions (o, s, a, r, o', s', done) in preallocated arrays, oldest overwritten first."""

    def __init__(self, size: int, n: int, obs_dim: int, state_dim: int) -> None:
        self.size, self.n, self.count, self.pos = size, n, 0, 0
        self.obs = np.zeros((size, n, obs_dim), np.float32)
        self.next_obs = np.zeros_like(self.obs)
        self.state = np.zeros((size, state_dim), np.float32)
        self.next_state = np.zeros_like(self.state)
        self.actions = np.zeros((size, n), np.float32)
        self.rewards = np.zeros((size, n), np.float32)
        self.done = np.zeros(size, np.float32)

    def add(self, obs, state, actions, rewards, next_obs, next_state, done) -> None:
        i = self.pos
        self.obs[i], self.state[i], self.actions[i], self.rewards[i] = obs, state, actions, rewards
        self.next_obs[i], self.next_state[i], self.done[i] = next_obs, next_state, done
        self.pos = (i + 1) % self.size
        self.count = min(self.count + 1, self.size)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, self.count, size=batch)
        return {k: torch.from_numpy(getattr(self, k)[idx])
                for k in ("obs", "state", "actions", "rewards", "next_obs", "next_state", "done")}


@dataclass
class Learner:
    """One robot's actor, critic, their targets and optimizers."""

    actor: Actor
    critic: Critic
    actor_target: Actor
    critic_target: Critic
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer


def make_learner(cfg: Config, obs_dim: int, critic_in: int, critic_act: int) -> Learner:
    actor, critic = Actor(obs_dim, cfg.hidden), Critic(critic_in, critic_act, cfg.hidden)
    actor_t, critic_t = Actor(obs_dim, cfg.hidden), Critic(critic_in, critic_act, cfg.hidden)
    actor_t.load_state_dict(actor.state_dict())
    critic_t.load_state_dict(critic.state_dict())
    # fused: one C++ kernel per step for all parameters (a training step 27% faster than foreach here,
    # which was 3x faster than the default per-parameter loop).
    return Learner(actor, critic, actor_t, critic_t,
                   torch.optim.Adam(actor.parameters(), lr=cfg.lr_actor, fused=True),
                   torch.optim.Adam(critic.parameters(), lr=cfg.lr_critic, fused=True))


def soft_update(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    """theta' = tau * theta + (1 - tau) * theta' (Algorithm 1, lines 31-32)."""
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters(), strict=True):
            t.mul_(1.0 - tau).add_(s, alpha=tau)


def wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


@dataclass
class Trainer:
    """MADDPG or DDPG learners for the robots of one environment."""

    cfg: Config
    n: int
    obs_dim: int
    state_dim: int
    learners: list[Learner] = field(init=False)
    buffer: ReplayBuffer = field(init=False)
    episode: int = 0
    updates: int = 0
    env_steps: int = 0
    best: tuple[int, float] = (1 << 30, float("inf"))  # selection_score of the best evaluation so far
    best_episode: int = -1

    def __post_init__(self) -> None:
        torch.manual_seed(self.cfg.seed)
        self.rng = np.random.default_rng(self.cfg.seed)
        centralized = self.cfg.algo == "maddpg"
        critic_in = self.state_dim if centralized else self.obs_dim
        critic_act = self.n if centralized else 1
        self.learners = [make_learner(self.cfg, self.obs_dim, critic_in, critic_act) for _ in range(self.n)]
        self.buffer = ReplayBuffer(self.cfg.buffer_size, self.n, self.obs_dim, self.state_dim)

    # ------------------------------------------------------------- acting

    def act(self, obs: np.ndarray, explore: bool) -> np.ndarray:
        """Actions (n,) for observations (n, obs_dim); with ``explore``, Gaussian noise added."""
        with torch.no_grad():
            x = torch.from_numpy(np.asarray(obs, np.float32))
            a = np.array([float(ln.actor(x[u : u + 1])[0, 0]) for u, ln in enumerate(self.learners)])
        if explore:
            a = wrap(a + self.cfg.noise_rate * np.pi * self.rng.standard_normal(self.n))
        return a.astype(np.float32)

    # ------------------------------------------------------------- learning

    def critic_input(self, b: dict[str, torch.Tensor], u: int, nxt: bool) -> torch.Tensor:
        if self.cfg.algo == "maddpg":
            return b["next_state" if nxt else "state"]
        return b["next_obs" if nxt else "obs"][:, u]

    def update(self) -> dict[str, float]:
        """One gradient step of every robot's critic (Eq. 4) and actor (Eq. 5), then soft updates."""
        cfg = self.cfg
        b = self.buffer.sample(cfg.batch_size, self.rng)
        with torch.no_grad():
            next_actions = torch.cat([ln.actor_target(b["next_obs"][:, u]) for u, ln in enumerate(self.learners)], 1)
        stats = {"critic_loss": 0.0, "actor_loss": 0.0}
        for u, ln in enumerate(self.learners):
            own = slice(u, u + 1)
            with torch.no_grad():
                a_next = next_actions if cfg.algo == "maddpg" else next_actions[:, own]
                y = b["rewards"][:, u] + cfg.gamma * (1.0 - b["done"]) * ln.critic_target(self.critic_input(b, u, True),
                                                                                          a_next)
            a_now = b["actions"] if cfg.algo == "maddpg" else b["actions"][:, own]
            critic_loss = F.mse_loss(ln.critic(self.critic_input(b, u, False), a_now), y)
            ln.critic_opt.zero_grad()
            critic_loss.backward()
            ln.critic_opt.step()

            mine = ln.actor(b["obs"][:, u])
            if cfg.algo == "maddpg":
                joint = b["actions"].clone()
                joint[:, own] = mine
            else:
                joint = mine
            actor_loss = -ln.critic(self.critic_input(b, u, False), joint).mean()
            ln.actor_opt.zero_grad()
            actor_loss.backward()
            ln.actor_opt.step()
            stats["critic_loss"] += critic_loss.item() / self.n
            stats["actor_loss"] += actor_loss.item() / self.n
        for ln in self.learners:
            soft_update(ln.critic_target, ln.critic, cfg.tau)
            soft_update(ln.actor_target, ln.actor, cfg.tau)
        self.updates += 1
        return stats

    # ------------------------------------------------------------- episodes

    def run_episode(self, env: ExplorationEnv, learn: bool, seed: int | None = None) -> dict:
        obs_d, _ = env.reset(seed=seed)
        agents = env.possible_agents
        obs = np.stack([obs_d[a] for a in agents])
        state = env.state()
        total = np.zeros(self.n)
        losses: list[dict[str, float]] = []
        done = False
        while not done:
            actions = self.act(obs, explore=learn)
            next_d, rew, term, trunc, _ = env.step({a: actions[u : u + 1] for u, a in enumerate(agents)})
            next_obs = np.stack([next_d[a] for a in agents])
            next_state = env.state()
            r = np.array([rew[a] for a in agents], dtype=np.float32)
            terminated = any(term.values())
            done = terminated or any(trunc.values())
            total += r
            if learn:
                self.buffer.add(obs, state, actions, r, next_obs, next_state, float(terminated))
                self.env_steps += 1
                if self.buffer.count >= self.cfg.batch_size:
                    losses.append(self.update())
            obs, state = next_obs, next_state
        m = env.world.metrics.summary()
        return {"reward": float(total.mean()), "rewards": total.tolist(), "steps": env.steps,
                "coverage": m["coverage"], "d90": m["d90"], "d98": m["d98"], "overlap": m["overlap"],
                "critic_loss": float(np.mean([x["critic_loss"] for x in losses])) if losses else None,
                "actor_loss": float(np.mean([x["actor_loss"] for x in losses])) if losses else None}

    def evaluate(self, env: ExplorationEnv) -> dict:
        """Noise-free evaluation on ``eval_episodes`` fixed seeds.

        The reward comes from environment episodes (the learning curve); coverage, D98 and
        overlap from running the same starts as ``fleet eval`` runs a shipped actor
        (:func:`deployed_run`), so the best evaluation is picked by what Table I measures.
        """
        seeds = [10_000 + i for i in range(self.cfg.eval_episodes)]
        rewards = [self.run_episode(env, learn=False, seed=s)["reward"] for s in seeds]
        actors = [ln.actor.to_numpy(actor_meta(env)) for ln in self.learners]
        runs = [deployed_run(env, actors, s) for s in seeds]
        return {"eval_reward": float(np.mean(rewards)), "eval_reward_std": float(np.std(rewards)),
                "eval_coverage": float(np.mean([r["coverage"] for r in runs])),
                "eval_d98": _mean_or_none([r["d98"] for r in runs]),
                "eval_overlap": float(np.mean([r["overlap"] for r in runs])),
                "eval_short": sum(r["d98"] is None for r in runs)}

    # ------------------------------------------------------------- persistence

    def checkpoint(self, path: Path) -> Path:
        """Everything needed to resume: networks, optimizers, counters, RNG states."""
        blob = {"format": CHECKPOINT_FORMAT, "config": json.dumps(asdict(self.cfg)),
                "counters": {"episode": self.episode, "updates": self.updates, "env_steps": self.env_steps,
                             "best": list(self.best), "best_episode": self.best_episode},
                "numpy_rng": json.dumps(self.rng.bit_generator.state), "torch_rng": torch.get_rng_state(),
                "learners": [{k: getattr(ln, k).state_dict() for k in
                              ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt")}
                             for ln in self.learners]}
        tmp = path.with_name(path.name + ".tmp")
        torch.save(blob, tmp)
        tmp.replace(path)
        return path

    def restore(self, path: Path) -> None:
        """Load a checkpoint (never unpickling arbitrary objects: ``weights_only``)."""
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise CheckpointError(f"{path}: file not found") from None
        except Exception as exc:  # torch raises many types for truncated or foreign files
            raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
        if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(f"{path}: not a {CHECKPOINT_FORMAT} file")
        saved = json.loads(blob["config"])
        if saved["algo"] != self.cfg.algo or tuple(saved["hidden"]) != self.cfg.hidden:
            raise CheckpointError(f"{path}: made for algo {saved['algo']} hidden {saved['hidden']}, "
                                  f"not {self.cfg.algo} {self.cfg.hidden}")
        if len(blob["learners"]) != self.n:
            raise CheckpointError(f"{path}: holds {len(blob['learners'])} robots, this run has {self.n}")
        try:
            for ln, states in zip(self.learners, blob["learners"], strict=True):
                for k, sd in states.items():
                    getattr(ln, k).load_state_dict(sd)
        except (RuntimeError, KeyError, ValueError) as exc:
            raise CheckpointError(f"{path}: networks do not fit this run ({exc})") from None
        c = blob["counters"]
        self.episode, self.updates, self.env_steps = int(c["episode"]), int(c["updates"]), int(c["env_steps"])
        if "best" in c:  # checkpoints written before best-checkpoint selection have none
            self.best, self.best_episode = (int(c["best"][0]), float(c["best"][1])), int(c["best_episode"])
        self.rng.bit_generator.state = json.loads(blob["numpy_rng"])
        torch.set_rng_state(blob["torch_rng"])


def deployed_run(env: ExplorationEnv, actors: list[NumpyActor], seed: int) -> dict:
    """One run of ``actors`` as a robot runs them (:class:`~agents.policies.learned.Learned` in an
    :class:`~agents.explore.Explorer`): the map and starts of ``env.reset(seed)``, its move budget.

    A robot re-decides on reaching its goal or losing it as a frontier, not every
    ``max_moves`` cells as in a training step, so only this run shows what ``fleet eval`` will.
    """
    cfg = env.config
    truth, starts = env.draw(np.random.default_rng(seed))
    world = World(truth, starts, WorldConfig(cfg.sensor_range, 1))
    policies = [Learned(cfg.min_frontier, actor, robot=u) for u, actor in enumerate(actors)]
    budget = ExploreConfig(target_coverage=cfg.target_coverage, max_steps=cfg.max_steps * cfg.max_moves)
    return Explorer(world, policies, budget).run().metrics


def _mean_or_none(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


TRAIN_FIELDS = ["episode", "reward", "coverage", "d98", "overlap", "steps", "critic_loss", "actor_loss",
                "eval_reward", "eval_reward_std", "eval_coverage", "eval_d98", "eval_overlap", "wall_s"]


class TrainLog:
    """``train.csv``: one row per episode (a resumed run appends to the existing log)."""

    def __init__(self, path: Path, fields: list[str], append: bool) -> None:
        self.path, self.fields = path, fields
        if not append or not path.exists():
            path.write_text(",".join(fields) + "\n")

    def write(self, row: dict) -> None:
        with self.path.open("a") as f:
            f.write(",".join("" if row.get(k) is None else f"{row[k]}" for k in self.fields) + "\n")


def selection_score(figures: dict) -> tuple[int, float]:
    """How good an evaluation is, smaller better: evaluation runs short of 98%, then their mean D98."""
    return int(figures["eval_short"]), figures["eval_d98"] if figures["eval_d98"] is not None else float("inf")


def evaluate_and_save(trainer: Trainer, eval_env: ExplorationEnv, out: Path) -> dict:
    """The periodic work: evaluate without noise, checkpoint, export the actors; the evaluation figures.

    The actors of the best evaluation so far (:func:`selection_score`) are also kept in
    ``out/best``: exports ten episodes apart can differ by a quarter in D98, so the last one
    is not necessarily the one to use.
    """
    figures = trainer.evaluate(eval_env)
    score = selection_score(figures)
    if score < trainer.best:
        trainer.best, trainer.best_episode = score, trainer.episode
        export_actors(trainer, out / "best", {**actor_meta(eval_env), "selected_by": "fewest evaluation runs "
                                              f"short of 98%, then mean D98: {score[0]}, {score[1]:.1f}"})
    trainer.checkpoint(out / "checkpoint.pt")
    export_actors(trainer, out, actor_meta(eval_env))
    return figures


def train(cfg: Config, env: ExplorationEnv, eval_env: ExplorationEnv, out: Path, *, resume: Path | None = None,
          progress: Callable[[int, dict], None] | None = None) -> Trainer:
    """Train for ``cfg.episodes`` episodes; log ``train.csv``, checkpoint and export actors in ``out``."""
    torch.set_num_threads(cfg.torch_threads)
    out.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(cfg, len(env.possible_agents), env.obs_dim, env.state_dim)
    if resume is not None:
        trainer.restore(resume)
    log = TrainLog(out / "train.csv", TRAIN_FIELDS, append=resume is not None)
    t0 = time.perf_counter()
    while trainer.episode < cfg.episodes:
        row = trainer.run_episode(env, learn=True)
        trainer.episode += 1
        if trainer.episode % cfg.eval_every == 0 or trainer.episode == cfg.episodes:
            row.update(evaluate_and_save(trainer, eval_env, out))
        row["episode"], row["wall_s"] = trainer.episode, time.perf_counter() - t0
        log.write(row)
        if progress is not None:
            progress(trainer.episode, row)
    return trainer


def actor_meta(env: ExplorationEnv) -> dict:
    """What a robot running an exported actor needs to know of the environment it was trained in."""
    return {"obs_size": env.config.obs_size, "direction_weight": env.config.direction_weight,
            "info_weight": env.config.info_weight}


def export_actors(trainer: Trainer, out: Path, extra: dict | None = None) -> list[Path]:
    """Each robot's actor as ``actor_<u>.npz`` (plain arrays; see :mod:`agents.actor_numpy`)."""
    paths = []
    for u, ln in enumerate(trainer.learners):
        meta = {"algo": trainer.cfg.algo, "robot": u, "obs_dim": trainer.obs_dim, "episode": trainer.episode,
                **(extra or {})}
        paths.append(ln.actor.to_numpy(meta).save(out / f"actor_{u}.npz"))
    return paths
