"""The centralized-critic trainer process of distributed training.

It holds the learners (actors, centralized or independent critics, targets,
optimizers: :class:`agents.maddpg.Trainer`), and over Zenoh:

- subscribes to transitions from any number of arenas (:mod:`fleet.arena`) into its
  replay buffer, checking each arena's sequence numbers (in order, none missing);
- takes the transitions waiting in its inbox as one block, runs the updates they buy at
  the update-to-data ratio (``Config.utd``, as in-process training does), and
  acknowledges them (arenas keep at most a few transitions ahead of their
  acknowledgement, so the queue and the policy lag stay bounded);
- publishes versioned actor weights (plain float32 arrays with a SHA-256, never
  pickle) every ``weights_every`` updates and whenever an arena appears;
- counts episodes from the arenas' summaries, logs ``train.csv`` (with the policy
  lag: how many updates old the weights were that each transition was acted with),
  evaluates, checkpoints and exports actors like in-process training, and tells the
  arenas to stop when ``episodes`` are done.

A restarted trainer resumes from its checkpoint (``--resume``); the arenas pause
while it is gone and go on when its liveliness token is back.

With a :class:`~agents.config.ScorerConfig` the learner is :class:`agents.scorer.ScorerTrainer`: the arenas
send blocks of scorer transitions (:class:`~fleet.messages.ScorerTransitions`), the trainer publishes the
shared scorer (:class:`~fleet.messages.ScorerWeights`) and evaluates, checkpoints and exports as
``fleet train --algo scorer`` does in process (``scorer.npz``, ``best/``). :class:`Learner` and
:class:`ScorerLearner` hold what differs.
"""

from __future__ import annotations

import json
import logging
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from agents import scorer as scorer_learning
from agents.candidates import candidate_rows
from agents.env import ExplorationEnv
from agents.maddpg import (
    FIELDS,
    TRAIN_FIELDS,
    Config,
    Trainer,
    TrainLog,
    actor_meta,
    evaluate_and_save,
    export_actors,
    flushed_denormals,
    owed_updates,
)
from fleet import messages as msg
from fleet.options import option_words
from fleet.spawn import python_module, reap, spawn
from fleet.transport import Item, Node, make_config
from world.splits import Episode

log = logging.getLogger(__name__)

MAX_GAP = 1000  # transitions an arena may seem to skip (lost messages) before a jump counts as forged
BLOCK = 256  # messages handled at most before the updates they buy run and one acknowledgement goes out


@dataclass
class ArenaStats:
    """What the trainer has seen of one arena."""

    next_seq: int = 0
    transitions: int = 0
    out_of_order: int = 0
    missing: int = 0
    episodes: int = 0
    episode: int = -1  # the episode of the last transition received
    summarized: int = -1  # the last episode whose summary was logged
    lags: list[int] = field(default_factory=list)


class Learner:
    """The MADDPG/DDPG side of a trainer: its learners, the transitions it takes, its weights and files."""

    message: type = msg.Transition

    def __init__(self, cfg: Config, eval_env: ExplorationEnv, out: Path) -> None:
        self.cfg, self.eval_env, self.out = cfg, eval_env, out
        self.n = len(eval_env.possible_agents)
        self.trainer = Trainer(cfg, self.n, eval_env.obs_dim, eval_env.state_dim)

    def weights(self, version: int) -> list[msg.Message]:
        """Every robot's weights message."""
        obs = self.eval_env.obs_spec
        return [msg.weights_message(version, u, self.cfg.algo, obs.size, a.weights, a.biases, obs.kind, obs.scales)
                for u, a in ((u, self.trainer.actor_numpy(u)) for u in range(self.n))]

    def check(self, t: msg.Transition) -> int:
        """Raise :class:`~fleet.messages.MessageError` unless ``t`` fits these learners; how many steps it holds."""
        tr = self.trainer
        if t.obs.shape != (self.n, tr.obs_dim) or t.state.shape != (tr.state_dim,):
            raise msg.MessageError(f"transition of shape {t.obs.shape}/{t.state.shape} does not fit this trainer",
                                   msg.ErrorCode.OUT_OF_BOUNDS)
        return 1

    def versions(self, t: msg.Transition) -> list[int]:
        """The oldest weight version each step of ``t`` was acted with."""
        return [min(t.versions)]

    def store(self, pending: list) -> None:
        self.trainer.buffer.add_block(*(np.stack([np.asarray(getattr(t, f), np.float32) for t in pending])
                                        for f in FIELDS))

    def evaluate(self) -> dict:
        return evaluate_and_save(self.trainer, self.eval_env, self.out)

    def export(self) -> None:
        export_actors(self.trainer, self.out, actor_meta(self.eval_env))


class ScorerLearner(Learner):
    """The frontier scorer's side: one shared actor for every robot, transitions in blocks."""

    message = msg.ScorerTransitions

    def __init__(self, cfg: Config, eval_env: ExplorationEnv, out: Path, held_out: list[Episode] | None = None) -> None:
        self.cfg, self.eval_env, self.out, self.held_out = cfg, eval_env, out, held_out
        self.n = len(eval_env.possible_agents)
        self.trainer = scorer_learning.ScorerTrainer(cfg, self.n, eval_env.state_dim, eval_env.config.sensor_range)

    def weights(self, version: int) -> list[msg.Message]:
        actor = self.trainer.numpy_actor()
        prior = None if actor.prior is None else list(actor.prior)
        return [msg.scorer_weights_message(version, u, actor.p, prior, self.cfg.k_max) for u in range(self.n)]

    def check(self, t: msg.ScorerTransitions) -> int:
        want = (self.n, candidate_rows(self.cfg.k_max, self.cfg.stay_cost), scorer_learning.N_FEATURES,
                self.trainer.state_dim)
        if (t.n, t.k, t.f, t.state_dim) != want:
            raise msg.MessageError(f"scorer transitions of shape {(t.n, t.k, t.f, t.state_dim)} do not fit this "
                                   f"trainer's {want}", msg.ErrorCode.OUT_OF_BOUNDS)
        return t.m

    def versions(self, t: msg.ScorerTransitions) -> list[int]:
        return [min(v) for v in t.versions]

    def store(self, pending: list) -> None:
        self.trainer.buffer.add({k: np.concatenate([t.rows()[k] for t in pending]) for k in msg.SCORER_ARRAYS})

    def evaluate(self) -> dict:
        return scorer_learning.evaluate_and_save(self.trainer, self.eval_env, self.out, self.held_out)

    def export(self) -> None:
        tr = self.trainer
        tr.numpy_actor(scorer_learning.scorer_meta(self.eval_env, tr)).save(self.out / "scorer.npz")


def dist_fields(cfg: Config) -> list[str]:
    """``train.csv``'s columns: the in-process ones (without ``wall_s``; the scorer's without ``env``), the arena
    and the policy lag."""
    own = scorer_learning.TRAIN_FIELDS if cfg.algo == "scorer" else TRAIN_FIELDS
    return [f for f in own[:-1] if f != "env"] + ["arena", "policy_lag_mean", "policy_lag_max", "wall_s"]


class TrainerNode:
    """Replay buffer and learners fed by arenas over Zenoh."""

    def __init__(self, cfg: Config, eval_env: ExplorationEnv, node: Node, run: str, out: Path, *,
                 resume: Path | None = None, weights_every: int = 10, held_out: list[Episode] | None = None) -> None:
        torch.set_num_threads(cfg.torch_threads)
        self.cfg, self.eval_env, self.node, self.run, self.out = cfg, eval_env, node, run, out
        self.learner = ScorerLearner(cfg, eval_env, out, held_out) if cfg.algo == "scorer" \
            else Learner(cfg, eval_env, out)
        self.n = self.learner.n
        self.trainer = self.learner.trainer
        if resume is not None:
            self.trainer.restore(resume)
        out.mkdir(parents=True, exist_ok=True)
        self.log = TrainLog(out / "train.csv", dist_fields(cfg), append=resume is not None)
        self.weights_every = weights_every
        self.arenas: dict[int, ArenaStats] = {}
        self.rejected = 0
        self.pending: list = []  # transitions received since the last acknowledgement, not yet stored
        self.pending_steps = 0
        self.published_at = -1.0
        self.losses: list[dict[str, float]] = []
        self.events: list[dict] = []
        self.t0 = time.perf_counter()
        node.subscribe(msg.key(run, "train", "transition", "*"), "transition")
        node.watch_liveliness(msg.key(run, "alive", "arena", "*"), "arena")
        node.token(msg.key(run, "alive", "trainer"))

    @property
    def version(self) -> int:
        """The weight version: the number of updates so far."""
        return self.trainer.updates

    def publish_weights(self) -> None:
        for u, m in enumerate(self.learner.weights(self.version)):
            self.node.put(msg.key(self.run, "train", "weights", u), m)
        self.published_at = time.monotonic()

    # ------------------------------------------------------------------ messages

    def _handle(self, item: Item, progress: Callable[[int, dict], None] | None) -> None:
        try:
            if item.tag == "arena":
                aid = msg.key_id(item.key, "alive/arena")
                self.arenas.setdefault(aid, ArenaStats())
                self.events.append({"event": "arena up" if item.alive else "arena gone", "arena": aid,
                                    "episode": self.trainer.episode, "wall_s": time.perf_counter() - self.t0})
                if item.alive:
                    self.publish_weights()  # a newcomer's robots need weights before they can act
            elif item.tag == "transition":  # a step, or an episode's summary after its last step
                m = msg.decode(item.payload, (self.learner.message, msg.EpisodeEnd))
                if not isinstance(m, msg.EpisodeEnd):
                    self._on_transition(m, item.key)
                else:
                    self._on_episode(m, item.key, progress)
        except (msg.MessageError, ValueError):
            self.rejected += 1

    def _arena_of(self, aid: int, key: str) -> ArenaStats:
        if msg.key_id(key, "train/transition") != aid:
            raise msg.MessageError("arena id does not match its key", msg.ErrorCode.FORGED)
        return self.arenas.setdefault(aid, ArenaStats())

    def _on_transition(self, t: msg.Transition | msg.ScorerTransitions, key: str) -> None:
        """Check a transition (or a block of scorer transitions: seq to seq + m - 1) and keep it for :meth:`learn`."""
        steps = self.learner.check(t)
        st = self._arena_of(t.arena, key)
        if st.transitions == 0:
            st.next_seq = t.seq  # an arena met mid-run (this trainer restarted, or it joined): count from here
        if t.seq < st.next_seq:
            st.out_of_order += 1
            raise msg.MessageError("replayed or reordered transition", msg.ErrorCode.STALE)
        if t.seq > st.next_seq + MAX_GAP:  # an arena never skips that many: a forged sequence number
            raise msg.MessageError("transition sequence number jumps ahead", msg.ErrorCode.OUT_OF_ORDER)
        st.missing += t.seq - st.next_seq
        st.next_seq = t.seq + steps
        st.transitions += steps
        st.episode = t.episode
        st.lags += [self.version - v for v in self.learner.versions(t)]
        self.pending.append(t)
        self.pending_steps += steps

    def learn(self) -> None:
        """Store the transitions received since the last call as one block, run the updates they buy,
        then acknowledge them all at once."""
        tr, k = self.trainer, self.pending_steps
        before = tr.buffer.count
        self.learner.store(self.pending)
        tr.env_steps += k
        # As in-process: learning starts once a batch is there; only the transitions from there on buy updates.
        tr.update_credit += self.cfg.utd * max(0, min(k, before + k - (self.cfg.batch_size - 1)))
        self.pending, self.pending_steps = [], 0
        for _ in range(owed_updates(tr)):
            self.losses.append(tr.update())
            if tr.updates % self.weights_every == 0:
                self.publish_weights()
        self.node.put(msg.key(self.run, "train", "ack"),
                      msg.Ack(tr.updates, {a: v.next_seq - 1 for a, v in self.arenas.items()}))

    def _on_episode(self, e: msg.EpisodeEnd, key: str, progress: Callable[[int, dict], None] | None) -> None:
        if self.trainer.episode >= self.cfg.episodes:
            return  # done: a summary handled in the same block as the last one is not an episode more
        st = self._arena_of(e.arena, key)
        if e.episode != st.episode or e.episode <= st.summarized:
            raise msg.MessageError("summary of an episode whose steps did not arrive, or a replayed one",
                                   msg.ErrorCode.STALE)
        st.summarized = e.episode
        st.episodes += 1
        tr = self.trainer
        tr.episode += 1
        lags = st.lags or [0]
        row = {"episode": tr.episode, "reward": e.reward, "coverage": e.coverage, "d98": e.d98,
               "overlap": e.overlap, "steps": e.steps, "arena": e.arena, "transitions": tr.env_steps,
               "updates": tr.updates, "policy_lag_mean": float(np.mean(lags)), "policy_lag_max": int(max(lags))}
        st.lags = []
        if self.losses:
            row["critic_loss"] = float(np.mean([x["critic_loss"] for x in self.losses]))
            row["actor_loss"] = float(np.mean([x["actor_loss"] for x in self.losses]))
            self.losses = []
        if tr.episode % self.cfg.eval_every == 0 or tr.episode == self.cfg.episodes:
            row.update(self.learner.evaluate())
        row["wall_s"] = time.perf_counter() - self.t0
        self.log.write(row)
        if progress is not None:
            progress(tr.episode, row)

    # ------------------------------------------------------------------ loop

    def step(self, progress: Callable[[int, dict], None] | None = None, wait_s: float = 0.1) -> None:
        """Handle the messages waiting (up to ``BLOCK``; wait ``wait_s`` for a first one), then learn
        from the transitions among them."""
        item = self.node.inbox.get(timeout=wait_s)
        handled = 0
        while item is not None:
            self._handle(item, progress)
            handled += 1
            item = self.node.inbox.get(timeout=0) if handled < BLOCK else None
        if self.pending:
            self.learn()
        if time.monotonic() - self.published_at > 1.0:
            self.publish_weights()  # weights are not retained by Zenoh: repeat them for late joiners

    def train(self, progress: Callable[[int, dict], None] | None = None,
              should_stop: Callable[[], bool] | None = None) -> dict:
        """Run until ``episodes`` episodes arrived (or ``should_stop``); tell the arenas to stop; a summary."""
        self.publish_weights()
        try:
            with flushed_denormals():
                while self.trainer.episode < self.cfg.episodes and not (should_stop and should_stop()):
                    self.step(progress)
        finally:  # Ctrl-C too: keep what was learned
            self.trainer.checkpoint(self.out / "checkpoint.pt")
            self.learner.export()
            self.node.put(msg.key(self.run, "train", "control"), msg.Control("stop"))
        return self.summary()

    def summary(self) -> dict:
        tr = self.trainer
        wall = time.perf_counter() - self.t0
        out = {"episodes": tr.episode, "transitions": tr.env_steps, "updates": tr.updates, "wall_s": wall,
               "transitions_per_s": tr.env_steps / wall if wall else 0.0, "updates_per_s": tr.updates / wall
               if wall else 0.0, "rejected": self.rejected,
               "events": self.events,
               "arenas": {str(k): {"transitions": v.transitions, "episodes": v.episodes, "missing": v.missing,
                                   "out_of_order": v.out_of_order} for k, v in self.arenas.items()}}
        (self.out / "trainer.json").write_text(json.dumps(out, indent=2))
        return out


def serve(tn_args: dict, listen: list[str], connect: list[str], arenas: int, arena_args: list[str],
          progress: Callable[[int, dict], None] | None = None, say: Callable[[str], None] | None = None) -> dict:
    """Open the trainer's Zenoh router, spawn ``arenas`` local arenas, train; the summary.

    ``tn_args`` are :class:`TrainerNode`'s arguments (cfg, eval_env, run, out, ...); ``arena_args`` the arenas'
    command line (:class:`fleet.arena.TrainingSettings`, the same run among them).
    Arenas on other hosts join with ``fleet arena --connect`` at any time. ``say`` tells what started
    (default: the ``fleet.trainer`` logger, as ``fleet: ...``).
    """
    say = say or (lambda text: log.info(f"fleet: {text}"))
    procs: list[subprocess.Popen] = []
    with Node(make_config("router", listen=listen, connect=connect), block=True) as node:
        try:
            tn = TrainerNode(node=node, **tn_args)
            logs = tn.out / "logs"
            logs.mkdir(parents=True, exist_ok=True)
            endpoints = [ep.replace("0.0.0.0", "127.0.0.1") for ep in listen]
            for k in range(arenas):
                procs.append(spawn(python_module("fleet.arena", *option_words(arena=k, connect=endpoints, logs=logs),
                                                 *arena_args),
                                   logs / f"arena{k}.log"))
            say(f"trainer on {' '.join(listen)} (run {tn.run}); {arenas} local arena(s), "
                f"pids {[p.pid for p in procs]}")

            def all_arenas_gone() -> bool:
                return bool(procs) and all(p.poll() is not None for p in procs)

            summary = tn.train(progress, should_stop=all_arenas_gone)
            stopped_early = all_arenas_gone() and tn.trainer.episode < tn.cfg.episodes
            reap(procs, grace_s=10.0)
            summary["arena_processes"] = [{"pid": p.pid, "exit_code": p.returncode} for p in procs]
            (tn.out / "trainer.json").write_text(json.dumps(summary, indent=2))
            if stopped_early:
                codes = [p.returncode for p in procs]
                raise RuntimeError(f"every arena ended (exit codes {codes}) before training was done; see {logs}/")
            return summary
        finally:
            node.put(msg.key(tn_args["run"], "train", "control"), msg.Control("stop"))
            reap(procs, grace_s=10.0)
