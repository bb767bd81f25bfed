"""A robot process in training mode: its current actor, its local map, exploration noise.

Part of an arena (:mod:`fleet.arena`). Loop: receive a :class:`~fleet.messages.Decide`
from the arena's world (what its map gained) -> merge it into the local map -> encode
its observation -> run its actor (numpy, no torch) plus Gaussian noise -> pick the
frontier that direction selects and plan the path -> send a :class:`~fleet.messages.Plan`.
Training the frontier scorer (a Decide with ``scorer``), it builds its candidate frontiers
instead (:func:`agents.candidates.observe`), samples one from the scorer's softmax at the
arena's temperature (seeded) and sends their features, mask and the chosen index with the path.
Actor weights arrive from the trainer at any time and are swapped in between
decisions; the robot never sees a critic. Until its first weights arrive it holds
the pending decision.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time

import numpy as np

from agents.actor_numpy import NumpyActor
from agents.candidates import observe
from agents.env import plan_path
from agents.observation import ObsSpec
from agents.scorer_act import kept_choice, needs_decision, rest_of_path, sample_choice
from agents.scorer_numpy import NumpyScorer
from fleet import messages as msg
from fleet.options import settings_from
from fleet.settings import TrainRobotSettings, add_train_robot_arguments
from fleet.transport import Node, config_from_args
from world.grid import UNKNOWN

log = logging.getLogger(__name__)


def wrap(a: float) -> float:
    """An angle wrapped to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def weights_obs(w: msg.Weights) -> ObsSpec:
    """The observation a Weights message's actor takes (checked when the message was decoded)."""
    return ObsSpec(w.obs, w.obs_size, w.obs_scales)


class AlgoMismatch(RuntimeError):
    """The trainer's weights are of one algorithm and the arena's decisions of another: a setup error."""


class TrainingRobot:
    """One robot of an arena: a Zenoh node, an actor from the trainer, a local map from the world."""

    def __init__(self, node: Node, run: str, arena_run: str, robot: int, seed: int = 0,
                 world_timeout_s: float = 30.0) -> None:
        self.node, self.run, self.arena_run, self.robot = node, run, arena_run, robot
        self.rng = np.random.default_rng([seed, robot])
        self.world_timeout_s = world_timeout_s
        self.actor: NumpyActor | NumpyScorer | None = None
        self.obs: ObsSpec | None = None  # the observation a direction actor takes
        self.version = -1
        self.next_weights: msg.Weights | msg.ScorerWeights | None = None
        self.path: np.ndarray | None = None  # a scorer robot's path to its goal, pose first
        self.goal: tuple[int, int] | None = None  # and the goal it claimed
        self.local: np.ndarray | None = None
        self.episode = -1
        self.pending: msg.Decide | None = None
        self.rejected = 0
        self.decisions = 0
        node.subscribe(msg.key(arena_run, "robot", robot, "decide"), "decide")
        node.subscribe(msg.key(run, "train", "weights", robot), "weights")
        node.watch_liveliness(msg.key(arena_run, "alive", "world"), "world")
        node.token(msg.key(arena_run, "alive", "robot", robot))

    def swap_weights(self) -> None:
        """Take the newest weights that arrived (between decisions only)."""
        w = self.next_weights
        if w is not None and w.version > self.version:
            if isinstance(w, msg.ScorerWeights):
                self.actor = NumpyScorer(w.arrays(), {"prior": w.prior} if w.prior is not None else {})
                self.obs = None
            else:
                self.actor = NumpyActor(w.weights, w.biases, {**weights_obs(w).meta(), "algo": w.algo})
                self.obs = weights_obs(w)
            self.version = w.version
        self.next_weights = None

    def decide(self, d: msg.Decide) -> None:
        """Merge the map update, choose (a direction with noise, or a scorer's sampled candidate), plan, and
        answer with a plan."""
        if d.episode != self.episode or self.local is None or self.local.shape != d.shape:
            self.local = np.full(d.shape, UNKNOWN, dtype=np.uint8)
            self.episode = d.episode
            self.path = self.goal = None
        self.local.reshape(-1)[d.cells.index] = d.cells.state
        self.swap_weights()
        if isinstance(self.actor, NumpyScorer) != (d.scorer is not None):
            sent, runs = ("scorer", "maddpg/ddpg") if d.scorer is None else ("direction-actor", "scorer")
            raise AlgoMismatch(f"robot {self.robot}: the trainer sends {sent} weights but this arena runs --algo "
                               f"{runs}: start the arena with the trainer's --algo")
        scored = None
        if d.scorer is not None:
            scored = self.choose_candidate(d, d.scorer)
            action, path = 0.0, self.path
        else:
            action, path = self.choose_direction(d)
        cols = d.shape[1]
        flat = np.zeros(0, np.int64) if path is None else path[: d.max_moves + 1, 0] * cols + path[: d.max_moves + 1, 1]
        self.node.put(msg.key(self.arena_run, "robot", self.robot, "plan"),
                      msg.Plan(d.seq, self.robot, d.episode, action, flat, self.version, scored=scored))
        self.decisions += 1

    def choose_direction(self, d: msg.Decide) -> tuple[float, np.ndarray | None]:
        """A direction actor's action plus Gaussian noise, and the path to the frontier it selects."""
        spec = ObsSpec(d.obs, d.obs_size, d.obs_scales)
        if not isinstance(self.actor, NumpyActor) or spec != self.obs:
            raise ValueError(f"the arena asks for the {spec} observation, the weights take the {self.obs} one")
        noise = d.noise * float(self.rng.standard_normal())
        action = wrap(float(self.actor(spec.encode(self.local, d.pose))[0]) + noise)
        return action, plan_path(self.local, d.pose, action, d.min_frontier, d.direction_weight, d.info_weight)

    def choose_candidate(self, d: msg.Decide, ask: msg.ScorerAsk) -> msg.ScorerChoice:
        """The scorer's step, as :meth:`agents.scorer.Slot.step` takes it: keep the goal or sample a candidate;
        ``self.path`` becomes the path to drive."""
        if not isinstance(self.actor, NumpyScorer):
            raise ValueError("the arena asks for a scorer's choice, the weights are a direction actor's")
        if self.path is not None:
            self.path = rest_of_path(self.path, d.pose)
        c = observe(self.local, d.pose, ask.mates, ask.claimed, d.min_frontier, ask.k_max, ask.sensor_range,
                    ask.stay_cost)
        decided = not ask.on_goal or needs_decision(self.path, self.local, self.goal)
        if not decided:
            choice = kept_choice(c, self.goal)
        elif c.count:
            choice = int(sample_choice(self.actor(c.features, c.mask), c.mask, ask.temperature, self.rng))
            if c.is_stay(choice):  # the arena may overrule it (agents.scorer_act.settle_stays)
                self.path, self.goal = None, None
            else:
                self.path, self.goal = c.paths[choice], (int(c.goals[choice, 0]), int(c.goals[choice, 1]))
        else:
            choice, self.path = -1, None
        return msg.ScorerChoice(choice=choice, decided=decided, goal=self.goal, features=c.features, mask=c.mask)

    def loop(self) -> int:
        """Until the world says done (0), it is gone for ``world_timeout_s`` (3), or the trainer and the arena run
        different algorithms (2)."""
        world_alive, world_seen = False, time.monotonic()
        parent = os.getppid()
        while True:
            if os.getppid() != parent:  # the arena process died (SIGKILL): its robots go with it
                log.warning(f"robot {self.robot}: arena process gone, stopping")
                return 3
            if not world_alive and time.monotonic() - world_seen > self.world_timeout_s:
                log.warning(f"robot {self.robot}: no arena world for {self.world_timeout_s:.0f} s, stopping")
                return 3
            item = self.node.inbox.get(timeout=0.1)
            if item is None:
                continue
            try:
                if item.tag == "world":
                    world_alive, world_seen = bool(item.alive), time.monotonic()
                elif item.tag == "weights":
                    w = msg.decode(item.payload, (msg.Weights, msg.ScorerWeights))
                    if w.robot != self.robot:
                        raise msg.MessageError("weights for another robot", msg.ErrorCode.FORGED)
                    if isinstance(w, msg.Weights):
                        weights_obs(w).check(NumpyActor(w.weights, w.biases).obs_dim, "weights")  # layers must fit
                    if self.next_weights is None or w.version > self.next_weights.version:
                        self.next_weights = w
                elif item.tag == "decide":
                    d = msg.decode(item.payload, msg.Decide)
                    if d.robot != self.robot:
                        raise msg.MessageError("decide for another robot", msg.ErrorCode.FORGED)
                    if d.done:
                        return 0
                    self.pending = d
            except (msg.MessageError, ValueError):
                self.rejected += 1
            if self.pending is not None and (self.actor is not None or self.next_weights is not None):
                d, self.pending = self.pending, None
                try:
                    self.decide(d)
                except AlgoMismatch as exc:
                    log.error(str(exc))
                    return 2
                except ValueError:  # weights that do not fit the observation: wait for better ones
                    self.rejected += 1
                    self.actor, self.version = None, -1



def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fleet-train-robot", description="One robot process of a training arena.")
    add_train_robot_arguments(p)
    a = p.parse_args(argv)
    s = settings_from(TrainRobotSettings, a)
    try:
        node = Node(config_from_args(a, "client"), block=True)
    except ConnectionError as exc:
        log.error(f"robot {s.robot}: {exc}")
        return 3
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM leaves like Ctrl-C
    with node:
        try:
            robot = TrainingRobot(node, s.run, s.arena_run, s.robot, s.seed, s.world_timeout_s)
            code = robot.loop()
            print(json.dumps({"robot": s.robot, "decisions": robot.decisions, "weights_version": robot.version,
                              "rejected": robot.rejected}), flush=True)
            return code
        except KeyboardInterrupt:
            return 130


if __name__ == "__main__":
    from fleet.options import setup_logging

    setup_logging()
    sys.exit(main())
