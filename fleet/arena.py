"""A training arena: one world-simulator process and its N robot processes, feeding a trainer.

The arena process is the world simulator in training mode. It opens a Zenoh router
on loopback for its own robots (spawned here, each its own process:
:mod:`fleet.train_robot`) and connects that router to the trainer's endpoints, so
world <-> robot traffic stays on this host and only transitions, episode summaries
and weights cross to the trainer.

Each decision step the world sends every robot a :class:`~fleet.messages.Decide`
(what its map gained), the robots answer with a :class:`~fleet.messages.Plan` (the
direction their actor chose plus noise, and the path it selects), the world moves
them along the checked paths (:meth:`agents.env.ExplorationEnv.advance`: the same
reward as in-process training) and, since it alone holds the global state,
publishes the transition (o, s, a, r, o', s') to the trainer. Training the frontier scorer
(``--algo scorer``), the Decide carries the teammates' poses and claimed goals, each Plan the
robot's candidate features, mask and sampled choice, and the world sends the trainer blocks of
scorer transitions (:class:`~fleet.messages.ScorerTransitions`: each step's candidates are the next
step's plans', the last step's the world's own), with the same rewards as :class:`agents.scorer.Slot`.
While the trainer's liveliness token is gone the arena pauses, keeping its robots' last weights;
it stops cleanly after ``trainer_timeout_s``.
"""

from __future__ import annotations

import argparse
import logging
import secrets
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from agents.candidates import N_FEATURES, Candidates, candidate_rows, observe
from agents.config import Config, ScorerConfig
from agents.env import EnvConfig, ExplorationEnv
from agents.scorer_act import settle_stays, team_reward
from fleet import messages as msg
from fleet.options import (
    add_endpoints_argument,
    add_options,
    like,
    nonnegative_int,
    opt,
    option_words,
    parse_cell,
    positive_float,
    positive_int,
    settings_argv,
    settings_from,
)
from fleet.settings import TrainRobotSettings
from fleet.spawn import python_module, reap, spawn
from fleet.transport import Item, Node, free_port, make_config
from world.grid import Cell
from world.maps import MapError, check_starts
from world.splits import load_maps

log = logging.getLogger(__name__)


class ArenaStopped(Exception):
    """The arena ends: the trainer said stop, vanished for too long, or a robot died."""


@dataclass
class TrainingSettings:
    """What a trainer and its arenas must agree on (``fleet train``'s environment options; the trainer writes
    them on each arena's command line). The environment's own options are :class:`agents.env.EnvConfig`'s."""

    run: str = field(default="train", metadata=opt("distributed: the run name (key prefix fleet/<run>/)"))
    maps: list[str] = field(default_factory=lambda: ["generated"], metadata=opt(
        "map files or bundled names, a folder of .yaml maps, 'generated' (seeded 250x250 layouts) or "
        "'generated-varied' (the same seeds at their own sizes, 100-400 a side)", flag="--map"))
    generated: int = field(default=20, metadata=opt("how many generated maps 'generated' means", type=positive_int))
    robots: int = like(EnvConfig, "n_robots")
    starts: tuple[Cell, ...] | None = like(EnvConfig, "starts", type=parse_cell)
    seed: int = field(default=0, metadata=opt(type=nonnegative_int))
    obs: str = like(EnvConfig, "obs")
    obs_size: int = like(EnvConfig, "obs_size")
    obs_scales: tuple[int, ...] = like(EnvConfig, "obs_scales")
    max_steps: int = like(EnvConfig, "max_steps")
    max_moves: int = like(EnvConfig, "max_moves")
    direction_weight: float = like(EnvConfig, "direction_weight")
    info_weight: float = like(EnvConfig, "info_weight")
    penalty: float = like(EnvConfig, "penalty")
    start_jitter: int = like(EnvConfig, "start_jitter")
    noise_rate: float = like(Config, "noise_rate")  # the actors' exploration, as the learner's

    def env_config(self) -> EnvConfig:
        """The learning environment: every :class:`~agents.env.EnvConfig` field these settings hold."""
        held = {f.name for f in fields(EnvConfig)} & {f.name for f in fields(self)}
        return EnvConfig(n_robots=self.robots, **{name: getattr(self, name) for name in held})


@dataclass
class ArenaSettings(TrainingSettings):
    """What one arena needs; :func:`main` builds it from the command line."""

    arena: int | None = field(default=None, metadata=opt("this arena's id (default: random)", type=nonnegative_int))
    algo: str = field(default="maddpg", metadata=opt(
        "the learner the trainer runs: a direction actor (maddpg, ddpg) or the frontier scorer",
        choices=[*Config.ALGOS, *ScorerConfig.ALGOS]))
    temperature: float = like(ScorerConfig, "temperature")
    decide: str = like(ScorerConfig, "decide")
    reward: str = like(ScorerConfig, "reward")
    progress_weight: float = like(ScorerConfig, "progress_weight")
    gamma: float = like(ScorerConfig, "gamma", help="scorer, --reward team: the discount of the coverage shaping")
    k_max: int = like(ScorerConfig, "k_max", help="scorer: candidate frontiers per decision", type=positive_int)
    stay_cost: float = like(ScorerConfig, "stay_cost")
    trainer_timeout_s: float = field(default=120.0, metadata=opt(
        "seconds to wait for a vanished trainer before stopping", flag="--trainer-timeout", type=positive_float))
    startup_timeout_s: float = 60.0
    plan_timeout_s: float = 60.0
    max_lead: int = 10  # transitions an arena may be ahead of the trainer's acknowledgement
    block: int = 8  # scorer transitions per message (at most max_lead)
    ack_timeout_s: float = 10.0

    @property
    def scorer(self) -> bool:
        return self.algo == "scorer"

    @property
    def rows(self) -> int:
        """Candidate rows of a scorer's decision: ``k_max``, and the stay row with a stay cost."""
        return candidate_rows(self.k_max, self.stay_cost)

    @property
    def arena_run(self) -> str:
        return msg.check_run_name(f"{self.run}-a{self.arena}")


SCORER_OPTIONS = ("algo", "temperature", "decide", "reward", "progress_weight", "gamma", "k_max", "stay_cost")
"""The learner's settings an arena applies itself (how its robots sample, what reward it computes)."""


def learner_words(cfg: Config) -> list[str]:
    """An arena's command-line words for the learner ``cfg`` (nothing for a direction actor: the defaults)."""
    if cfg.algo != "scorer":
        return []
    return settings_argv(ArenaSettings(**{k: getattr(cfg, k) for k in SCORER_OPTIONS}), SCORER_OPTIONS)


def add_training_arguments(p: argparse.ArgumentParser) -> None:
    """The environment options that a trainer and its arenas share (they must agree on them)."""
    add_options(p, TrainingSettings)


class Arena:
    """The world side of one arena: episodes of decide -> plan -> advance -> transition."""

    def __init__(self, s: ArenaSettings, node: Node) -> None:
        self.s, self.node = s, node
        maps = load_maps(s.maps, s.generated, s.seed)
        if s.starts:
            for truth in maps:
                check_starts(truth, list(s.starts))
        self.env = ExplorationEnv(maps, s.env_config(), seed=s.seed * 7919 + s.arena, track_changes=True)
        self.robot_tokens: set[int] = set()
        self.trainer_alive = False
        self.trainer_seen = time.monotonic()
        self.plans: dict[int, msg.Plan] = {}
        self.decide_seq = secrets.randbits(48)
        self.seq = 0
        self.episode = 0
        self.rejected = 0
        self.acked = -1
        self.ack_timeouts = 0
        self.stop = False
        self.claimed: list[Cell | None] = []  # scorer: each robot's claimed goal
        arena_run = s.arena_run
        node.subscribe(msg.key(arena_run, "robot", "*", "plan"), "plan")
        node.subscribe(msg.key(s.run, "train", "control"), "control")
        node.subscribe(msg.key(s.run, "train", "ack"), "ack")
        node.watch_liveliness(msg.key(s.run, "alive", "trainer"), "trainer")
        node.watch_liveliness(msg.key(arena_run, "alive", "robot", "*"), "robot")
        node.token(msg.key(arena_run, "alive", "world"))
        node.token(msg.key(s.run, "alive", "arena", s.arena))

    # ------------------------------------------------------------------ messages

    def pump(self, timeout: float) -> None:
        item = self.node.inbox.get(timeout=timeout)
        while item is not None:
            self._handle(item)
            item = self.node.inbox.get(timeout=0)

    def _handle(self, item: Item) -> None:
        try:
            if item.tag == "trainer":
                self.trainer_alive, self.trainer_seen = bool(item.alive), time.monotonic()
                if item.alive:  # a (re)started trainer: what was sent while it was gone is lost, not owed
                    self.acked = self.seq - 1
            elif item.tag == "robot":
                rid = msg.key_id(item.key, "alive/robot")
                (self.robot_tokens.add if item.alive else self.robot_tokens.discard)(rid)
            elif item.tag == "ack":
                acked = msg.decode(item.payload, msg.Ack).seqs.get(self.s.arena, -1)
                if acked >= self.seq:
                    raise msg.MessageError("ack of a transition not sent yet", msg.ErrorCode.OUT_OF_ORDER)
                self.acked = max(self.acked, acked)
            elif item.tag == "control":
                if msg.decode(item.payload, msg.Control).command == "stop":
                    self.stop = True
            elif item.tag == "plan":
                if self.env.world is None:
                    raise msg.MessageError("plan before the first episode", msg.ErrorCode.OUT_OF_ORDER)
                p = msg.decode(item.payload, msg.Plan, n_cells=self.env.world.truth.cells.size)
                if (p.robot != msg.key_id(item.key, "robot/plan") or p.seq != self.decide_seq
                        or p.episode != self.episode):
                    raise msg.MessageError("forged, stale or replayed plan", msg.ErrorCode.STALE)
                if self.s.scorer and (p.scored is None or (p.scored.k, p.scored.f) != (self.s.rows, N_FEATURES)):
                    raise msg.MessageError(f"a scorer plan needs {self.s.rows} candidates of {N_FEATURES} features",
                                           msg.ErrorCode.BAD_FIELD)
                self.plans[p.robot] = p
        except (msg.MessageError, ValueError):
            self.rejected += 1

    def wait_for_trainer(self) -> None:
        """Pause while the trainer is gone (stop after ``trainer_timeout_s``) or too far behind.

        An acknowledgement that never comes (a lost message) stalls the arena for
        ``ack_timeout_s`` at most.
        """
        behind_since = time.monotonic()
        while not self.trainer_alive or self.seq - self.acked > self.s.max_lead:
            if self.trainer_alive:
                self.trainer_seen = time.monotonic()
                if time.monotonic() - behind_since > self.s.ack_timeout_s:
                    self.ack_timeouts += 1
                    self.acked = self.seq - 1
            if self.stop:
                raise ArenaStopped("the trainer said stop")
            if time.monotonic() - self.trainer_seen > self.s.trainer_timeout_s:
                raise ArenaStopped(f"no trainer for {self.s.trainer_timeout_s:.0f} s")
            self.pump(0.1)
        if self.stop:
            raise ArenaStopped("the trainer said stop")

    def wait_for_robots(self) -> None:
        deadline = time.monotonic() + self.s.startup_timeout_s
        while not set(range(self.s.robots)) <= self.robot_tokens:
            if time.monotonic() > deadline:
                raise ArenaStopped(f"only robots {sorted(self.robot_tokens)} of {self.s.robots} came up")
            self.pump(0.1)

    # ------------------------------------------------------------------ steps

    def ask(self) -> list[msg.Plan]:
        """Send every robot its map update and a request to decide; their plans."""
        w = self.env.world
        truth = w.truth.cells.ravel()
        self.decide_seq += 1
        self.plans = {}
        for u in range(w.n):
            cells = np.concatenate(w.drain_changes(u))
            self.node.put(msg.key(self.s.arena_run, "robot", u, "decide"),
                          msg.Decide(self.episode, self.env.steps, self.decide_seq, u, w.shape, w.poses[u],
                                     msg.Cells(cells, truth[cells]), self.s.obs_size, self.env.config.min_frontier,
                                     self.s.max_moves, self.s.noise_rate * np.pi,
                                     direction_weight=self.s.direction_weight, info_weight=self.s.info_weight,
                                     obs=self.env.obs_spec.kind, obs_scales=self.env.obs_spec.scales,
                                     scorer=self.scorer_ask(u) if self.s.scorer else None))
        deadline = time.monotonic() + self.s.plan_timeout_s
        while len(self.plans) < w.n:
            if self.stop:
                raise ArenaStopped("the trainer said stop")
            missing = set(range(w.n)) - self.robot_tokens
            if missing:
                raise ArenaStopped(f"robot {sorted(missing)} died")
            if time.monotonic() > deadline:
                raise ArenaStopped(f"no plan within {self.s.plan_timeout_s:.0f} s")
            self.pump(0.05)
        return [self.plans[u] for u in range(w.n)]

    def scorer_ask(self, u: int) -> msg.ScorerAsk:
        """What robot ``u`` builds its candidates from: its teammates' poses and claimed goals, in robot order."""
        w, s = self.env.world, self.s
        return msg.ScorerAsk(k_max=s.k_max, sensor_range=self.env.config.sensor_range, temperature=s.temperature,
                             on_goal=s.decide == "goal", stay_cost=s.stay_cost,
                             mates=[w.poses[v] for v in range(w.n) if v != u],
                             claimed=[g for v, g in enumerate(self.claimed) if v != u and g is not None])

    def run_episode(self) -> msg.EpisodeEnd:
        """One episode (its transitions sent as they come); its summary, sent after its last step."""
        env = self.env
        t0 = time.perf_counter()
        obs_d, _ = env.reset()
        total = self.scorer_steps() if self.s.scorer else self.actor_steps(obs_d)
        m = env.world.metrics.summary()
        end = msg.EpisodeEnd(self.s.arena, self.episode, float(total.mean()), m["coverage"], m["d98"], m["overlap"],
                             env.steps, time.perf_counter() - t0)
        self.node.put(msg.key(self.s.run, "train", "transition", self.s.arena), end)  # after its last step
        self.episode += 1
        return end

    def actor_steps(self, obs_d: dict) -> np.ndarray:
        """A direction actor's episode from the observations ``obs_d``, one :class:`~fleet.messages.Transition`
        a step; each robot's return."""
        env = self.env
        agents = env.possible_agents
        obs = np.stack([obs_d[a] for a in agents])
        state = env.state()
        total = np.zeros(len(agents))
        while True:
            self.wait_for_trainer()
            plans = self.ask()
            cols = env.world.shape[1]
            paths = [np.stack(np.divmod(p.path, cols), axis=1) if p.path.size else None for p in plans]
            obs_d, rew, term, trunc, _ = env.advance(paths)
            r = np.array([rew[a] for a in agents], np.float32)
            next_obs = np.stack([obs_d[a] for a in agents])
            next_state = env.state()
            terminated = any(term.values())
            self.node.put(msg.key(self.s.run, "train", "transition", self.s.arena),
                          msg.Transition(self.s.arena, self.seq, self.episode, env.steps, obs, state,
                                         np.array([p.action for p in plans], np.float32), r, next_obs, next_state,
                                         terminated, [p.weights_version for p in plans]))
            self.seq += 1
            total += r
            obs, state = next_obs, next_state
            if terminated or any(trunc.values()):
                return total

    def scorer_steps(self) -> np.ndarray:
        """A frontier scorer's episode, as :meth:`agents.scorer.Slot.step` steps it; each robot's return.

        A step's transition waits for the next step's plans (their candidates are its ``next_feats``);
        transitions go out in blocks of ``block``, the last one at the episode's end.
        """
        env, w, s = self.env, self.env.world, self.s
        self.claimed = [None] * w.n
        total = np.zeros(w.n)
        block: list[dict] = []
        last: dict | None = None
        while True:
            self.wait_for_trainer()
            plans = self.ask()
            chosen = [p.scored for p in plans]
            feats = np.stack([c.features for c in chosen])
            mask = np.stack([c.mask for c in chosen])
            if last is not None:
                block.append({**last, "next_feats": feats, "next_mask": mask})
                if len(block) >= s.block:
                    self.send_block(block)
            cols = w.shape[1]
            paths = [np.stack(np.divmod(p.path, cols), axis=1) if p.path.size else None for p in plans]
            acted = self.settle_stays(chosen, paths)
            state, cov0, dist0 = env.state(), w.coverage, w.metrics.distance.copy()
            _, rew, term, trunc, _ = env.advance(paths)
            if s.reward == "team":
                r = np.full(w.n, team_reward(float((w.metrics.distance - dist0).sum()), w.n, env.config.max_moves,
                                             cov0, w.coverage, s.gamma, s.progress_weight), np.float32)
            else:
                r = np.array([rew[a] for a in env.possible_agents], np.float32)
            total += r
            done = any(term.values())
            last = {"state": state, "feats": feats, "mask": mask,
                    "action": np.stack([c.features[k] if k >= 0 else np.zeros(N_FEATURES, np.float32)
                                        for c, k in zip(chosen, acted, strict=True)]),
                    "rewards": r, "next_state": env.state(), "done": np.float32(done),
                    "decided": np.array([c.decided for c in chosen], np.float32),
                    "versions": [p.weights_version for p in plans]}
            if done or any(trunc.values()):
                final = [self.candidates(u) for u in range(w.n)]
                block.append({**last, "next_feats": np.stack([c.features for c in final]),
                              "next_mask": np.stack([c.mask for c in final])})
                self.send_block(block)
                return total

    def settle_stays(self, chosen: list[msg.ScorerChoice], paths: list[np.ndarray | None]) -> list[int]:
        """Take the robots' choices in id order as in-process training does (:meth:`agents.scorer.Slot.step`):
        a stay stands only while another robot holds a goal, else the robot drives to its nearest candidate
        (its path set in ``paths``). Sets the claimed goals; returns each robot's acted-on candidate row."""
        stay = [c.decided and c.choice >= 0 and c.choice == c.k - 1 and self.s.stay_cost > 0 for c in chosen]
        stands = settle_stays(stay, [c.goal is not None for c in chosen], [g is not None for g in self.claimed])
        acted = [c.choice for c in chosen]
        goals = [c.goal for c in chosen]
        for u, (s, ok) in enumerate(zip(stay, stands, strict=True)):
            if s and not ok:  # the robot's own candidates (the ask it answered), rebuilt here: the nearest
                nearest = self.candidates(u)
                paths[u], goals[u], acted[u] = nearest.paths[0], (int(nearest.goals[0, 0]), int(nearest.goals[0, 1])), 0
        self.claimed = goals
        return acted

    def candidates(self, u: int) -> Candidates:
        """Robot ``u``'s candidate frontiers as the world sees its map (the episode's last state only)."""
        w, cfg = self.env.world, self.env.config
        ask = self.scorer_ask(u)
        return observe(w.local_map(u), w.poses[u], ask.mates, ask.claimed, cfg.min_frontier, self.s.k_max,
                       cfg.sensor_range, self.s.stay_cost)

    def send_block(self, block: list[dict]) -> None:
        """Send ``block``'s transitions as one :class:`~fleet.messages.ScorerTransitions` and empty it."""
        n, sd = block[0]["feats"].shape[0], block[0]["state"].shape[0]
        arrays = {k: np.stack([row[k] for row in block]) for k in msg.SCORER_ARRAYS}
        self.node.put(msg.key(self.s.run, "train", "transition", self.s.arena), msg.ScorerTransitions(
            arena=self.s.arena, seq=self.seq, episode=self.episode, m=len(block), n=n, k=self.s.rows, f=N_FEATURES,
            state_dim=sd, versions=[row["versions"] for row in block], **arrays))
        self.seq += len(block)
        block.clear()

    def run(self) -> str:
        """Episodes until stopped; why it stopped."""
        try:
            self.wait_for_robots()
            while True:
                self.run_episode()
        except ArenaStopped as exc:
            return str(exc)
        finally:
            self.release_robots()

    def release_robots(self) -> None:
        w = self.env.world
        shape = w.shape if w is not None else (1, 1)
        for u in range(self.s.robots):
            self.node.put(msg.key(self.s.arena_run, "robot", u, "decide"),
                          msg.Decide(self.episode, 0, 0, u, shape, (0, 0), msg.Cells.empty(), 1, 1, 1, 0.0, True))



def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fleet arena", description="One training arena: a world and its robots.")
    add_arena_arguments(p)
    a = p.parse_args(argv)
    s = settings_from(ArenaSettings, a)
    s.run = msg.check_run_name(s.run)
    if s.arena is None:
        s.arena = secrets.randbelow(2**31)
    return run_arena(s, a.connect, a.logs)


def add_arena_arguments(p: argparse.ArgumentParser) -> None:
    add_training_arguments(p)
    add_options(p, ArenaSettings, ["arena"])
    add_options(p, ArenaSettings, SCORER_OPTIONS)
    add_endpoints_argument(p, "--connect", "the trainer's Zenoh endpoints", required=True)
    add_options(p, ArenaSettings, ["trainer_timeout_s"])
    p.add_argument("--logs", type=Path, default=None, help="folder for the robots' logs (default: discard)")


def run_arena(s: ArenaSettings, connect: list[str], logs: Path | None) -> int:
    """Open the arena's router (joined to the trainer), spawn its robots, run episodes; the exit code."""
    arena_id = s.arena
    local = f"tcp/127.0.0.1:{free_port()}"
    try:
        node = Node(make_config("router", listen=[local], connect=connect), block=True)
    except ConnectionError as exc:
        log.error(f"fleet arena: error: {exc}")
        return 3
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM leaves like Ctrl-C
    robots: list[subprocess.Popen] = []
    with node:
        try:
            arena = Arena(s, node)
            if logs is not None:
                logs.mkdir(parents=True, exist_ok=True)
            for u in range(s.robots):
                robots.append(spawn(
                    python_module("fleet.train_robot", *settings_argv(TrainRobotSettings(
                        s.run, s.arena_run, u, seed=s.seed * 7919 + arena_id)), *option_words(connect=[local])),
                    None if logs is None else logs / f"arena{arena_id}-robot{u}.log"))
            log.info(f"fleet arena {arena_id}: {s.robots} robots (pids {[r.pid for r in robots]}), "
                     f"trainer at {' '.join(connect)}")
            why = arena.run()
            log.info(f"fleet arena {arena_id}: stopped after {arena.episode} episodes: {why}; "
                     f"{arena.rejected} bad messages rejected, {arena.ack_timeouts} ack timeouts")
            return 0 if "said stop" in why else 1
        except KeyboardInterrupt:
            return 130
        except (MapError, ValueError) as exc:
            log.error(f"fleet arena: error: {exc}")
            return 2
        finally:
            reap(robots, grace_s=5.0)


if __name__ == "__main__":
    from fleet.options import setup_logging

    setup_logging()
    sys.exit(main())
