"""FOCAL (Li et al., 2021): the backbone with FOCAL's distance-metric loss only (paper Eq. 20).

Two forms of the loss over pairs i < j of sequence contexts (c_i, c_j) (``dm_form``):

* ``paper`` (Eq. 20): same task ||c_i - c_j||^2, different task zeta / (||c_i - c_j||^2 + eps);
  aggregated either as one mean over all pairs (``dm_agg="pooled"``) or as the mean over same-task
  pairs plus the mean over different-task pairs (``"separate"``, FOCAL's code, SPEC §7: with B = 16
  tasks and J = 2 sequences each, 16 attracting pairs would otherwise be drowned by 480 repelling ones).
* ``code`` (L_FOCAL^code, BASELINES.md; CSRO ``FOCAL_z_loss``), always separate:
      sum_same sqrt(mean_d (c_i - c_j)^2 + 1e-3) / (n_pos + 1e-3)
    + sum_diff zeta / (mean_d (c_i - c_j)^2 + eps) / (n_neg + 1e-3)
  The FOCAL baseline runs in this form with weight 10 (``FOCAL.defaults``; CSRO / IDAQ / ER-TRL's
  w_FOCAL, BASELINES.md §10; SPEC §7).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from tcmrl.errors import ConfigError
from tcmrl.methods.base import ContextBatch, ContextMethod, register


@dataclass
class DistanceMetricConfig:
    """The fields of L_Dm (Eq. 20), shared by every method that uses it."""

    w_dm: float = 1.0  # weight of L_Dm
    dm_zeta: float = 1.0
    dm_eps: float = 0.1
    # "paper" = Eq. 20 per pair; "code" = FOCAL's code form (L_FOCAL^code, BASELINES.md; FOCAL's default)
    dm_form: str = "paper"
    # "separate": mean over same-task pairs + mean over different-task pairs (FOCAL's code, SPEC §7);
    # "pooled": one mean over all pairs (sessions 1-3). The "code" form is always separate.
    dm_agg: str = "separate"

    def check(self) -> None:
        for k, options in (("dm_form", ("paper", "code")), ("dm_agg", ("separate", "pooled"))):
            if getattr(self, k) not in options:
                raise ConfigError(f"config field '{k}' must be one of {options}, got {getattr(self, k)!r}")


def _pairs(c: torch.Tensor, labels: torch.Tensor):
    """Squared distances of the unordered pairs i < j and whether each pair is same-task."""
    n = c.shape[0]
    d2 = (c[:, None, :] - c[None, :, :]).pow(2).sum(-1)  # (N, N); pdist^2 without sqrt: smooth at 0
    iu = torch.triu_indices(n, n, offset=1)
    return d2[iu[0], iu[1]], (labels[:, None] == labels[None, :])[iu[0], iu[1]]


def distance_metric_loss(c: torch.Tensor, labels: torch.Tensor, zeta: float = 1.0, eps: float = 0.1,
                         agg: str = "pooled") -> torch.Tensor:
    """L_Dm of Eq. 20 over all pairs i < j of the contexts ``c`` (N, z) with task ``labels`` (N,)."""
    if c.shape[0] < 2:
        return c.sum() * 0.0
    d2, same = _pairs(c, labels)
    per_pair = torch.where(same, d2, zeta / (d2 + eps))
    if agg == "pooled":
        return per_pair.mean()
    if agg != "separate":
        raise ValueError(f"dm_agg must be 'pooled' or 'separate', got {agg!r}")
    s = same.to(c.dtype)
    return (per_pair * s).sum() / s.sum().clamp(min=1) + (per_pair * (1 - s)).sum() / (1 - s).sum().clamp(min=1)


def focal_code_loss(c: torch.Tensor, labels: torch.Tensor, zeta: float = 1.0, eps: float = 0.1) -> torch.Tensor:
    """L_FOCAL^code (BASELINES.md): FOCAL's distance loss as its code computes it (mean over dims, sqrt)."""
    if c.shape[0] < 2:
        return c.sum() * 0.0
    d2, same = _pairs(c, labels)
    m2 = d2 / c.shape[-1]  # mean over the latent dims
    s = same.to(c.dtype)
    pos = (torch.sqrt(m2 + 1e-3) * s).sum() / (s.sum() + 1e-3)
    neg = (zeta / (m2 + eps) * (1 - s)).sum() / ((1 - s).sum() + 1e-3)
    return pos + neg


def dm_loss(c: torch.Tensor, labels: torch.Tensor, cfg) -> torch.Tensor:
    """L_Dm in the form the config selects (``dm_form``, ``dm_agg``, ``dm_zeta``, ``dm_eps``)."""
    if cfg.dm_form == "code":
        return focal_code_loss(c, labels, cfg.dm_zeta, cfg.dm_eps)
    return distance_metric_loss(c, labels, cfg.dm_zeta, cfg.dm_eps, cfg.dm_agg)


@register
class FOCAL(ContextMethod):
    name, paper_name = "focal", "FOCAL"
    Config = DistanceMetricConfig
    defaults = dict(dm_form="code", w_dm=10.0)
    in_quickstart = True

    def loss(self, batch: ContextBatch):
        z = batch.c_seq.reshape(-1, batch.c_seq.shape[-1])
        l_dm = dm_loss(z, batch.labels, self.cfg)
        return self.cfg.w_dm * l_dm, {"L_Dm": l_dm.detach()}
