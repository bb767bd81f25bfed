"""A learned actor (MADDPG or DDPG) as a policy: direction from the actor, frontier by the angle rule.

Runs exported weights with numpy only (:class:`~agents.actor_numpy.NumpyActor`), so a
robot process needs no torch. The observation is encoded exactly as in
:class:`agents.env.ExplorationEnv` (the kind, size and scales the actor's metadata
records; a file without them is pooled), and the direction picks a frontier with the same
rule (:func:`agents.observation.select_frontier`).
"""

from __future__ import annotations

from pathlib import Path

from agents.actor_numpy import NumpyActor
from agents.navigation import Surveyor
from agents.observation import DIRECTION_WEIGHT, ObsSpec, frontier_for
from agents.policies.base import Decision, Observation, Policy

TRAINED = Path(__file__).resolve().parents[1] / "trained"


class Learned(Policy):
    """Follows a trained actor.

    ``weights`` is a folder of ``actor_<u>.npz`` files, one file, or an actor in memory
    (training evaluates its actors through this very policy).
    """

    name = "learned"

    def __init__(self, min_frontier_size: int = 5, weights: str | Path | NumpyActor | None = None,
                 robot: int = 0) -> None:
        super().__init__(min_frontier_size)
        if isinstance(weights, NumpyActor):
            self.actor, path = weights, "actor"
        else:
            path = Path(weights) if weights is not None else TRAINED / self.default_folder
            if path.is_dir():
                files = sorted(path.glob("actor_*.npz"))
                if not files:
                    raise FileNotFoundError(f"{path}: no actor_<u>.npz files")
                path = files[robot % len(files)]
            self.actor = NumpyActor.load(path)
        self.obs = ObsSpec.from_meta(self.actor.meta)
        self.direction_weight = float(self.actor.meta.get("direction_weight", DIRECTION_WEIGHT))
        self.info_weight = float(self.actor.meta.get("info_weight", 0.0))
        self.obs.check(self.actor.obs_dim, str(path))

    default_folder = "maddpg"

    def decide(self, obs: Observation) -> Decision | None:
        action = self.angle(obs)
        with Surveyor(obs.known, obs.pose, self.min_frontier_size) as sv:
            goal = frontier_for(sv, obs.pose, action, self.direction_weight, self.info_weight)
            return None if goal is None else self.go_along(sv, goal)

    def angle(self, obs: Observation) -> float:
        """The direction the rule steers by: the actor's output for the encoded observation."""
        return float(self.actor(self.obs.encode(obs.known, obs.pose))[0])


class MADDPGPolicy(Learned):
    """The shipped MADDPG actors (``agents/trained/maddpg``)."""

    name = "maddpg"
    default_folder = "maddpg"


class DDPGPolicy(Learned):
    """The shipped DDPG actors (``agents/trained/ddpg``)."""

    name = "ddpg"
    default_folder = "ddpg"
