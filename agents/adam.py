"""Adam as one fused kernel call per step, the same arithmetic and state layout as ``torch.optim.Adam(fused=True)``.

Why not ``torch.optim.Adam`` itself: its methods are wrapped by ``torch._disable_dynamo``, whose first call imports
``torch._dynamo`` (1.2 s here, about 5% of a 90-episode ``fleet train`` run) although nothing is compiled. This
class calls the same kernel (``torch._fused_adam_``) on the same tensors, so its steps are bit for bit those of
``torch.optim.Adam(fused=True)`` (tested), and its :meth:`state_dict` is what that optimizer saves and loads:
checkpoints written by either resume with either.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch


class FusedAdam:
    """Adam (no weight decay, no AMSGrad) over ``params``: one ``torch._fused_adam_`` call per :meth:`step`."""

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.params = list(params)
        if not self.params:
            raise ValueError("FusedAdam got no parameters")
        self.lr, self.betas, self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        self.exp_avg = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in self.params]

    def zero_grad(self) -> None:
        """Drop the gradients (``set_to_none``, as ``torch.optim`` does by default)."""
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step of every parameter that has a gradient."""
        live = [i for i, p in enumerate(self.params) if p.grad is not None]
        if not live:
            return
        steps = [self.steps[i] for i in live]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_([self.params[i] for i in live], [self.params[i].grad for i in live],
                           [self.exp_avg[i] for i in live], [self.exp_avg_sq[i] for i in live], [], steps,
                           amsgrad=False, lr=self.lr, beta1=self.betas[0], beta2=self.betas[1], weight_decay=0.0,
                           eps=self.eps, maximize=False)

    def state_dict(self) -> dict:
        """The state in ``torch.optim.Adam``'s layout (parameters by index)."""
        state = {i: {"step": s.clone(), "exp_avg": m.clone(), "exp_avg_sq": v.clone()}
                 for i, (s, m, v) in enumerate(zip(self.steps, self.exp_avg, self.exp_avg_sq, strict=True))
                 if float(s) > 0}
        group = {"lr": self.lr, "betas": self.betas, "eps": self.eps, "weight_decay": 0.0, "amsgrad": False,
                 "maximize": False, "foreach": None, "capturable": False, "differentiable": False, "fused": True,
                 "decoupled_weight_decay": False, "params": list(range(len(self.params)))}
        return {"state": state, "param_groups": [group]}

    def load_state_dict(self, state: dict) -> None:
        """Take a :meth:`state_dict` (or ``torch.optim.Adam``'s); a layout that does not fit is a ``ValueError``."""
        groups = state["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError(f"optimizer state for {[len(g['params']) for g in groups]} parameters, "
                             f"not one group of {len(self.params)}")
        g = groups[0]
        if g.get("amsgrad") or g.get("weight_decay") or g.get("maximize"):
            raise ValueError("optimizer state with amsgrad, weight decay or maximize, which FusedAdam does not do")
        self.lr, self.betas, self.eps = float(g["lr"]), (float(g["betas"][0]), float(g["betas"][1])), float(g["eps"])
        with torch.no_grad():
            for i, p in enumerate(self.params):
                s = state["state"].get(i)
                if s is None:
                    self.steps[i].zero_()
                    self.exp_avg[i].zero_()
                    self.exp_avg_sq[i].zero_()
                    continue
                if s["exp_avg"].shape != p.shape or s["exp_avg_sq"].shape != p.shape:
                    raise ValueError(f"optimizer state of parameter {i}: shape {tuple(s['exp_avg'].shape)}, "
                                     f"the parameter's {tuple(p.shape)}")
                self.steps[i].copy_(torch.as_tensor(s["step"], dtype=torch.float32))
                self.exp_avg[i].copy_(s["exp_avg"])
                self.exp_avg_sq[i].copy_(s["exp_avg_sq"])
