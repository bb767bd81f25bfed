"""The learners' settings: :class:`Config` (MADDPG, DDPG) and :class:`ScorerConfig` (the frontier scorer).

They live apart from the learners (:mod:`agents.maddpg`, :mod:`agents.scorer`, which re-export them) so that
reading them needs no torch: ``fleet train`` declares its options from these fields, each with its help text
and value check in the field's metadata (see :func:`fleet.options.add_options`), before it imports a learner.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from agents.candidates import K_MAX

NOISE_RATE = 0.1  # the paper's exploration noise: an actor's action plus this times pi times N(0, 1)
DEVICES = ("cpu", "cuda", "auto")


@dataclass
class Config:
    """Training hyperparameters; defaults are the paper's (Section IV-C) where it gives them.

    The paper updates once per transition from one environment (Algorithm 1): that is
    :meth:`paper`. The defaults step ``envs`` = 8 environments together (one batched
    actor call for all of them, transitions stored in blocks) and make one update of
    ``batch_size`` = 50 every 4 transitions (``utd`` = 0.25, updates per transition):
    about 4x less gradient work per transition, which is what bounds training speed here.
    """

    ALGOS = ("maddpg", "ddpg")  # what this config trains (not a field: ScorerConfig trains "scorer")

    algo: str = field(default="maddpg", metadata={  # or "ddpg"
        "help": "scorer: the attention frontier scorer (agents/scorer.py)"})
    episodes: int = field(default=1000, metadata={"help": None, "check": "positive"})
    lr_actor: float = field(default=5e-5, metadata={
        "help": "actor learning rate (default: the paper's 5e-5)", "check": "positive"})
    lr_critic: float = field(default=5e-5, metadata={
        "help": "critic learning rate (default: the paper's 5e-5)", "check": "positive"})
    gamma: float = field(default=0.95, metadata={
        "help": "discount of the return (default: the paper's 0.95)", "check": "probability"})
    tau: float = field(default=0.6, metadata={
        "help": "soft target update as in Algorithm 1: target = tau * online + (1 - tau) * target (default: the "
                "paper's 0.6)", "check": "probability"})
    noise_rate: float = field(default=NOISE_RATE, metadata={
        "help": "exploration noise: the action plus this times pi times a standard normal", "check": "nonnegative"})
    buffer_size: int = 3000
    batch_size: int = field(default=50, metadata={
        "help": "transitions per update (default: the paper's 50)", "check": "positive"})
    utd: float = field(default=0.25, metadata={  # gradient updates per environment transition
        "help": "gradient updates per transition (default 0.25; the paper: 1)", "check": "positive"})
    envs: int = field(default=8, metadata={  # stepped together (vectorised); their episodes interleave
        "help": "in process: environments stepped together (default 8; the paper: 1)", "check": "positive"})
    eval_every: int = field(default=10, metadata={
        "help": "episodes between evaluations and checkpoints", "check": "positive"})
    eval_episodes: int = field(default=5, metadata={  # with fixed starts the evaluation jitters them (fleet train)
        "help": "noise-free runs per evaluation (the best evaluation's actors are kept in OUT/best)",
        "check": "positive"})
    hidden: tuple[int, ...] = (128, 64)
    seed: int = 0
    torch_threads: int = field(default=1, metadata={
        "help": "torch's threads while the environments step (1: the other core steps them; a learner process "
                "uses every core while they wait)", "check": "positive"})
    device: str = field(default="cpu", metadata={
        "help": "where the networks learn (auto: cuda when a GPU is present)", "choices": list(DEVICES)})
    overlap: bool = field(default=True, metadata={  # a step's updates on a second thread while the environments step
        "help": "run the updates between environment steps instead of beside them (same results, slower)",
        "flag": "--no-overlap", "negate": True})

    @classmethod
    def paper(cls, **overrides) -> Config:
        """The paper's schedule: one environment, one update per transition (with its other defaults)."""
        return cls(**{"utd": 1.0, "envs": 1, **overrides})

    def __post_init__(self) -> None:
        if self.algo not in self.ALGOS:
            raise ValueError(f"algo must be {' or '.join(self.ALGOS)}, got {self.algo!r}")
        if not self.utd > 0 or self.batch_size < 1 or self.envs < 1:
            raise ValueError("utd must be > 0, batch_size and envs >= 1")
        if self.device not in DEVICES:
            raise ValueError(f"device must be cpu, cuda or auto, got {self.device!r}")
        self.hidden = tuple(self.hidden)


@dataclass
class ScorerConfig(Config):
    """:class:`Config` with the scorer's own settings and defaults (ours, not the paper's)."""

    ALGOS = ("scorer",)
    PRIORS = ("none", "cost_function", "cost_function@untuned")
    DECIDE = ("step", "goal")
    TEACHERS = ("critic", "rollout")
    SELECT_ON = ("train", "validation")
    REWARDS = ("gain", "team")
    GRADIENTS = ("relaxed", "expected")

    algo: str = "scorer"
    lr_actor: float = 3e-4
    lr_critic: float = 1e-3
    tau: float = 0.05
    batch_size: int = 64
    buffer_size: int = 20000
    temperature: float = field(default=0.5, metadata={  # of the relaxed choice (and of exploration sampling)
        "help": "scorer: softmax temperature of the relaxed choice and of exploration (default 0.5)",
        "check": "positive"})
    reward_scale: float = 0.1  # rewards (cells per cell travelled) times this, for the critic's targets
    scorer_hidden: int = 64
    k_max: int = K_MAX
    prior: str = field(default="none", metadata={  # "cost_function@untuned": the constructor's weights instead of
        # agents/policies/tuned.json's
        "help": "scorer: a fixed linear score the network corrects; cost_function: the (tuned) cost function's "
                "trade-off on the candidate features, @untuned: with its constructor's weights (default none)",
        "choices": list(PRIORS)})
    decide: str = field(default="step", metadata={
        "help": "scorer: re-decide every environment step, or only on reaching the goal or losing it as a "
                "frontier, as deployed robots do (default step)", "choices": list(DECIDE)})
    reward: str = field(default="gain", metadata={
        "help": "scorer: gain: the environment's per-robot reward (the paper's); team: the team's travel with "
                "coverage shaping, one reward for all robots (default gain)", "choices": list(REWARDS)})
    progress_weight: float = field(default=100.0, metadata={  # reward="team": k of the coverage potential
        "help": "scorer, --reward team: weight of the coverage potential (default 100)", "check": "positive"})
    teacher: str = field(default="critic", metadata={  # "critic": this module's CTDE; "rollout": scorer_rollout
        "help": "scorer: critic: CTDE critics on the step reward; rollout: each labelled decision's best "
                "candidates rolled out to the target coverage with the prior (agents/scorer_rollout.py; default "
                "critic)", "choices": list(TEACHERS)})
    rollout_candidates: int = field(default=3, metadata={
        "help": "scorer, --teacher rollout: the prior's best candidates rolled out per label (default 3)",
        "check": "positive"})
    label_prob: float = field(default=0.01, metadata={
        "help": "scorer, --teacher rollout: chance that a decision is labelled (default 0.01)",
        "check": "probability"})
    rollout_tau: float = field(default=25.0, metadata={
        "help": "scorer, --teacher rollout: cells of team distance per unit of the target's logits (default 25)",
        "check": "positive"})
    rollout_steps: int = field(default=20, metadata={
        "help": "scorer, --teacher rollout: minibatch steps after each run (default 20)", "check": "positive"})
    stay_cost: float = field(default=0.0, metadata={  # agents.candidates.stay_row
        "help": "scorer: > 0 adds a stay option to the candidates, scored by the prior as a frontier this many "
                "cells away that reveals nothing, offered while a teammate holds a goal (default 0: none)",
        "check": "nonnegative"})
    choice_gradient: str = field(default="relaxed", metadata={  # ScorerTrainer.update
        "help": "scorer: relaxed: the critic judges the softmax-weighted features of the candidates (a mixture no "
                "robot executes); expected: the actor maximises the softmax-weighted critic values of its real "
                "candidates, and targets take the target actor's best candidate (default relaxed)",
        "choices": list(GRADIENTS)})
    select_on: str = field(default="train", metadata={
        "help": "scorer: pick out/best by evaluations on the training maps' draws, or on the validation maps of "
                "world.splits (2 and 4 robots, --eval-episodes start seeds each; the test maps stay unseen) "
                "(default train)", "choices": list(SELECT_ON)})

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.temperature > 0 or self.k_max < 1 or self.scorer_hidden < 1:
            raise ValueError("temperature must be > 0, k_max and scorer_hidden >= 1")
        if self.prior not in self.PRIORS:
            raise ValueError(f"prior must be one of {', '.join(self.PRIORS)}, got {self.prior!r}")
        if self.decide not in self.DECIDE or self.reward not in self.REWARDS:
            raise ValueError(f"decide must be one of {', '.join(self.DECIDE)} and reward one of "
                             f"{', '.join(self.REWARDS)}, got {self.decide!r}, {self.reward!r}")
        if not self.progress_weight >= 0:
            raise ValueError("progress_weight must be >= 0")
        if self.choice_gradient not in self.GRADIENTS:
            raise ValueError(f"choice_gradient must be one of {', '.join(self.GRADIENTS)}, "
                             f"got {self.choice_gradient!r}")
        if self.select_on not in self.SELECT_ON:
            raise ValueError(f"select_on must be one of {', '.join(self.SELECT_ON)}, got {self.select_on!r}")
        if self.teacher not in self.TEACHERS:
            raise ValueError(f"teacher must be one of {', '.join(self.TEACHERS)}, got {self.teacher!r}")
        if self.rollout_candidates < 2 or not 0 < self.label_prob <= 1 or not self.rollout_tau > 0 \
                or self.rollout_steps < 1:
            raise ValueError("rollout_candidates >= 2, 0 < label_prob <= 1, rollout_tau > 0, rollout_steps >= 1")
