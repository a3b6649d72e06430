"""TD3+BC (Fujimoto & Gu, 2021) as GENTLE trains with it: the second backbone (BASELINES.md §5, E9;
GENTLE ``rlkit/torch/algo/gentle.py::_take_step``). ``TrainConfig.backbone = "td3bc"``.

On a batch (s, a, r, s', d) with contexts c (detached, unless the method's E7 ``grad_to_q``):
    y    = reward_scale * r + gamma (1 - d) min_i Q̄_i(s', clip(π̄(s') + clip(N(0, noise²), -clip, clip), -1, 1))
    L_Q  = sum_i mean (Q_i(s, a) - y)^2                                 (target Q nets, no V)
    every ``policy_delay``-th step:
    L_pi = -lambda mean min_i Q_i(s, ã) + mean (ã - a)^2,   lambda = bc_alpha / mean |min_i Q_i(s, ã)| (detached)
           ã ~ pi(. | s, c) reparameterised (tanh-Gaussian, as the shared actor), Q frozen inside L_pi
    then Polyak ``tau`` on Q̄ and π̄ (π̄(s') = tanh of the target policy's mean).
The ``ActorCritic`` networks are shared with BRAC-SAC (its V and dual critic stay unused here); the target
networks and the step counter are this class's state (``state_dict``, saved in the checkpoint).
"""

from __future__ import annotations

import copy

import torch

from tcmrl.nets import polyak_
from tcmrl.rl.brac_sac import rl_inputs


def td3bc_actor_loss(q_pi: torch.Tensor, a_pi: torch.Tensor, a_data: torch.Tensor, bc_alpha: float):
    """(L_pi, lambda) from the twin critics' values at the policy's actions ``q_pi`` (2, N)."""
    q = q_pi.min(0).values
    lam = bc_alpha / q.abs().mean().detach()
    return -lam * q.mean() + ((a_pi - a_data) ** 2).mean(), lam


class TD3BC:
    def __init__(self, ac, cfg):
        self.ac, self.cfg = ac, cfg
        self.qf_target = copy.deepcopy(ac.qf).requires_grad_(False)
        self.policy_target = copy.deepcopy(ac.policy).requires_grad_(False)
        self.updates = 0
        self._actor_step = False

    def optimisers(self) -> dict:
        return {}

    def state_dict(self) -> dict:
        return {"qf_target": self.qf_target.state_dict(), "policy_target": self.policy_target.state_dict(),
                "updates": self.updates}

    def load_state_dict(self, st: dict) -> None:
        if not st:  # a checkpoint of another backbone
            return
        self.qf_target.load_state_dict(st["qf_target"])
        self.policy_target.load_state_dict(st["policy_target"])
        self.updates = int(st["updates"])

    @torch.no_grad()
    def target_act(self, sc: torch.Tensor) -> torch.Tensor:
        """π̄(s, c): the target policy's deterministic action."""
        return torch.tanh(self.policy_target(sc).chunk(2, -1)[0])

    def losses(self, rl: dict, c_task: torch.Tensor, generator: torch.Generator,
               grad_to_q: bool = False, dual_extra=()) -> tuple[torch.Tensor, dict]:
        cfg, ac = self.cfg, self.ac
        sc, sc2, sc_q, a, r, term = rl_inputs(rl, c_task, grad_to_q)
        with torch.no_grad():
            a2 = self.target_act(sc2)
            noise = (torch.randn(a2.shape, generator=generator, device=a2.device) * cfg.td3_noise).clamp(
                -cfg.td3_noise_clip, cfg.td3_noise_clip)
            x2 = torch.cat([sc2, (a2 + noise).clamp(-1.0, 1.0)], -1)
            q2 = self.qf_target(x2.unsqueeze(0).expand(2, *x2.shape)).squeeze(-1).min(0).values
            y = cfg.reward_scale * r + cfg.gamma * (1.0 - term) * q2
        q_data = ac.q(sc if sc_q is None else sc_q, a)
        loss = loss_q = ((q_data - y) ** 2).mean(-1).sum()
        self.updates += 1
        self._actor_step = self.updates % cfg.policy_delay == 0
        logs = {"loss_q": loss_q.detach() / 2, "q_mean": q_data.mean().detach()}
        if self._actor_step:
            a_pi = ac.pi(sc, generator=generator)[0]
            ac.qf.requires_grad_(False)
            loss_pi, lam = td3bc_actor_loss(ac.q(sc, a_pi), a_pi, a, cfg.bc_alpha)
            ac.qf.requires_grad_(True)
            loss = loss + loss_pi
            logs.update(loss_pi=loss_pi.detach(), bc_lambda=lam)
        return loss, logs

    def after_step(self, logs: dict) -> None:
        if self._actor_step:
            polyak_(self.qf_target, self.ac.qf, self.cfg.tau)
            polyak_(self.policy_target, self.ac.policy, self.cfg.tau)
