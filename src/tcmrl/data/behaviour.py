"""SAC behaviour agents for offline-data generation (SPEC §2, paper Appendix H.1).

``BehaviourSAC`` trains E independent SAC agents in lockstep as one batched ensemble (stacked
weights, ``torch.baddbmm``): E = number of tasks for the per-task recipe of the paper, or E = 1
for a single task-conditioned agent whose input is [observation, task features].
Standard SAC (Haarnoja et al., 2018) with twin critics, Polyak targets and a learned temperature.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from tcmrl.nets import ensemble_mlp, polyak_, tanh_gaussian


class BehaviourSAC(nn.Module):
    def __init__(self, n_members: int, in_dim: int, act_dim: int, hidden: int = 256, n_hidden: int = 2,
                 lr: float = 3e-4, gamma: float = 0.99, tau: float = 0.005,
                 generator: torch.Generator | None = None):
        super().__init__()
        self.E, self.act_dim, self.gamma, self.tau = n_members, act_dim, gamma, tau
        self.actor = ensemble_mlp(n_members, in_dim, 2 * act_dim, hidden, n_hidden)
        # Twin critics as 2E ensemble members: rows [0, E) are Q1, rows [E, 2E) are Q2.
        self.critic = ensemble_mlp(2 * n_members, in_dim + act_dim, 1, hidden, n_hidden)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.zeros(n_members, 1))
        self.target_entropy = -float(act_dim)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=lr)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=lr)
        self.generator = generator

    def policy(self, x: torch.Tensor, deterministic: bool = False):
        mean, log_std = self.actor(x).chunk(2, dim=-1)
        return tanh_gaussian(mean, log_std, deterministic, self.generator)

    def _q(self, net: nn.Module, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        xa = torch.cat([x, a], -1).repeat(2, 1, 1)  # (2E, N, in + act)
        return net(xa).squeeze(-1).view(2, self.E, -1)  # (twin, E, N)

    @torch.no_grad()
    def act(self, x: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        return self.policy(x, deterministic)[0]

    def update(self, x, a, r, x2, terminated) -> dict[str, float]:
        """One SAC step on a batch of shape (E, B, .) (rewards/terminated (E, B))."""
        alpha = self.log_alpha.exp().detach()  # (E, 1)
        with torch.no_grad():
            a2, logp2 = self.policy(x2)
            q_next = self._q(self.critic_target, x2, a2).min(0).values - alpha * logp2
            y = r + self.gamma * (1.0 - terminated) * q_next  # time-limit ends are not terminal
        q = self._q(self.critic, x, a)
        # Members are independent: summing their mean losses gives each its own gradient.
        loss_q = ((q - y) ** 2).mean(-1).sum()
        self.opt_critic.zero_grad(set_to_none=True)
        loss_q.backward()
        self.opt_critic.step()

        a_pi, logp = self.policy(x)
        self.critic.requires_grad_(False)
        q_pi = self._q(self.critic, x, a_pi).min(0).values
        self.critic.requires_grad_(True)
        loss_pi = (alpha * logp - q_pi).mean(-1).sum()
        self.opt_actor.zero_grad(set_to_none=True)
        loss_pi.backward()
        self.opt_actor.step()

        loss_alpha = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean(-1).sum()
        self.opt_alpha.zero_grad(set_to_none=True)
        loss_alpha.backward()
        self.opt_alpha.step()
        polyak_(self.critic_target, self.critic, self.tau)
        return {"loss_q": loss_q.item() / self.E, "loss_pi": loss_pi.item() / self.E,
                "alpha": alpha.mean().item()}

    def optim_state(self) -> dict:
        return {"actor": self.opt_actor.state_dict(), "critic": self.opt_critic.state_dict(),
                "alpha": self.opt_alpha.state_dict()}

    def load_optim_state(self, state: dict) -> None:
        self.opt_actor.load_state_dict(state["actor"])
        self.opt_critic.load_state_dict(state["critic"])
        self.opt_alpha.load_state_dict(state["alpha"])


class TaskReplay:
    """One replay buffer per task, stored as (n_tasks, capacity, dim) tensors."""

    def __init__(self, n_tasks: int, capacity: int, obs_dim: int, act_dim: int):
        self.n, self.capacity, self.size, self.ptr = n_tasks, capacity, 0, 0
        self.data = {
            "obs": torch.zeros(n_tasks, capacity, obs_dim), "act": torch.zeros(n_tasks, capacity, act_dim),
            "rew": torch.zeros(n_tasks, capacity), "next_obs": torch.zeros(n_tasks, capacity, obs_dim),
            "term": torch.zeros(n_tasks, capacity),
        }

    def add(self, obs, act, rew, next_obs, term) -> None:
        for k, v in zip(("obs", "act", "rew", "next_obs", "term"), (obs, act, rew, next_obs, term)):
            self.data[k][:, self.ptr] = torch.as_tensor(np.asarray(v), dtype=torch.float32)
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, per_task: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        """``per_task`` random transitions of every task: tensors (n_tasks, per_task, .)."""
        idx = torch.randint(0, self.size, (self.n, per_task), generator=generator)
        rows = torch.arange(self.n)[:, None]
        return {k: v[rows, idx] for k, v in self.data.items()}

    def state(self) -> dict:
        return {"size": self.size, "ptr": self.ptr, **{k: v[:, : self.size].clone() for k, v in self.data.items()}}

    def load_state(self, st: dict) -> None:
        self.size, self.ptr = int(st["size"]), int(st["ptr"])
        for k in self.data:
            self.data[k][:, : self.size] = st[k]
