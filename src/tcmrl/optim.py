"""Adam on torch's own fused kernel, without the ``torch.optim.Optimizer`` machinery.

Why: the first ``torch.optim.Optimizer`` a process builds imports ``torch._dynamo`` and sympy
(``add_param_group`` is wrapped in ``torch._disable_dynamo``): ~70 MB of resident memory and about a
second per process, which training here never needs (measured: docs/results.md). The update itself is
``torch.optim.adam.adam(..., fused=True)``, the function ``torch.optim.Adam(fused=True)`` calls, so the
numbers are the same; ``state_dict`` has ``torch.optim.Adam``'s layout, so checkpoints load either way.
"""

from __future__ import annotations

import torch
from torch.optim.adam import adam


class Adam:
    def __init__(self, params, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.params = list(params)
        self.lr, self.betas, self.eps = lr, betas, eps
        self.state: dict[int, dict[str, torch.Tensor]] = {}  # created on a parameter's first gradient

    @property
    def param_groups(self) -> list[dict]:
        return [{"params": self.params, "lr": self.lr, "betas": self.betas, "eps": self.eps, "weight_decay": 0.0,
                 "amsgrad": False, "maximize": False, "foreach": None, "capturable": False, "differentiable": False,
                 "fused": True}]

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        idx = [i for i, p in enumerate(self.params) if p.grad is not None]
        if not idx:
            return
        for i in idx:
            if i not in self.state:
                p = self.params[i]
                self.state[i] = {"step": torch.zeros((), dtype=torch.float32, device=p.device),
                                 "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                                 "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}
        st = [self.state[i] for i in idx]
        adam([self.params[i] for i in idx], [self.params[i].grad for i in idx], [s["exp_avg"] for s in st],
             [s["exp_avg_sq"] for s in st], [], [s["step"] for s in st], fused=True, amsgrad=False,
             beta1=self.betas[0], beta2=self.betas[1], lr=self.lr, weight_decay=0.0, eps=self.eps, maximize=False)

    def state_dict(self) -> dict:
        group = {k: v for k, v in self.param_groups[0].items() if k != "params"}
        return {"state": {i: dict(s) for i, s in self.state.items()},
                "param_groups": [{**group, "params": list(range(len(self.params)))}]}

    def load_state_dict(self, sd: dict) -> None:
        n = sum(len(g["params"]) for g in sd["param_groups"])
        if n != len(self.params):
            raise ValueError(f"optimiser state for {n} parameters, this optimiser has {len(self.params)}")
        self.state = {}
        for i, s in sd["state"].items():
            p = self.params[int(i)]
            self.state[int(i)] = {"step": torch.as_tensor(s["step"], dtype=torch.float32).reshape(()).clone(),
                                  "exp_avg": s["exp_avg"].to(p).clone(), "exp_avg_sq": s["exp_avg_sq"].to(p).clone()}
