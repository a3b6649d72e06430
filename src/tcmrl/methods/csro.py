"""CSRO (Gao et al., 2023): FOCAL's distance loss plus a CLUB upper bound on the mutual information
between the context and the behaviour policy's (s, a) (BASELINES.md §2; CSRO ``sac.py::_take_step``).

A variational net q_psi(z | x), x = (s, a) of a context transition, gives a diagonal Gaussian:
    (mu, u) = tanh(MLP_psi(x)),  sigma^2 = softplus(u)  in (0.31, 1.31)
Per transition t of one task's context (i, j run over that task's transitions, i = j included):
    L_psi  = w_psi  * mean_{t,d} [(z_t - mu_t)^2 / (2 sigma_t^2) + 1/2 log sigma_t^2]      (z detached)
    P      = -mean_{t,d} (z_t - mu_t)^2 / sigma_t^2
    N      = -mean_{i,j,d} (z_j - mu_i)^2 / sigma_i^2                                       (psi detached)
    L_club = w_club * (P - N)
    L      = L_psi + L_club + w_dm * L_FOCAL^code(c_task)
N is computed in O(T) by the task's moments of z: mean_j (z_j - mu_i)^2 = m2 - 2 mu_i m1 + mu_i^2 (the
reference's O(T^2) expand is 1024^2 x d per task on point robots). L_FOCAL^code on task contexts has
different-task pairs only (the reference's mb_replace=False). Test protocol: Algorithm 2, as CSRO's
"np_online" is close to it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from tcmrl.methods.base import ContextBatch, ContextMethod, register
from tcmrl.methods.focal import DistanceMetricConfig, dm_loss
from tcmrl.nets import mlp


@dataclass
class CSROConfig(DistanceMetricConfig):
    w_club: float = 25.0
    w_psi: float = 10.0
    club_hidden: int = 200
    club_layers: int = 3


def club_terms(z: torch.Tensor, mu: torch.Tensor, var: torch.Tensor, mask: torch.Tensor):
    """(P, N) of CLUB for tasks (B, T, d) with valid transitions ``mask`` (B, T); N by moments in O(T)."""
    m = mask.to(z.dtype)[..., None]  # (B, T, 1)
    count = m.sum(1, keepdim=True).clamp(min=1)  # (B, 1, 1)
    n_valid = m.sum().clamp(min=1) * z.shape[-1]
    p = -((z - mu) ** 2 / var * m).sum() / n_valid
    m1 = (z * m).sum(1, keepdim=True) / count  # the task's moments over its transitions j
    m2 = (z ** 2 * m).sum(1, keepdim=True) / count
    cross = (m2 - 2 * mu * m1 + mu ** 2) / var  # mean_j (z_j - mu_i)^2 / sigma_i^2, per i and d
    n = -(cross * m).sum() / n_valid
    return p, n


def psi_loss(z: torch.Tensor, mu: torch.Tensor, var: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """mean_{t,d} [(z - mu)^2 / (2 sigma^2) + 1/2 log sigma^2] over valid transitions (unweighted)."""
    m = mask.to(z.dtype)[..., None]
    return (((z - mu) ** 2 / (2 * var) + 0.5 * var.log()) * m).sum() / (m.sum().clamp(min=1) * z.shape[-1])


@register
class CSRO(ContextMethod):
    name, paper_name = "csro", "CSRO"
    Config = CSROConfig
    # encoder 3x200 tanh, latent 20 (walker 40: the backbone's family default), FOCAL weight 10
    defaults = dict(enc_hidden=200, enc_layers=3, enc_out="tanh", latent=20, w_dm=10.0, dm_form="code")
    family_defaults = {f: dict(w_club=w) for f, w in (
        ("point-robot", 25.0), ("sparse-point-robot", 25.0), ("point-robot-wind", 25.0), ("cheetah-vel", 10.0),
        ("hopper-rand-params", 25.0), ("walker-rand-params", 25.0), ("ant-goal", 50.0), ("humanoid-dir", 50.0))}
    family_defaults["walker-rand-params"]["latent"] = 40

    def __init__(self, cfg, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        self.psi = mlp(obs_dim + act_dim, 2 * self.latent, self.cfg.club_hidden, self.cfg.club_layers)

    def q_psi(self, obs: torch.Tensor, act: torch.Tensor):
        mu, u = torch.tanh(self.psi(torch.cat([obs, act], -1))).chunk(2, dim=-1)
        return mu, F.softplus(u)

    def loss(self, batch: ContextBatch):
        cfg = self.cfg
        B, J, T, z = batch.c_t.shape
        flat = lambda x: x.reshape(B, J * T, *x.shape[3:])  # noqa: E731  (one task's context: all its sequences)
        c, mask = flat(batch.c_t), flat(batch.mask)
        mu, var = self.q_psi(flat(batch.ctx["obs"]), flat(batch.ctx["act"]))
        l_psi = psi_loss(c.detach(), mu, var, mask)
        p, n = club_terms(c, mu.detach(), var.detach(), mask)
        l_club = p - n
        l_dm = dm_loss(batch.c_task, torch.arange(B, device=batch.c_task.device), cfg)
        total = cfg.w_psi * l_psi + cfg.w_club * l_club + cfg.w_dm * l_dm
        return total, {"L_psi": l_psi.detach(), "L_club": l_club.detach(), "L_Dm": l_dm.detach()}
