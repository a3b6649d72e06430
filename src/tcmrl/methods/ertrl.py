"""ER-TRL (Nakhaeinezhadfard et al., 2025): FOCAL's distance loss plus an entropy term that keeps the
context informative about the behaviour policy's spread (BASELINES.md §7; ER-TRL ``er_trl.py``).

A conditional GAN learns the behaviour policy per context: G(s, c, eps) -> a (MLP[200]x3, tanh output,
eps ~ N(0, I_20)), D(a, s, c) -> P(real) (MLP[256, 256], sigmoid). Each step, on the RL batch (256
transitions per task), with the task context c_k detached:
    ``gan_steps`` times:  L_D = BCE(D(a_data), 1) + BCE(D(G), 0), a D step;  L_G = BCE(D(G), 1), a G step
G and D have their own Adam at ``gan_lr`` (private parameters, BASELINES.md E6: saved in the checkpoint).
Then, with G frozen and c_k live, A_k = G(s_k, c_k, eps) and its fitted Gaussian's entropy
    Sigma_k = cov(A_k) (unbiased),  H_k = 1/2 log det(2 pi e (Sigma_k + 1e-5 I))
    L = -w_ent mean_k H_k + w_dm L_FOCAL^code(c_task)
The encoder is trained by nothing else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from tcmrl.methods.base import ContextBatch, ContextMethod, register
from tcmrl.methods.focal import DistanceMetricConfig, dm_loss
from tcmrl.nets import mlp
from tcmrl.optim import Adam


@dataclass
class ERTRLConfig(DistanceMetricConfig):
    w_ent: float = 2.5
    gan_lr: float = 2e-4
    gan_steps: int = 5
    noise_dim: int = 20
    gen_hidden: int = 200
    gen_layers: int = 3
    disc_hidden: int = 256
    disc_layers: int = 2


def gaussian_entropy(a: torch.Tensor, jitter: float = 1e-5) -> torch.Tensor:
    """Entropy of the Gaussian fitted to samples ``a`` (..., b, d): 1/2 log det(2 pi e (Sigma + jitter I))."""
    b, d = a.shape[-2:]
    centred = a - a.mean(-2, keepdim=True)
    cov = centred.transpose(-1, -2) @ centred / (b - 1) + jitter * torch.eye(d, device=a.device)
    chol = torch.linalg.cholesky_ex(cov).L  # _ex: no error check, which would wait on a GPU each step
    return 0.5 * d * math.log(2 * math.pi * math.e) + torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)


@register
class ERTRL(ContextMethod):
    name, paper_name = "ertrl", "ER-TRL"
    Config = ERTRLConfig
    defaults = dict(enc_hidden=200, enc_layers=3, enc_out="tanh", latent=20, w_dm=10.0, dm_form="code")
    family_defaults = {"hopper-rand-params": dict(w_ent=5.0), "walker-rand-params": dict(w_ent=5.0, latent=40),
                       "ant-goal": dict(w_ent=5.0)}

    def __init__(self, cfg, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        c = self.cfg
        self.G = mlp(obs_dim + self.latent + c.noise_dim, act_dim, c.gen_hidden, c.gen_layers)
        self.D = mlp(act_dim + obs_dim + self.latent, 1, c.disc_hidden, c.disc_layers)
        self.opt_g = Adam(self.G.parameters(), c.gan_lr)
        self.opt_d = Adam(self.D.parameters(), c.gan_lr)

    def private_parameters(self):
        return [*self.G.parameters(), *self.D.parameters()]

    def extra_state(self) -> dict:
        return {"opt_g": self.opt_g.state_dict(), "opt_d": self.opt_d.state_dict()}

    def load_extra_state(self, state: dict) -> None:
        if state:
            self.opt_g.load_state_dict(state["opt_g"])
            self.opt_d.load_state_dict(state["opt_d"])

    def generate(self, s: torch.Tensor, c: torch.Tensor, generator) -> torch.Tensor:
        eps = torch.randn(*s.shape[:-1], self.cfg.noise_dim, generator=generator, device=s.device)
        return torch.tanh(self.G(torch.cat([s, c, eps], -1)))

    def disc_logit(self, a, s, c) -> torch.Tensor:
        return self.D(torch.cat([a, s, c], -1)).squeeze(-1)

    def gan_step(self, s, a, c, generator) -> tuple[float, float]:
        """One D step and one G step on real actions ``a`` (the encoder gets no gradient: c is detached)."""
        fake = self.generate(s, c, generator)
        real_logit, fake_logit = self.disc_logit(a, s, c), self.disc_logit(fake.detach(), s, c)
        l_d = (F.binary_cross_entropy_with_logits(real_logit, torch.ones_like(real_logit))
               + F.binary_cross_entropy_with_logits(fake_logit, torch.zeros_like(fake_logit)))
        self.opt_d.zero_grad(set_to_none=True)
        l_d.backward()
        self.opt_d.step()
        self.D.requires_grad_(False)  # L_G trains G only
        g_logit = self.disc_logit(fake, s, c)
        l_g = F.binary_cross_entropy_with_logits(g_logit, torch.ones_like(g_logit))
        self.opt_g.zero_grad(set_to_none=True)
        l_g.backward()
        self.opt_g.step()
        self.D.requires_grad_(True)
        return l_d.detach(), l_g.detach()

    def loss(self, batch: ContextBatch):
        cfg = self.cfg
        s, a = batch.rl["obs"], batch.rl["act"]  # (B, n, .)
        c_live = batch.c_task[:, None, :].expand(*s.shape[:2], batch.c_task.shape[-1])
        logs = {}
        if batch.train:
            c = c_live.detach()
            for _ in range(cfg.gan_steps):
                l_d, l_g = self.gan_step(s, a, c, batch.generator)
            logs.update(L_D=l_d, L_G=l_g)
        self.G.requires_grad_(False)  # the entropy term trains the encoder, never G
        h = gaussian_entropy(self.generate(s, c_live, batch.generator))  # (B,)
        self.G.requires_grad_(True)
        l_ent = -h.mean()
        l_dm = dm_loss(batch.c_task, torch.arange(batch.c_task.shape[0], device=batch.c_task.device), cfg)
        logs.update(L_ent=l_ent.detach(), L_Dm=l_dm.detach())
        return cfg.w_ent * l_ent + cfg.w_dm * l_dm, logs
