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

import contextlib
import json
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from agents.actor_numpy import NumpyActor
from agents.adam import FusedAdam
from agents.config import Config
from agents.env import ExplorationEnv
from agents.explore import ExploreConfig, Explorer, RunMap, run_in_turn
from agents.networks import Actors, Critics
from agents.policies.learned import Learned
from agents.vector_env import VectorEnv
from world.sim import World, WorldConfig

SWITCH_INTERVAL_S = 0.0005  # CPython's thread switch interval while the learner thread runs beside the environments
CHECKPOINT_FORMAT = "fleet-maddpg-checkpoint-v2"  # v2: every robot's networks in one module


def resolve_device(name: str) -> torch.device:
    """``auto``: cuda when a GPU is present, else cpu; ``cuda`` without a GPU is an error."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda: no CUDA device is available (torch.cuda.is_available() is False)")
    return torch.device(name)


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded; the message says why."""


FIELDS = ("obs", "state", "actions", "rewards", "next_obs", "next_state", "done")


class ReplayBuffer:
    """Transitions (o, s, a, r, o', s', done) in preallocated tensors on the training device, oldest
    overwritten first; written in blocks of transitions, sampled without a host-side copy."""

    def __init__(self, size: int, n: int, obs_dim: int, state_dim: int, device: torch.device | None = None,
                 data: dict[str, torch.Tensor] | None = None) -> None:
        """``data``: tensors to hold the transitions (a learner process's shared memory); None allocates them."""
        self.size, self.n, self.count, self.pos = size, n, 0, 0
        dev = device or torch.device("cpu")
        shapes = {"obs": (n, obs_dim), "state": (state_dim,), "actions": (n,), "rewards": (n,),
                  "next_obs": (n, obs_dim), "next_state": (state_dim,), "done": ()}
        if data is not None:
            got = {k: tuple(t.shape) for k, t in data.items()}
            if got != {k: (size, *shape) for k, shape in shapes.items()}:
                raise ValueError(f"replay buffer tensors of shapes {got} do not fit {size} transitions of {shapes}")
            self.data = data
        else:
            self.data = {k: torch.zeros((size, *shape), dtype=torch.float32, device=dev) for k, shape in shapes.items()}

    def add(self, obs, state, actions, rewards, next_obs, next_state, done) -> None:
        """One transition."""
        self.add_block(*(np.asarray(x, np.float32)[None] for x in (obs, state, actions, rewards, next_obs,
                                                                     next_state, done)))

    def add_block(self, *block: np.ndarray) -> None:
        """k transitions at once: each array's first axis is the transition (in ``FIELDS`` order)."""
        k = len(block[0])
        dev = self.data["obs"].device
        rows = torch.from_numpy((self.pos + np.arange(k)) % self.size).to(dev)
        for name, values in zip(FIELDS, block, strict=True):
            self.data[name][rows] = torch.as_tensor(np.asarray(values, np.float32)).to(dev)
        self.pos = int((self.pos + k) % self.size)
        self.count = min(self.count + k, self.size)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """``batch`` transitions drawn uniformly with replacement (``index_select``: 5x faster than indexing)."""
        idx = torch.from_numpy(rng.integers(0, self.count, size=batch)).to(self.data["obs"].device)
        return {k: t.index_select(0, idx) for k, t in self.data.items()}


@dataclass
class Networks:
    """Every robot's actor, critic, their targets and optimizers (one module each, robot axis first)."""

    actor: Actors
    critic: Critics
    actor_target: Actors
    critic_target: Critics
    actor_opt: FusedAdam
    critic_opt: FusedAdam

    PARTS = ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt")


def make_networks(cfg: Config, n: int, obs_dim: int, critic_in: int, critic_act: int,
                  device: torch.device) -> Networks:
    actor, critic = Actors(n, obs_dim, cfg.hidden).to(device), Critics(n, critic_in, critic_act, cfg.hidden).to(device)
    actor_t = Actors(n, obs_dim, cfg.hidden).to(device)
    critic_t = Critics(n, critic_in, critic_act, cfg.hidden).to(device)
    actor_t.load_state_dict(actor.state_dict())
    critic_t.load_state_dict(critic.state_dict())
    return Networks(actor, critic, actor_t, critic_t, FusedAdam(actor.parameters(), lr=cfg.lr_actor),
                    FusedAdam(critic.parameters(), lr=cfg.lr_critic))


def soft_update(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    """theta' = tau * theta + (1 - tau) * theta' (Algorithm 1, lines 31-32), every tensor in one call (each call
    from the learner thread waits for the GIL)."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


def _nothing() -> None:
    pass


def wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


class UpdateRunner(Protocol):
    """Runs a :class:`Trainer`'s gradient updates elsewhere than its own threads (``fleet.learner`` runs them in
    a child process, away from the GIL the environments hold). Made for one trainer: the updates read the
    transitions in ``trainer.buffer``, and leave their actor weights in ``trainer.nets.actor``."""

    def start(self, k: int) -> None:
        """Begin ``k`` updates on the transitions stored so far (the trainer stores none until :meth:`finish`)."""

    def finish(self) -> list[dict[str, float]]:
        """Wait for the updates begun: their losses; ``trainer.nets.actor`` then holds the weights they made."""

    def pull(self) -> None:
        """Give the trainer the learner's state (:meth:`Trainer.learner_state`), to checkpoint it."""

    def close(self) -> None:
        """Stop the learner."""


@dataclass
class Trainer:
    """MADDPG or DDPG learners for the robots of one environment.

    With a ``runner`` (:class:`UpdateRunner`), the updates run there and this trainer acts, evaluates and
    checkpoints; without, they run here (on a second thread with ``cfg.overlap``).
    """

    cfg: Config
    n: int
    obs_dim: int
    state_dim: int
    nets: Networks = field(init=False)
    buffer: ReplayBuffer = field(init=False)
    episode: int = 0
    updates: int = 0
    env_steps: int = 0
    update_credit: float = 0.0  # updates owed at the ratio ``utd``, carried between transitions
    best: tuple[int, float] = (1 << 30, float("inf"))  # selection_score of the best evaluation so far
    best_episode: int = -1
    runner: UpdateRunner | None = field(default=None, init=False)
    buffer_data: dict[str, torch.Tensor] | None = field(default=None, repr=False)  # see ReplayBuffer's ``data``
    phase_hook: Callable[[], None] | None = field(default=None, init=False, repr=False)  # see :meth:`update`

    def __post_init__(self) -> None:
        torch.manual_seed(self.cfg.seed)
        self.device = resolve_device(self.cfg.device)
        self.rng = np.random.default_rng(self.cfg.seed)  # exploration noise
        self.sample_rng = np.random.default_rng([self.cfg.seed, 1])  # replay sampling (the learner's own stream)
        centralized = self.cfg.algo == "maddpg"
        critic_in = self.state_dim if centralized else self.obs_dim
        critic_act = self.n if centralized else 1
        self.nets = make_networks(self.cfg, self.n, self.obs_dim, critic_in, critic_act, self.device)
        self.behaviour = Actors(self.n, self.obs_dim, self.cfg.hidden).to(self.device)  # the actors that act
        self.sync_behaviour()
        self._pool: ThreadPoolExecutor | None = None
        self.buffer = ReplayBuffer(self.cfg.buffer_size, self.n, self.obs_dim, self.state_dim, self.device,
                                   self.buffer_data)
        self._eye = torch.eye(self.n, device=self.device)
        self._losses: list[dict[str, float]] = []

    # ------------------------------------------------------------- acting

    def act(self, obs: np.ndarray, explore: bool) -> np.ndarray:
        """Actions (..., n) for observations (..., n, obs_dim), one batch for every robot (and environment);
        with ``explore``, Gaussian noise added."""
        obs = np.asarray(obs, np.float32)
        lead = obs.shape[:-2]
        with torch.no_grad():
            x = torch.from_numpy(obs.reshape(-1, self.n, self.obs_dim)).to(self.device).transpose(0, 1)
            a = self.behaviour(x).transpose(0, 1).cpu().numpy().astype(np.float64).reshape(*lead, self.n)
        if explore:
            a = wrap(a + self.cfg.noise_rate * np.pi * self.rng.standard_normal(a.shape))
        return a.astype(np.float32)

    def sync_behaviour(self) -> None:
        """The acting actors take the learner's current weights."""
        with torch.no_grad():
            torch._foreach_copy_(list(self.behaviour.parameters()), list(self.nets.actor.parameters()))

    def actor_numpy(self, u: int, meta: dict | None = None) -> NumpyActor:
        """Robot ``u``'s current actor as plain arrays (what robots run)."""
        return self.nets.actor.to_numpy(u, meta)

    # ------------------------------------------------------------- learning

    def critic_input(self, b: dict[str, torch.Tensor], nxt: bool) -> torch.Tensor:
        """Every robot's critic input (n, B, ...): the global state (MADDPG) or its own observation (DDPG)."""
        if self.cfg.algo == "maddpg":
            s = b["next_state" if nxt else "state"]
            return s.unsqueeze(0).expand(self.n, *s.shape)
        return b["next_obs" if nxt else "obs"].transpose(0, 1)

    def critic_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Every robot's critic actions (n, B, act) from the joint actions (B, n)."""
        if self.cfg.algo == "maddpg":
            return actions.unsqueeze(0).expand(self.n, *actions.shape)
        return actions.transpose(0, 1).unsqueeze(-1)

    def update(self) -> dict[str, float]:
        """One gradient step of every robot's critic (Eq. 4) and actor (Eq. 5), then soft updates.

        All robots in one pass: robot u's loss depends on slice u of the networks alone, so the
        summed loss gives each robot exactly its own gradient, as one update per robot would.
        ``phase_hook`` (if set) runs before each of its four phases: a learner process sets its thread
        count there (:class:`fleet.learner.ThreadSwitch`).
        """
        cfg, nets, phase = self.cfg, self.nets, self.phase_hook or _nothing
        phase()
        b = self.buffer.sample(cfg.batch_size, self.sample_rng)
        x, x_next = self.critic_input(b, False), self.critic_input(b, True)
        with torch.no_grad():
            next_actions = nets.actor_target(b["next_obs"].transpose(0, 1)).transpose(0, 1)  # (B, n)
            y = b["rewards"].T + cfg.gamma * (1.0 - b["done"]) * nets.critic_target(
                x_next, self.critic_actions(next_actions))
        phase()
        q = nets.critic(x, self.critic_actions(b["actions"]))
        critic_loss = ((q - y) ** 2).mean(dim=1)
        nets.critic_opt.zero_grad()
        critic_loss.sum().backward()
        nets.critic_opt.step()
        phase()

        mine = nets.actor(b["obs"].transpose(0, 1))  # (n, B)
        if cfg.algo == "maddpg":  # robot u's critic sees the joint actions with u's replaced by its actor's
            joint = self.critic_actions(b["actions"]) * (1.0 - self._eye[:, None, :]) + \
                mine.unsqueeze(-1) * self._eye[:, None, :]
        else:
            joint = mine.unsqueeze(-1)
        critic_params = list(nets.critic.parameters())
        for p in critic_params:  # the actor step needs no critic gradients
            p.requires_grad_(False)
        with torch.no_grad():
            x_part = nets.critic.first_x(x)
        actor_loss = -nets.critic.judge(x_part, joint).mean(dim=1)
        phase()
        nets.actor_opt.zero_grad()
        actor_loss.sum().backward()
        nets.actor_opt.step()
        for p in critic_params:
            p.requires_grad_(True)
        soft_update(nets.critic_target, nets.critic, cfg.tau)
        soft_update(nets.actor_target, nets.actor, cfg.tau)
        self.updates += 1
        return {"critic_loss": float(critic_loss.detach().mean()), "actor_loss": float(actor_loss.detach().mean())}

    def step_envs(self, venv: VectorEnv, learn: bool) -> list[dict]:
        """One step of every environment; the summaries of the episodes that ended, with the mean losses
        of the updates since the previous summary.

        With ``learn``: noisy actions, and the updates owed for the transitions stored so far run
        while the environments step (at the ``runner``, or on a second thread with ``overlap``: the
        environments' C kernels and torch's both release the GIL); then this step's transitions go
        to the buffer as one block and the acting actors take the new weights. So robots act with
        weights one step old, and where the updates run changes only the speed, never the result.
        """
        actions = self.act(venv.obs, explore=learn)
        obs, state = venv.obs.copy(), venv.state.copy()
        owed = owed_updates(self) if learn else 0
        pending = self._start_updates(owed) if owed else None
        st = venv.step(actions)
        if owed:
            self._finish_updates(pending)
        if learn:
            self.buffer.add_block(obs, state, actions, st.rewards, st.next_obs, st.next_state,
                                  st.terminated.astype(np.float32))
            self.env_steps += len(venv)
            if self.buffer.count >= self.cfg.batch_size:  # learning starts once a batch is there
                self.update_credit += len(venv) * self.cfg.utd
        if owed:
            self.sync_behaviour()
        note_losses(st.finished, self._losses)
        return st.finished

    def _start_updates(self, k: int) -> Future | None:
        """Begin ``k`` updates: at the runner, on the learner thread (its future) or, without overlap, done now."""
        if self.runner is not None:
            self.runner.start(k)
        elif self.cfg.overlap:
            self._pool = self._pool or ThreadPoolExecutor(1, thread_name_prefix="learner")
            return self._pool.submit(self._updates, k)
        else:
            self._updates(k)
        return None

    def _finish_updates(self, pending: Future | None) -> None:
        """Wait for the updates begun; the runner's are counted here (the others count themselves)."""
        if self.runner is not None:
            losses = self.runner.finish()
            self.updates += len(losses)
            self._losses.extend(losses)
        elif pending is not None:
            pending.result()

    def _updates(self, k: int) -> None:
        self._losses.extend(self.update() for _ in range(k))

    def close(self) -> None:
        """Stop the learner thread or runner (if one was started)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        if self.runner is not None:
            self.runner.close()
            self.runner = None

    def run_episode(self, env: ExplorationEnv, learn: bool, seed: int | None = None) -> dict:
        """One whole episode of ``env`` (from ``env.reset(seed)``); its summary."""
        venv = VectorEnv([env])
        venv.reset([seed])
        while not (rows := self.step_envs(venv, learn)):
            pass
        return rows[0]

    def evaluate(self, env: ExplorationEnv, run_map: RunMap = run_in_turn) -> dict:
        """Noise-free evaluation on ``eval_episodes`` fixed seeds, each seed's runs spread by ``run_map``.

        The reward comes from environment episodes (the learning curve); coverage, D98 and
        overlap from running the same starts as ``fleet eval`` runs a shipped actor
        (:func:`deployed_run`), so the best evaluation is picked by what Table I measures.
        """
        seeds = [10_000 + i for i in range(self.cfg.eval_episodes)]
        actors = [self.actor_numpy(u, actor_meta(env)) for u in range(self.n)]

        def one(i: int) -> dict:  # draws nothing from the trainer's random streams: the runs are independent
            return {"reward": self.run_episode(env, learn=False, seed=seeds[i])["reward"],
                    "run": deployed_run(env, actors, seeds[i])}

        both = run_map(one, len(seeds))
        rewards, runs = [b["reward"] for b in both], [b["run"] for b in both]
        return {"eval_reward": float(np.mean(rewards)), "eval_reward_std": float(np.std(rewards)),
                "eval_coverage": float(np.mean([r["coverage"] for r in runs])),
                "eval_d98": _mean_or_none([r["d98"] for r in runs]),
                "eval_overlap": float(np.mean([r["overlap"] for r in runs])),
                "eval_short": sum(r["d98"] is None for r in runs)}

    # ------------------------------------------------------------- persistence

    def learner_state(self) -> dict:
        """What the updates change: every network and optimizer, and the replay sampling RNG."""
        return {"nets": {k: getattr(self.nets, k).state_dict() for k in Networks.PARTS},
                "sample_rng": json.dumps(self.sample_rng.bit_generator.state)}

    def load_learner_state(self, state: dict) -> None:
        """Take a :meth:`learner_state` (the networks' shapes must fit: ``RuntimeError``, ``KeyError`` otherwise)."""
        for k in Networks.PARTS:
            getattr(self.nets, k).load_state_dict(state["nets"][k])
        self.sample_rng.bit_generator.state = json.loads(state["sample_rng"])

    def checkpoint(self, path: Path) -> Path:
        """Everything needed to resume: networks, optimizers, counters, RNG states (the runner's, with one)."""
        if self.runner is not None:
            self.runner.pull()
        blob = {"format": CHECKPOINT_FORMAT, "config": json.dumps(asdict(self.cfg)),
                "counters": {"episode": self.episode, "updates": self.updates, "env_steps": self.env_steps,
                             "best": list(self.best), "best_episode": self.best_episode},
                "numpy_rng": json.dumps(self.rng.bit_generator.state), "torch_rng": torch.get_rng_state(),
                "n": self.n, "update_credit": self.update_credit, **self.learner_state()}
        return save_checkpoint(blob, path)

    def restore(self, path: Path) -> None:
        """Load a checkpoint (never unpickling arbitrary objects: ``weights_only``)."""
        blob = load_checkpoint(path, CHECKPOINT_FORMAT, {"fleet-maddpg-checkpoint-v1": "a checkpoint of an "
                                                         "earlier version (one network per robot)"})
        saved = json.loads(blob["config"])
        if saved["algo"] != self.cfg.algo or tuple(saved["hidden"]) != self.cfg.hidden:
            raise CheckpointError(f"{path}: made for algo {saved['algo']} hidden {saved['hidden']}, "
                                  f"not {self.cfg.algo} {self.cfg.hidden}")
        if blob["n"] != self.n:
            raise CheckpointError(f"{path}: holds {blob['n']} robots, this run has {self.n}")
        try:
            self.load_learner_state(blob)
        except (RuntimeError, KeyError, ValueError) as exc:
            raise CheckpointError(f"{path}: networks do not fit this run ({exc})") from None
        c = blob["counters"]
        self.episode, self.updates, self.env_steps = int(c["episode"]), int(c["updates"]), int(c["env_steps"])
        self.best, self.best_episode = (int(c["best"][0]), float(c["best"][1])), int(c["best_episode"])
        self.update_credit = float(blob["update_credit"])
        self.rng.bit_generator.state = json.loads(blob["numpy_rng"])
        self.sync_behaviour()
        torch.set_rng_state(blob["torch_rng"])


@contextlib.contextmanager
def flushed_denormals() -> Iterator[None]:
    """Subnormal floats flushed to zero while training (this thread and the threads it starts).

    Adam's second moments of tiny gradients underflow into subnormals, which x86 computes on about
    100x slower: an update on room took 30% longer (12.9 against 9.7 ms). Nothing a network learns
    lives below 1e-38; the scorer's training gives the same weights either way.
    """
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def owed_updates(trainer) -> int:
    """Updates due now at ``trainer.cfg.utd`` for the transitions stored so far (none before a batch is there);
    their count is taken from ``trainer.update_credit``."""
    if trainer.buffer.count < trainer.cfg.batch_size:
        return 0
    k = int(trainer.update_credit + 1e-9)
    trainer.update_credit -= k
    return k


def note_losses(rows: list[dict], losses: list[dict[str, float]]) -> None:
    """Give the first of the episode summaries ``rows`` the mean losses of the updates ``losses`` since the
    previous summary (the others none), and empty ``losses``."""
    for row in rows:
        row["critic_loss"] = float(np.mean([x["critic_loss"] for x in losses])) if losses else None
        row["actor_loss"] = float(np.mean([x["actor_loss"] for x in losses])) if losses else None
        losses.clear()


def save_checkpoint(blob: dict, path: Path) -> Path:
    """``torch.save`` to a temporary file, then renamed: a crash never leaves half a checkpoint."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: Path, fmt: str, older: dict[str, str] | None = None) -> dict:
    """A checkpoint's contents, read with ``weights_only`` (never unpickling arbitrary objects); a missing,
    truncated or foreign file, or one of an ``older`` format (format -> what it is), is a :class:`CheckpointError`."""
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: file not found") from None
    except Exception as exc:  # torch raises many types for truncated or foreign files
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    found = blob.get("format") if isinstance(blob, dict) else None
    if found in (older or {}):
        raise CheckpointError(f"{path}: {older[found]}; this version reads {fmt}: train anew")
    if found != fmt:
        raise CheckpointError(f"{path}: not a {fmt} file")
    return blob


def deployed_run(env: ExplorationEnv, actors: list[NumpyActor], seed: int) -> dict:
    """One run of ``actors`` as a robot runs them (:class:`~agents.policies.learned.Learned` in an
    :class:`~agents.explore.Explorer`): the map and starts of ``env.reset(seed)``, to the target coverage
    (only :func:`~agents.explore.default_max_steps` as a safety net: the training episodes' step limit
    stops big maps short of 98%, and then every evaluation ties and none is selected).

    A robot re-decides on reaching its goal or losing it as a frontier, not every
    ``max_moves`` cells as in a training step, so only this run shows what ``fleet eval`` will.
    """
    cfg = env.config
    truth, starts = env.draw(np.random.default_rng(seed))
    world = World(truth, starts, WorldConfig(cfg.sensor_range, 1))
    policies = [Learned(cfg.min_frontier, actor, robot=u) for u, actor in enumerate(actors)]
    return Explorer(world, policies, ExploreConfig(target_coverage=cfg.target_coverage)).run().metrics


def _mean_or_none(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


TRAIN_FIELDS = ["episode", "env", "reward", "coverage", "d98", "overlap", "steps", "transitions", "updates",
                "critic_loss", "actor_loss",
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


def evaluate_and_save(trainer: Trainer, eval_env: ExplorationEnv, out: Path, run_map: RunMap = run_in_turn) -> dict:
    """The periodic work: evaluate without noise, checkpoint, export the actors; the evaluation figures.

    The actors of the best evaluation so far (:func:`selection_score`) are also kept in
    ``out/best``: exports ten episodes apart can differ by a quarter in D98, so the last one
    is not necessarily the one to use.
    """
    figures = trainer.evaluate(eval_env, run_map)
    score = selection_score(figures)
    if score < trainer.best:
        trainer.best, trainer.best_episode = score, trainer.episode
        export_actors(trainer, out / "best", {**actor_meta(eval_env), "selected_by": "fewest evaluation runs "
                                              f"short of 98%, then mean D98: {score[0]}, {score[1]:.1f}"})
    trainer.checkpoint(out / "checkpoint.pt")
    export_actors(trainer, out, actor_meta(eval_env))
    return figures


def train(cfg: Config, env: ExplorationEnv, eval_env: ExplorationEnv, out: Path, *, resume: Path | None = None,
          progress: Callable[[int, dict], None] | None = None,
          runner: Callable[[Trainer], UpdateRunner] | None = None, run_map: RunMap = run_in_turn) -> Trainer:
    """Train for ``cfg.episodes`` episodes; log ``train.csv``, checkpoint and export actors in ``out``.

    ``runner`` makes the :class:`UpdateRunner` the updates run in (given the trainer, after any resume); the
    default runs them on a learner thread. ``run_map`` spreads each evaluation's runs (default: one after
    another, here). Any choice gives the same results.
    """
    torch.set_num_threads(cfg.torch_threads)
    out.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(cfg, len(env.possible_agents), env.obs_dim, env.state_dim)
    if resume is not None:
        trainer.restore(resume)
    log = TrainLog(out / "train.csv", TRAIN_FIELDS, append=resume is not None)
    venv = VectorEnv([env] + [ExplorationEnv(env.maps, env.config, seed=[cfg.seed, e]) for e in range(1, cfg.envs)])
    venv.reset()
    t0 = time.perf_counter()
    switch = sys.getswitchinterval()
    if cfg.overlap and runner is None:  # the learner thread gets the GIL back sooner after each C call (5 ms)
        sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        with flushed_denormals():
            trainer.runner = runner(trainer) if runner is not None else None
            log_episodes(trainer, lambda: trainer.step_envs(venv, learn=True),
                         lambda: evaluate_and_save(trainer, eval_env, out, run_map), log, progress, t0)
    finally:
        trainer.close()
        sys.setswitchinterval(switch)
    return trainer


def log_episodes(trainer, step: Callable[[], list[dict]], evaluate: Callable[[], dict], log: TrainLog,
                 progress: Callable[[int, dict], None] | None, t0: float) -> None:
    """Call ``step`` (one step of every environment: the summaries of the episodes that ended) until
    ``trainer.cfg.episodes`` episodes are done; count, evaluate when due, and log each episode."""
    cfg = trainer.cfg
    while trainer.episode < cfg.episodes:
        for row in step():
            if trainer.episode >= cfg.episodes:
                break  # episodes of other environments that end in the same step as the last are dropped
            trainer.episode += 1
            if trainer.episode % cfg.eval_every == 0 or trainer.episode == cfg.episodes:
                row.update(evaluate())
            row.update(episode=trainer.episode, transitions=trainer.env_steps, updates=trainer.updates,
                       wall_s=time.perf_counter() - t0)
            log.write(row)
            if progress is not None:
                progress(trainer.episode, row)


def actor_meta(env: ExplorationEnv) -> dict:
    """What a robot running an exported actor needs to know of the environment it was trained in."""
    return {**env.obs_spec.meta(), "direction_weight": env.config.direction_weight,
            "info_weight": env.config.info_weight}


def export_actors(trainer: Trainer, out: Path, extra: dict | None = None) -> list[Path]:
    """Each robot's actor as ``actor_<u>.npz`` (plain arrays; see :mod:`agents.actor_numpy`)."""
    paths = []
    for u in range(trainer.n):
        meta = {"algo": trainer.cfg.algo, "robot": u, "obs_dim": trainer.obs_dim, "episode": trainer.episode,
                **(extra or {})}
        paths.append(trainer.actor_numpy(u, meta).save(out / f"actor_{u}.npz"))
    return paths
