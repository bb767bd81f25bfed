"""Every robot's actor and critic (torch), each kind held as one module with a leading robot axis.

Robot u's networks are slice u of every weight: one batched matrix product runs all
robots' layers at once, and one optimizer step updates them all. The robots stay
independent: no weight is shared, and robot u's loss reaches only slice u. Layers are
initialised as ``torch.nn.Linear`` does (uniform within 1 / sqrt(fan-in)).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from agents.actor_numpy import NumpyActor


class Linears(nn.Module):
    """``n`` independent linear layers: x (n, B, in) -> (n, B, out) in one batched matrix product."""

    def __init__(self, n: int, in_dim: int, out_dim: int, fan_in: int | None = None, bias: bool = True) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(fan_in or in_dim)
        self.weight = nn.Parameter(torch.empty(n, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, out_dim).uniform_(-bound, bound)) if bias else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.bias is None:
            return torch.bmm(x, self.weight)
        return torch.baddbmm(self.bias, x, self.weight)


def _hidden(sizes: list[int], n: int) -> nn.ModuleList:
    return nn.ModuleList(Linears(n, a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True))


def _run(layers: nn.ModuleList, x: torch.Tensor) -> torch.Tensor:
    for layer in layers[:-1]:
        x = torch.relu(layer(x))
    return layers[-1](x)


class Actors(nn.Module):
    """pi_u(o_u) for every robot u: observations (n, B, obs_dim) -> directions (n, B) in [-pi, pi]."""

    def __init__(self, n: int, obs_dim: int, hidden: tuple[int, ...] = (128, 64)) -> None:
        super().__init__()
        self.n, self.obs_dim = n, obs_dim
        self.layers = _hidden([obs_dim, *hidden, 1], n)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.pi * torch.tanh(_run(self.layers, obs)).squeeze(-1)

    def to_numpy(self, u: int, meta: dict | None = None) -> NumpyActor:
        """Robot ``u``'s actor as plain arrays (weights as (out, in), like ``torch.nn.Linear``)."""
        return NumpyActor([layer.weight[u].detach().T.cpu().numpy() for layer in self.layers],
                          [layer.bias[u, 0].detach().cpu().numpy() for layer in self.layers], meta)


class Critics(nn.Module):
    """Q_u(x, a) for every robot u: inputs (n, B, in_dim), actions (n, B, act_dim) -> (n, B).

    Angles enter as (cos, sin): -pi and pi are the same direction. The first layer is
    split into an input part and an action part (the same layer as on their concatenation),
    so that an actor update recomputes only the action part.
    """

    def __init__(self, n: int, in_dim: int, act_dim: int, hidden: tuple[int, ...] = (128, 64)) -> None:
        super().__init__()
        self.in_dim, self.act_dim = in_dim, act_dim
        fan_in = in_dim + 2 * act_dim
        self.first_x = Linears(n, in_dim, hidden[0], fan_in)
        self.first_a = Linears(n, 2 * act_dim, hidden[0], fan_in, bias=False)
        self.layers = _hidden([*hidden, 1], n)

    def forward(self, x: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.judge(self.first_x(x), actions)

    def judge(self, x_part: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q from the first layer's input part ``first_x(x)``, computed once for several sets of actions."""
        h = x_part + self.first_a(torch.cat([torch.cos(actions), torch.sin(actions)], dim=-1))
        return _run(self.layers, torch.relu(h)).squeeze(-1)
