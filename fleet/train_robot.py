"""A robot process in training mode: its current actor, its local map, exploration noise.

Part of an arena (:mod:`fleet.arena`). Loop: receive a :class:`~fleet.messages.Decide`
from the arena's world (what its map gained) -> merge it into the local map -> encode
its observation -> run its actor (numpy, no torch) plus Gaussian noise -> pick the
frontier that direction selects and plan the path -> send a :class:`~fleet.messages.Plan`.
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
from agents.env import plan_path
from agents.observation import ObsSpec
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


class TrainingRobot:
    """One robot of an arena: a Zenoh node, an actor from the trainer, a local map from the world."""

    def __init__(self, node: Node, run: str, arena_run: str, robot: int, seed: int = 0,
                 world_timeout_s: float = 30.0) -> None:
        self.node, self.run, self.arena_run, self.robot = node, run, arena_run, robot
        self.rng = np.random.default_rng([seed, robot])
        self.world_timeout_s = world_timeout_s
        self.actor: NumpyActor | None = None
        self.obs: ObsSpec | None = None  # the observation the actor takes
        self.version = -1
        self.next_weights: msg.Weights | None = None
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
            self.actor = NumpyActor(w.weights, w.biases, {**weights_obs(w).meta(), "algo": w.algo})
            self.obs = weights_obs(w)
            self.version = w.version
        self.next_weights = None

    def decide(self, d: msg.Decide) -> None:
        """Merge the map update, choose a direction with noise, plan, and answer with a plan."""
        if d.episode != self.episode or self.local is None or self.local.shape != d.shape:
            self.local = np.full(d.shape, UNKNOWN, dtype=np.uint8)
            self.episode = d.episode
        self.local.reshape(-1)[d.cells.index] = d.cells.state
        self.swap_weights()
        spec = ObsSpec(d.obs, d.obs_size, d.obs_scales)
        if spec != self.obs:
            raise ValueError(f"the arena asks for the {spec} observation, the weights take the {self.obs} one")
        obs = spec.encode(self.local, d.pose)
        action = wrap(float(self.actor(obs)[0]) + d.noise * float(self.rng.standard_normal()))
        path = plan_path(self.local, d.pose, action, d.min_frontier, d.direction_weight, d.info_weight)
        cols = d.shape[1]
        flat = np.zeros(0, np.int64) if path is None else path[: d.max_moves + 1, 0] * cols + path[: d.max_moves + 1, 1]
        self.node.put(msg.key(self.arena_run, "robot", self.robot, "plan"),
                      msg.Plan(d.seq, self.robot, d.episode, action, flat, self.version))
        self.decisions += 1

    def loop(self) -> int:
        """Until the world says done (0), or it is gone for ``world_timeout_s`` (3)."""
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
                    w = msg.decode(item.payload, msg.Weights)
                    if w.robot != self.robot:
                        raise msg.MessageError("weights for another robot", msg.ErrorCode.FORGED)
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
