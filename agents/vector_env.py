"""Several exploration environments stepped together, as arrays (what vectorised training runs).

Each environment keeps its own map draw, world and random stream; stepping them
together lets one batched actor call serve every robot of every environment and
the replay buffer take a whole block of transitions at once. A finished episode
is reset at once (auto-reset), so the arrays always hold a live episode per slot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.env import ExplorationEnv


@dataclass
class VectorStep:
    """One step of every environment: the transitions (o' is the step's own result, before any reset),
    the observations to act on next (a reset episode's first where one ended), and finished episodes."""

    next_obs: np.ndarray  # (E, n, obs_dim)
    next_state: np.ndarray  # (E, state_dim)
    rewards: np.ndarray  # (E, n)
    terminated: np.ndarray  # (E,) 98% reached: no bootstrapping past it
    obs: np.ndarray  # (E, n, obs_dim)
    state: np.ndarray  # (E, state_dim)
    finished: list[dict]  # one summary per episode that ended this step, with its slot ``env``


class VectorEnv:
    """``E`` :class:`ExplorationEnv` s with the same robots, stepped in lock-step."""

    def __init__(self, envs: list[ExplorationEnv]) -> None:
        if not envs:
            raise ValueError("a vector of environments needs at least one")
        if len({(e.obs_dim, e.state_dim, len(e.possible_agents)) for e in envs}) != 1:
            raise ValueError("every environment must have the same robots and observation sizes")
        self.envs = envs
        self.n = len(envs[0].possible_agents)
        self.obs = np.zeros((len(envs), self.n, envs[0].obs_dim), np.float32)
        self.state = np.zeros((len(envs), envs[0].state_dim), np.float32)
        self.returns = np.zeros((len(envs), self.n))

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, seeds: list[int | None] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Start an episode in every slot (``seeds[e]`` reseeds slot e); the observations and states."""
        for e in range(len(self.envs)):
            self._reset(e, None if seeds is None else seeds[e])
        return self.obs.copy(), self.state.copy()

    def _reset(self, e: int, seed: int | None = None) -> None:
        env = self.envs[e]
        obs, _ = env.reset(seed=seed)
        self.obs[e] = np.stack([obs[a] for a in env.possible_agents])
        self.state[e] = env.state()
        self.returns[e] = 0.0

    def step(self, actions: np.ndarray) -> VectorStep:
        """Every environment takes its robots' actions (E, n); finished episodes are summarised and reset."""
        E = len(self.envs)
        next_obs, next_state = np.empty_like(self.obs), np.empty_like(self.state)
        rewards, terminated = np.zeros((E, self.n), np.float32), np.zeros(E, bool)
        finished = []
        for e, env in enumerate(self.envs):
            agents = env.possible_agents
            nxt, rew, term, trunc, _ = env.step({a: actions[e, u: u + 1] for u, a in enumerate(agents)})
            next_obs[e] = np.stack([nxt[a] for a in agents])
            next_state[e] = env.state()
            rewards[e] = [rew[a] for a in agents]
            terminated[e] = any(term.values())
            self.returns[e] += rewards[e]
            if terminated[e] or any(trunc.values()):
                finished.append({"env": e, **episode_summary(env, self.returns[e])})
                self._reset(e)
            else:
                self.obs[e], self.state[e] = next_obs[e], next_state[e]
        return VectorStep(next_obs, next_state, rewards, terminated, self.obs.copy(), self.state.copy(), finished)


def episode_summary(env: ExplorationEnv, returns: np.ndarray) -> dict:
    """The figures of an episode that just ended in ``env``: return per robot and the world's metrics."""
    m = env.world.metrics.summary()
    return {"reward": float(returns.mean()), "rewards": returns.tolist(), "steps": env.steps,
            "coverage": m["coverage"], "d90": m["d90"], "d98": m["d98"], "overlap": m["overlap"]}
