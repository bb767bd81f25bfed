"""A multi-agent exploration environment with the PettingZoo ``ParallelEnv`` API.

Built on the world simulator and the navigation stack, as in the seed paper:

- **Observation** of robot u (``obs``, :class:`agents.observation.ObsSpec`), one float32
  vector; a robot sees its own location only, never another robot's:

  - ``pooled`` (the paper's, the default): its whole local map as four channels (free,
    occupied, unknown, own position) pooled down to ``obs_size`` x ``obs_size`` (each
    pooled cell holds the fraction of its block in that state), then its own location
    (row, col) scaled to [0, 1]. What a pooled cell covers depends on the map's size.
  - ``egocentric``: per scale s of ``obs_scales``, the ``obs_size * s`` square centred on
    the robot cut into ``obs_size`` x ``obs_size`` blocks of s x s cells, each with its
    free, occupied and unknown fractions (outside the map: none of the three). No
    absolute location: the same surroundings give the same observation on any map.
- **Global state** (for the centralized critic only, either kind): the fused map's three
  channels plus one channel with every robot's position, pooled, then every robot's
  location (:meth:`ExplorationEnv.state`).
- **Action** of robot u: a direction a in [-pi, pi] (0 = east / +col, pi/2 = north
  / -row, counter-clockwise). The direction selects the target frontier: the
  reachable frontier cluster with the least ``path cost + direction_weight * gap``,
  gap the angle between a and the bearing to the cluster's nearest cell
  (:func:`agents.observation.select_frontier`).
- **Step**: every robot plans an optimal path (A*-equivalent, from its distance
  field) to its target and the world advances cell by cell, every robot moving
  along its path, for ``max_moves`` steps or until every robot reached its target.
  (Re-deciding as soon as a goal stops being a frontier would end most steps after
  one cell: the target is usually seen long before it is reached.)
- **Reward**, Eq. (3): ``r_u = g_u / d_u - p_u`` with ``g_u`` the cells robot u's own
  sensing explored first (new to everyone), ``d_u`` its travelled distance (at least
  1 cell), and ``p_u = penalty * o_u / d_u`` where ``o_u`` counts the cells u observed
  for the first time itself that another robot had already explored (its share of
  the overlap S_o).
- The episode ends at 98% coverage (terminated) or after ``max_steps`` decisions
  (truncated).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

from agents.navigation import Surveyor
from agents.observation import (
    DIRECTION_WEIGHT,
    EGO_SCALES,
    OBS_KINDS,
    ObsSpec,
    block_counts,
    encode_counts,
    frontier_for,
    pooled_vector,
)
from world.grid import Cell
from world.maps import GroundTruth, jittered_starts, random_starts
from world.sim import World, WorldConfig
from world.splits import load_maps


@dataclass(frozen=True)
class EnvConfig:
    """Settings of the learning environment.

    A field's metadata is the option that ``fleet train`` and its arenas declare for it (its help text; a
    ``check`` on the number; see :func:`fleet.options.add_options`); fields without are not options.
    """

    n_robots: int = field(default=2, metadata={"help": None, "check": "positive"})
    obs: str = field(default="pooled", metadata={
        "help": "what an actor observes: 'pooled', the whole local map pooled plus the robot's location (the "
                "paper's), or 'egocentric', robot-centred crops at --obs-scales (the same meaning on any map)",
        "choices": OBS_KINDS})  # agents.observation.ObsSpec
    obs_size: int = field(default=24, metadata={
        "help": "observation size: cells a side of the pooled map, or of each egocentric scale", "check": "positive"})
    obs_scales: tuple[int, ...] = field(default=EGO_SCALES, metadata={
        "help": "egocentric: map cells a side per observation cell, one crop per scale", "check": "positive",
        "metavar": "S"})
    sensor_range: int = 35
    max_steps: int = field(default=100, metadata={"help": "decisions per episode before truncation",
                                                   "check": "positive"})
    max_moves: int = field(default=10, metadata={"help": "cells moved per decision at most", "check": "positive"})
    target_coverage: float = 0.98
    penalty: float = field(default=1.0, metadata={
        "help": "reward, Eq. (3): weight of the overlap penalty p (cells another robot had explored / d)",
        "check": "nonnegative"})
    min_frontier: int = 5
    direction_weight: float = field(default=DIRECTION_WEIGHT, metadata={
        "help": "action -> frontier rule: path cost (cells) per radian between the action and a frontier's bearing "
                "(0: always the nearest frontier)", "check": "nonnegative"})
    info_weight: float = field(default=0.0, metadata={  # the rule's information term (observation.select_frontier)
        "help": "action -> frontier rule: path cost (cells) per unknown cell within the sensor range of a frontier "
                "(the cost-function baseline uses 0.02; 0: direction and path cost only)", "check": "nonnegative"})
    starts: tuple[Cell, ...] | None = field(default=None, metadata={
        "help": "fixed start cells (default: random)", "metavar": "R,C"})
    start_jitter: int = field(default=0, metadata={
        "help": "with --starts: each training episode moves each start to a free cell this many cells close (a "
                "policy that does not depend on the exact start cells)", "check": "nonnegative"})


def plan_path(known: np.ndarray, pose: Cell, action: float, min_frontier: int = 5,
              direction_weight: float = DIRECTION_WEIGHT, info_weight: float = 0.0) -> np.ndarray | None:
    """The path (k, 2) from ``pose`` to the frontier that direction ``action`` selects; ``None`` if none.

    The one rule both the in-process environment and a distributed robot process use
    (:func:`agents.observation.frontier_for`, as the ``Learned`` policy decides).
    """
    with Surveyor(known, pose, min_frontier) as sv:
        goal = frontier_for(sv, pose, action, direction_weight, info_weight)
        return None if goal is None else sv.path(goal)[0]


class ExplorationEnv(ParallelEnv):
    """PettingZoo ``ParallelEnv`` for multi-robot frontier exploration (see the module docstring)."""

    metadata = {"name": "fleet_exploration_v0", "render_modes": []}

    def __init__(self, maps: list[GroundTruth], config: EnvConfig | None = None, seed: int = 0,
                 track_changes: bool = False) -> None:
        if not maps:
            raise ValueError("the environment needs at least one map")
        self.maps = maps
        self.config = cfg = config or EnvConfig()
        self.possible_agents = [f"robot_{u}" for u in range(cfg.n_robots)]
        self.agents: list[str] = []
        self.render_mode = None
        self.obs_spec = ObsSpec.of(cfg.obs, cfg.obs_size, cfg.obs_scales)
        self.obs_dim = self.obs_spec.dim
        self.state_dim = 4 * cfg.obs_size**2 + 2 * cfg.n_robots
        self._obs_space = gymnasium.spaces.Box(0.0, 1.0, (self.obs_dim,), np.float32)
        self._act_space = gymnasium.spaces.Box(-np.pi, np.pi, (1,), np.float32)
        self.rng = np.random.default_rng(seed)
        self.world: World | None = None
        self.steps = 0
        self.track_changes = track_changes  # a distributed arena serves robots their map changes
        self._pooled: tuple | None = None  # see _shared_counts

    def observation_space(self, agent: str):
        return self._obs_space

    def action_space(self, agent: str):
        return self._act_space

    # --------------------------------------------------------------- encoding

    def observe(self, u: int) -> np.ndarray:
        w = self.world
        pooled = self._shared_counts() if self.obs_spec.kind == "pooled" else None
        if pooled is None:
            return self.obs_spec.encode(w.local_map(u), w.poses[u])
        return pooled_vector(pooled, w.shape, w.poses[u], self.config.obs_size)

    def _shared_counts(self) -> tuple[np.ndarray, int, int] | None:
        """The fused map's :func:`block_counts` while every local map equals it (``None`` otherwise): counted once
        per step, it serves every robot's pooled observation and the state (the same map gives the same counts).
        Kept while the world and its robot 0's map version stay the same (any change to the map bumps it)."""
        w = self.world
        if not w.maps_agree():
            return None
        key = (w, int(w.map_version[0]))
        if self._pooled is None or self._pooled[0] != key:
            self._pooled = (key, block_counts(w.fused, self.config.obs_size))
        return self._pooled[1]

    def state(self) -> np.ndarray:
        """The critics' input: the fused map pooled with every robot's position, then every robot's location.

        The same for both observation kinds, on purpose: the critic never leaves training, so
        only the actors need observations that transfer across maps; this state is already a
        fixed size on any map, it is the paper's, and keeping it leaves the trainer, the replay
        buffer and the transition messages as they are. (A robot-centred state would need one
        state per critic, n times the size.)
        """
        w = self.world
        pooled = self._shared_counts() or block_counts(w.fused, self.config.obs_size)
        grid = encode_counts(pooled, w.poses, self.config.obs_size).ravel()
        locs = np.array([[r / max(w.shape[0] - 1, 1), c / max(w.shape[1] - 1, 1)] for r, c in w.poses],
                        dtype=np.float32).ravel()
        return np.concatenate([grid, locs])

    def _observations(self) -> dict[str, np.ndarray]:
        return {a: self.observe(u) for u, a in enumerate(self.possible_agents)}

    # --------------------------------------------------------------- API

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        truth, starts = self.draw(self.rng)
        self.world = World(truth, starts, WorldConfig(self.config.sensor_range, 1), self.track_changes)
        self.agents = list(self.possible_agents)
        self.steps = 0
        infos = {a: {} for a in self.agents}
        return self._observations(), infos

    def draw(self, rng: np.random.Generator) -> tuple[GroundTruth, list[Cell]]:
        """An episode's map and start cells, as :meth:`reset` draws them from ``rng``."""
        truth = self.maps[int(rng.integers(len(self.maps)))]
        if not self.config.starts:
            return truth, random_starts(truth, self.config.n_robots, rng)
        starts = list(self.config.starts)
        if self.config.start_jitter:
            starts = jittered_starts(truth, starts, int(rng.integers(1, 2**31)), self.config.start_jitter)
        return truth, starts

    def plan(self, u: int, action: float) -> np.ndarray | None:
        """Robot u's path for direction ``action`` on its own local map (see :func:`plan_path`)."""
        w = self.world
        return plan_path(w.local_map(u), w.poses[u], action, self.config.min_frontier,
                         self.config.direction_weight, self.config.info_weight)

    def step(self, actions: dict[str, np.ndarray]):
        return self.advance([self.plan(u, float(np.asarray(actions[a]).reshape(-1)[0]))
                             for u, a in enumerate(self.possible_agents)])

    def advance(self, paths: list[np.ndarray | None]):
        """Move every robot along its path (``path[0]`` is its pose) and score the step; the ``step`` results.

        A move that is not a legal 8-connected step ends that robot's path there
        (counted in ``infos[agent]["rejected"]``): a distributed robot's path is checked, not trusted.
        """
        w = self.world
        cfg = self.config
        known_before = w.metrics.known
        dist0 = w.metrics.distance.copy()
        walk = w.walk(paths, cfg.max_moves, cfg.target_coverage)
        gain, seen_again, rejected, moves = walk.gain, walk.seen_again, walk.rejected, walk.steps
        self.steps += 1
        d = np.maximum(w.metrics.distance - dist0, 1.0)
        rewards = np.array(gain, dtype=float) / d - cfg.penalty * np.array(seen_again, dtype=float) / d
        done = w.coverage >= cfg.target_coverage or w.metrics.known == known_before and moves == 0
        truncated = self.steps >= cfg.max_steps
        obs = self._observations()
        infos = {a: {"gain": float(gain[u]), "distance": float(d[u]), "coverage": w.coverage,
                     "rejected": int(rejected[u])}
                 for u, a in enumerate(self.possible_agents)}
        terms = {a: bool(done) for a in self.possible_agents}
        truncs = {a: bool(truncated and not done) for a in self.possible_agents}
        rews = {a: float(rewards[u]) for u, a in enumerate(self.possible_agents)}
        if done or truncated:
            self.agents = []
        return obs, rews, terms, truncs, infos

    def render(self) -> None:
        return None

    def close(self) -> None:
        self.world = None



def parallel_env(map: str | Path | GroundTruth | list = "generated", n_robots: int = 2, seed: int = 0,
                 generated: int = 20, **config) -> ExplorationEnv:
    """The environment, PettingZoo style: ``parallel_env(map="office", n_robots=3)``.

    ``map`` takes what ``fleet train --map`` takes (bundled names, map files, folders of
    .yaml maps, ``"generated"`` for ``generated`` seeded layouts) or loaded maps, one or a
    list; the other keywords are :class:`EnvConfig` fields (``starts``, ``max_steps``, ...).
    """
    known = {f.name for f in fields(EnvConfig)}
    unknown = sorted(set(config) - known)
    if unknown:
        raise TypeError(f"parallel_env: unknown settings {unknown}; EnvConfig has {sorted(known)}")
    maps: list[GroundTruth] = []
    for spec in map if isinstance(map, list | tuple) else [map]:
        maps += [spec] if isinstance(spec, GroundTruth) else load_maps([str(spec)], generated, seed)
    return ExplorationEnv(maps, EnvConfig(n_robots=n_robots, **config), seed=seed)
