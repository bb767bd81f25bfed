"""Actor and critic networks (torch), and the export of an actor to plain arrays."""

from __future__ import annotations

import torch
from torch import nn

from agents.actor_numpy import NumpyActor


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """pi(o): observation -> direction in [-pi, pi] (``pi * tanh`` of an MLP)."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...] = (128, 64)) -> None:
        super().__init__()
        self.net = mlp([obs_dim, *hidden, 1])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.pi * torch.tanh(self.net(obs))

    def to_numpy(self, meta: dict | None = None) -> NumpyActor:
        linears = [m for m in self.net if isinstance(m, nn.Linear)]
        return NumpyActor([m.weight.detach().cpu().numpy() for m in linears],
                          [m.bias.detach().cpu().numpy() for m in linears], meta)


class Critic(nn.Module):
    """Q(x, a): a state-like input and the actions it is judged with -> a value."""

    def __init__(self, in_dim: int, act_dim: int, hidden: tuple[int, ...] = (128, 64)) -> None:
        super().__init__()
        self.net = mlp([in_dim + 2 * act_dim, *hidden, 1])

    def forward(self, x: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        # Angles enter as (cos, sin): -pi and pi are the same direction.
        return self.net(torch.cat([x, torch.cos(actions), torch.sin(actions)], dim=-1)).squeeze(-1)
