"""Exploration policies behind one interface (:class:`~agents.policies.base.Policy`).

``make_policy(name)`` builds one by name; ``POLICIES`` lists the names.
"""

from __future__ import annotations

import inspect

from agents.policies.base import Decision, Observation, Policy
from agents.policies.coordinated import Coordinated, CoordinatedAssignment
from agents.policies.cost_function import CostFunction
from agents.policies.greedy import Greedy
from agents.policies.learned import DDPGPolicy, Learned, MADDPGPolicy
from agents.policies.mmpf import MMPF
from agents.policies.scorer import Scorer
from agents.policies.tuned import tuned_params

POLICIES: dict[str, type[Policy]] = {
    Greedy.name: Greedy,
    CostFunction.name: CostFunction,
    Coordinated.name: Coordinated,
    CoordinatedAssignment.name: CoordinatedAssignment,
    MMPF.name: MMPF,
    MADDPGPolicy.name: MADDPGPolicy,
    DDPGPolicy.name: DDPGPolicy,
    Learned.name: Learned,
    Scorer.name: Scorer,
}
#: Policies that need no trained weights.
CLASSICAL = ("greedy", "cost_function", "coordinated", "coordinated_assignment", "mmpf")
#: Policies that run a trained actor (shipped in ``agents/trained/`` or given with ``weights``).
LEARNED = ("maddpg", "ddpg", "learned", "scorer")
#: What ``fleet up`` and ``fleet explore`` run unless told otherwise: the method with the least D98 on the
#: validation maps of the generalization protocol (README, "The generalization protocol").
DEFAULT_POLICY = "scorer"


def make_policy(name: str, untuned: bool = False, **kwargs) -> Policy:
    """A policy by name, e.g. ``make_policy("greedy")``; unknown names list the known ones.

    Keyword arguments a policy does not take (``robot``, ``weights`` for learned
    actors) are dropped, so callers can pass them to every policy alike. Parameters
    tuned on the training maps (``agents/policies/tuned.json``) are the defaults
    where they were adopted (they also won on the validation maps), unless ``untuned``
    or the name ends in ``@untuned``; ``NAME@tuned`` takes them even where they were
    not adopted. Explicit keyword arguments win over all of these.
    """
    base, _, tag = name.partition("@")
    if tag not in ("", "tuned", "untuned"):
        raise ValueError(f"{name!r}: the only tags are @tuned and @untuned")
    try:
        cls = POLICIES[base]
    except KeyError:
        raise ValueError(f"unknown policy {base!r}; choose from {', '.join(sorted(POLICIES))}") from None
    accepted = inspect.signature(cls.__init__).parameters
    given = {k: v for k, v in kwargs.items() if k in accepted and v is not None}
    untuned = untuned or tag == "untuned"
    params = ({} if untuned else tuned_params(base, adopted_only=tag != "tuned")) | given
    return cls(**params)


__all__ = ["CLASSICAL", "DEFAULT_POLICY", "LEARNED", "POLICIES", "Decision", "Observation", "Policy", "make_policy"]
