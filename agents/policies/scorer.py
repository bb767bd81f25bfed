"""The frontier scorer (``--policy scorer``): a trained attention actor scores the nearest frontier clusters.

Runs exported weights with numpy only (:class:`~agents.scorer_numpy.NumpyScorer`), so a robot
process needs no torch. The candidates and their features are built exactly as in training
(:func:`agents.candidates.candidate_set`), from the robot's map, its pose, and what teammates
shared (their poses and claimed goals); the robot drives to the highest-scoring candidate's goal.
"""

from __future__ import annotations

from pathlib import Path

from agents.actor_numpy import ActorFileError
from agents.candidates import K_MAX, N_FEATURES, Candidates, candidate_set
from agents.navigation import Surveyor
from agents.policies.base import Decision, Observation, Policy
from agents.scorer_numpy import NumpyScorer
from world.sensor import DEFAULT_RANGE

TRAINED = Path(__file__).resolve().parents[1] / "trained"


class Scorer(Policy):
    """Follows a trained frontier scorer; ``weights`` is a folder with ``scorer.npz``, the file, or one in memory.

    One weight set serves every robot (parameter sharing), so ``robot`` only names the caller.
    """

    name = "scorer"
    uses_shared = True

    def __init__(self, min_frontier_size: int = 5, weights: str | Path | NumpyScorer | None = None,
                 robot: int = 0) -> None:
        super().__init__(min_frontier_size)
        if weights is None or isinstance(weights, (str, Path)):
            path = Path(weights) if weights is not None else TRAINED / "scorer"
            self.actor = NumpyScorer.load(path / "scorer.npz" if path.is_dir() else path)
        else:  # a NumpyScorer, or any chooser with its n_features, meta and choose (the protocol's ablations)
            self.actor = weights
        if self.actor.n_features != N_FEATURES:
            raise ActorFileError(f"scorer takes {self.actor.n_features} features per candidate, "
                                 f"this version builds {N_FEATURES}")
        self.k_max = int(self.actor.meta.get("k_max", K_MAX))
        self.sensor_range = int(self.actor.meta.get("sensor_range", DEFAULT_RANGE))
        self.stay_cost = float(self.actor.meta.get("stay_cost", 0.0))  # > 0: the stay row (agents.candidates)

    def decide(self, obs: Observation) -> Decision | None:
        mates = [obs.teammates[v] for v in sorted(obs.teammates)]
        claimed = [obs.claimed[v] for v in sorted(obs.claimed)]
        with Surveyor(obs.known, obs.pose, self.min_frontier_size) as sv:
            c = candidate_set(sv, mates, claimed, self.k_max, self.sensor_range, self.stay_cost)
            best = self.choose(c)
            if best is None:
                return None
            if c.is_stay(best):
                return Decision.stay_at(obs.pose)
            return self.go_along(sv, (int(c.goals[best, 0]), int(c.goals[best, 1])))

    def choose(self, c: Candidates) -> int | None:
        """The row of ``c`` to act on (``None`` without candidates): the actor's pick."""
        return self.actor.choose(c.features, c.mask)
