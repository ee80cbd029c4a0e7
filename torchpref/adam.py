"""Adam without ``torch.optim``: the same arithmetic, none of its import cost.

``torch.optim``'s optimisers import ``torch._dynamo`` when the first one is made (about 1.6 CPU
seconds in a fresh process), which every first fit of a short-lived process would pay.
"""

from __future__ import annotations

import torch
from torch import Tensor


class Adam:
    """Adam (Kingma & Ba) with the arithmetic of ``torch.optim.Adam``'s single-tensor path.

    Args:
        groups: ``[{"params": [...], "lr": float (optional), "weight_decay": float (optional)}]``,
            or a list of parameters.
        lr: the default learning rate.
        betas: the moments' decay rates.
        eps: added to the denominator.
    """

    def __init__(self, groups: list, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        if groups and not isinstance(groups[0], dict):
            groups = [{"params": list(groups)}]
        self.groups = [
            (list(g["params"]), float(g.get("lr", lr)), float(g.get("weight_decay", 0.0))) for g in groups
        ]
        self.betas, self.eps = betas, eps
        self.state: dict[int, tuple[Tensor, Tensor]] = {}
        self.steps = 0

    def zero_grad(self) -> None:
        """Drop the parameters' gradients."""
        for params, _, _ in self.groups:
            for p in params:
                p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step of every parameter that has a gradient."""
        beta1, beta2 = self.betas
        self.steps += 1
        step = float(self.steps)
        bias1, bias2_sqrt = 1 - beta1**step, (1 - beta2**step) ** 0.5
        for params, lr, decay in self.groups:
            for p in params:
                grad = p.grad
                if grad is None:
                    continue
                if decay != 0:
                    grad = grad.add(p, alpha=decay)
                if id(p) not in self.state:
                    self.state[id(p)] = (torch.zeros_like(p), torch.zeros_like(p))
                m, v = self.state[id(p)]
                m.lerp_(grad, 1 - beta1)
                v.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
                denom = (v.sqrt() / bias2_sqrt).add_(self.eps)
                p.addcdiv_(m, denom, value=-(lr / bias1))

    def set_lr(self, lr: float) -> None:
        """Give every group the learning rate ``lr`` (a schedule's next value)."""
        self.groups = [(params, float(lr), decay) for params, _, decay in self.groups]


__all__ = ["Adam"]
