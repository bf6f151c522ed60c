"""Adam as the trainer uses it: torch.optim.Adam's single-tensor update, the same numbers step for
step (tests/test_train.py checks them bit for bit), without torch.optim, whose first call imports
torch._dynamo (2-3 s in every scan process: each object of a batch, each CLI scan).

The layout is torch's, which the trainer and the densification rely on: ``param_groups`` (dicts
with ``params``, ``lr``, ``betas``, ``eps`` and the caller's keys, e.g. ``name``) and ``state``
(parameter -> ``step``, ``exp_avg``, ``exp_avg_sq``), so checkpoints are unchanged."""
from __future__ import annotations

import torch


class Adam:
    def __init__(self, groups, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.param_groups = [{"lr": lr, "betas": betas, "eps": eps, **g, "params": list(g["params"])}
                             for g in groups]
        self.state: dict[torch.Tensor, dict] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Gradients dropped (torch's default; the only way the trainer calls it)."""
        for group in self.param_groups:
            for p in group["params"]:
                p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            lr, eps = group["lr"], group["eps"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state.get(p)
                if not state:
                    state = self.state[p] = {
                        "step": torch.tensor(0.0),   # on the CPU, in the default dtype, as torch keeps it
                        "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                        "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}
                exp_avg, exp_avg_sq = state["exp_avg"], state["exp_avg_sq"]
                state["step"] += 1
                exp_avg.lerp_(p.grad, 1 - beta1)
                exp_avg_sq.mul_(beta2).addcmul_(p.grad, p.grad, value=1 - beta2)
                step = state["step"].item()
                step_size = lr / (1 - beta1 ** step)
                denom = (exp_avg_sq.sqrt() / (1 - beta2 ** step) ** 0.5).add_(eps)
                p.addcdiv_(exp_avg, denom, value=-step_size)
