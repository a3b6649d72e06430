"""Context-conditioned offline SAC with BRAC behaviour regularisation (FOCAL/CSRO backbone, SPEC §3).

Networks (all take the context c, detached: the encoder learns only from its own losses):
    policy  pi(a | s, c)   tanh-Gaussian
    Q1, Q2  Q(s, a, c)     one 2-member ensemble (a single batched matmul)
    V, V̄    V(s, c)        with a Polyak target (tau)
    D       D(s, a, c)     dual critic: Fenchel-dual estimate of KL(pi || beta) (BRAC)

Losses on a batch of transitions (s, a, r, s', terminated) with contexts c:
    Q target  y = reward_scale * r + gamma * (1 - terminated) * V̄(s', c)     (truncation is not terminal)
    L_Q       = (Q1(s, a) - y)^2 + (Q2(s, a) - y)^2
    V target  = min_k Qk(s, ã) - log pi(ã | s),   ã ~ pi(. | s, c)
    L_pi      = log pi(ã) - min_k Qk(s, ã) + alpha * D(s, ã)  + policy_reg * (mu^2 + log_std^2)
    L_D       = -( E_pi[D(s, ã)] - E_beta[exp(D(s, a) - 1)] ) + dual_gp * gradient penalty
    alpha    <- clip(alpha - alpha_lr * d/dalpha[alpha * (target_divergence - D̂)], 0, alpha_max)
The Q/V/pi losses use disjoint parameters (Q and D are frozen inside L_pi), so one backward of their
sum gives every network exactly its own gradient.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from tcmrl.nets import ensemble_mlp, mlp, polyak_, tanh_gaussian


class ActorCritic(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, latent: int, hidden: int, n_hidden: int,
                 alpha_init: float = 50.0):
        super().__init__()
        self.act_dim = act_dim
        self.policy = mlp(obs_dim + latent, 2 * act_dim, hidden, n_hidden, out_scale=1e-3)
        self.qf = ensemble_mlp(2, obs_dim + act_dim + latent, 1, hidden, n_hidden)
        self.vf = mlp(obs_dim + latent, 1, hidden, n_hidden)
        self.vf_target = copy.deepcopy(self.vf).requires_grad_(False)
        self.dual = mlp(obs_dim + act_dim + latent, 1, hidden, n_hidden)
        self.alpha = nn.Parameter(torch.tensor(float(alpha_init)))

    def rl_parameters(self):
        """Parameters trained by the main optimiser (policy, Q, V)."""
        return [*self.policy.parameters(), *self.qf.parameters(), *self.vf.parameters()]

    def pi(self, sc: torch.Tensor, deterministic: bool = False, generator=None):
        mean, log_std = self.policy(sc).chunk(2, dim=-1)
        a, logp = tanh_gaussian(mean, log_std, deterministic, generator)
        return a, logp, mean, log_std

    def q(self, sc: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = torch.cat([sc, a], -1)
        return self.qf(x.unsqueeze(0).expand(2, *x.shape)).squeeze(-1)  # (2, N)

    @torch.no_grad()
    def act(self, sc: torch.Tensor, deterministic: bool = False, generator=None) -> torch.Tensor:
        return self.pi(sc, deterministic, generator)[0]

    def losses(self, sc, a, r, sc2, terminated, cfg, brac: bool, generator=None,
               pi_out=None) -> tuple[torch.Tensor, dict]:
        """Sum of L_Q, L_V and L_pi (each network receives only its own gradient); ``sc = [s, c]``.

        ``pi_out``: a policy sample ``self.pi(sc)`` already drawn this step (shared with the dual critic).
        """
        with torch.no_grad():
            y = cfg.reward_scale * r + cfg.gamma * (1.0 - terminated) * self.vf_target(sc2).squeeze(-1)
        q_data = self.q(sc, a)
        loss_q = ((q_data - y) ** 2).mean(-1).sum()

        a_pi, logp, mean, log_std = pi_out if pi_out is not None else self.pi(sc, generator=generator)
        self.qf.requires_grad_(False)
        self.dual.requires_grad_(False)
        q_pi = self.q(sc, a_pi).min(0).values
        div = self.dual(torch.cat([sc, a_pi], -1)).squeeze(-1) if brac else None
        self.qf.requires_grad_(True)
        self.dual.requires_grad_(True)

        v_target = (q_pi - logp).detach()
        loss_v = ((self.vf(sc).squeeze(-1) - v_target) ** 2).mean()
        loss_pi = (logp - q_pi).mean()
        if brac:
            loss_pi = loss_pi + self.alpha.detach().clamp(min=0) * div.mean()
        loss_pi = loss_pi + cfg.policy_reg * ((mean ** 2).mean() + (log_std ** 2).mean())
        logs = {"loss_q": loss_q.item() / 2, "loss_v": loss_v.item(), "loss_pi": loss_pi.item(),
                "q_mean": q_data.mean().item(), "log_pi": logp.mean().item()}
        return loss_q + loss_v + loss_pi, logs

    def dual_estimate(self, sc, a_beta, a_pi) -> torch.Tensor:
        """Fenchel dual of KL(pi || beta): E_pi[T] - E_beta[exp(T - 1)] (BRAC's 'kl' divergence)."""
        t_pi = self.dual(torch.cat([sc, a_pi], -1))
        t_beta = self.dual(torch.cat([sc, a_beta], -1))
        return t_pi.mean() - torch.exp(t_beta - 1.0).mean()

    def dual_loss(self, sc, a_beta, a_pi, gp_weight: float, generator=None) -> tuple[torch.Tensor, torch.Tensor]:
        est = self.dual_estimate(sc, a_beta, a_pi)
        loss = -est
        if gp_weight > 0:  # BRAC's gradient penalty on actions interpolated between beta and pi
            eps = torch.rand(a_beta.shape[:-1] + (1,), generator=generator)
            a_mix = (eps * a_beta + (1 - eps) * a_pi).requires_grad_(True)
            out = self.dual(torch.cat([sc, a_mix], -1)).sum()
            (grad,) = torch.autograd.grad(out, a_mix, create_graph=True)
            loss = loss + gp_weight * (torch.relu(grad.norm(dim=-1) - 1.0) ** 2).mean()
        return loss, est.detach()

    def update_targets(self, tau: float) -> None:
        polyak_(self.vf_target, self.vf, tau)
