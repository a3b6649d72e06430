"""UNICORN-SS (Li et al., 2024): reconstruct the task's transitions from the context, plus FOCAL's
distance loss with same-task pairs (BASELINES.md §4; UNICORN ``train_offline_FOCAL.py``).

Encoder (BASELINES.md E1): MLP[h, h] on (s, a, r, s'), c^t = tanh(mu + sigma * eps) with one learned
log-variance per latent dim (``enc_noise="learned_var"``, sigma^2 = clamp(exp l, 0.1, 10); eps = 0 when
acting). Each sequence context c_seq reconstructs the very transitions it came from with two Gaussian
decoders on (c_seq, s, a): one for Delta s = s' - s, one for r, each MLP[h, h] -> (mean, log-variance),
the log-variance softly bounded by learned limits (mbrl-lib's GaussianMLP):
    logv <- max - softplus(max - logv);  logv <- min + softplus(logv - min)
    NLL   = mean_{batch,dim} 1/2 [(m - y)^2 exp(-logv) + logv] + 0.01 (sum max - sum min)
    L_UNI = beta * L_FOCAL^code(c_seq, same-task pairs included) + NLL(Delta s) + NLL(r)
The original backbone was plain SAC; here the shared BRAC-SAC (BASELINES.md rule 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from tcmrl.methods.base import ContextBatch, ContextMethod, register
from tcmrl.methods.focal import DistanceMetricConfig, dm_loss
from tcmrl.nets import mlp


@dataclass
class UNICORNConfig(DistanceMetricConfig):
    dec_hidden: int = 64
    dec_layers: int = 2
    logvar_min_init: float = -10.0  # mbrl-lib's initial soft bounds of the decoders' log-variance
    logvar_max_init: float = 0.5
    bound_penalty: float = 0.01


def soft_bound(logv: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    logv = hi - F.softplus(hi - logv)
    return lo + F.softplus(logv - lo)


def gaussian_nll(mean: torch.Tensor, logv: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """mean over valid rows and dims of 1/2 [(mean - y)^2 exp(-logv) + logv]."""
    m = mask.to(mean.dtype)[..., None]
    per = 0.5 * ((mean - target) ** 2 * torch.exp(-logv) + logv)
    return (per * m).sum() / (m.sum().clamp(min=1) * mean.shape[-1])


class GaussianDecoder(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, hidden: int, layers: int, lo: float, hi: float):
        super().__init__()
        self.net = mlp(in_dim, 2 * out_dim, hidden, layers)
        self.min_logvar = nn.Parameter(torch.full((out_dim,), lo))
        self.max_logvar = nn.Parameter(torch.full((out_dim,), hi))

    def forward(self, x: torch.Tensor):
        mean, logv = self.net(x).chunk(2, dim=-1)
        return mean, soft_bound(logv, self.min_logvar, self.max_logvar)

    def nll(self, x, target, mask, penalty: float) -> torch.Tensor:
        mean, logv = self(x)
        return gaussian_nll(mean, logv, target, mask) + penalty * (self.max_logvar.sum() - self.min_logvar.sum())


# d / h per family (UNICORN offline_rl_config; BASELINES.md §10) and beta
_SIZES = {"hopper-rand-params": (40, 128), "walker-rand-params": (32, 128), "humanoid-dir": (32, 128)}
_BETA = {"point-robot-wind": 1.5, "hopper-rand-params": 1.5, "walker-rand-params": 0.7}
_FAMILIES = ("point-robot", "sparse-point-robot", "point-robot-wind", "cheetah-vel",
             "hopper-rand-params", "walker-rand-params", "ant-goal", "humanoid-dir")


@register
class UNICORN(ContextMethod):
    name, paper_name = "unicorn", "UNICORN"
    Config = UNICORNConfig
    defaults = dict(enc_noise="learned_var", enc_out="tanh", enc_layers=2, dm_form="code")
    family_defaults = {f: dict(latent=_SIZES.get(f, (5, 64))[0], enc_hidden=_SIZES.get(f, (5, 64))[1],
                               dec_hidden=_SIZES.get(f, (5, 64))[1], w_dm=_BETA.get(f, 0.15)) for f in _FAMILIES}

    def __init__(self, cfg, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        c = self.cfg
        args = (obs_dim + act_dim + self.latent, c.dec_hidden, c.dec_layers, c.logvar_min_init, c.logvar_max_init)
        self.dec_s = GaussianDecoder(args[0], obs_dim, *args[1:])
        self.dec_r = GaussianDecoder(args[0], 1, *args[1:])

    def loss(self, batch: ContextBatch):
        cfg, ctx = self.cfg, batch.ctx
        B, J, T, z = batch.c_t.shape
        c = batch.c_seq[:, :, None, :].expand(B, J, T, z)  # each sequence reconstructs its own transitions
        x = torch.cat([ctx["obs"], ctx["act"], c], -1)
        l_s = self.dec_s.nll(x, ctx["next_obs"] - ctx["obs"], batch.mask, cfg.bound_penalty)
        l_r = self.dec_r.nll(x, ctx["ctx_rew"], batch.mask, cfg.bound_penalty)
        l_dm = dm_loss(batch.c_seq.reshape(B * J, z), batch.labels, cfg)
        return cfg.w_dm * l_dm + l_s + l_r, {"L_Dm": l_dm.detach(), "NLL_s": l_s.detach(), "NLL_r": l_r.detach()}
