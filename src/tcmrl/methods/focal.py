"""FOCAL (Li et al., 2021): the backbone with FOCAL's distance-metric loss only (paper Eq. 20).

For pairs of sequence contexts (c_i, c_j):
    same task:       ||c_i - c_j||^2
    different task:  zeta / (||c_i - c_j||^2 + eps)
averaged over all unordered pairs of the meta-batch.
"""

from __future__ import annotations

import torch

from tcmrl.methods.base import ContextBatch, ContextMethod, register


def distance_metric_loss(c: torch.Tensor, labels: torch.Tensor, zeta: float = 1.0, eps: float = 0.1) -> torch.Tensor:
    """L_Dm over all pairs i < j of the contexts ``c`` (N, z) with task ``labels`` (N,)."""
    n = c.shape[0]
    if n < 2:
        return c.sum() * 0.0
    d2 = (c[:, None, :] - c[None, :, :]).pow(2).sum(-1)  # (N, N); pdist^2 without sqrt: smooth at 0
    same = labels[:, None] == labels[None, :]
    per_pair = torch.where(same, d2, zeta / (d2 + eps))
    iu = torch.triu_indices(n, n, offset=1)
    return per_pair[iu[0], iu[1]].mean()


@register("focal")
class FOCAL(ContextMethod):
    def loss(self, batch: ContextBatch):
        z = batch.c_seq.reshape(-1, batch.c_seq.shape[-1])
        l_dm = distance_metric_loss(z, batch.labels, self.cfg.dm_zeta, self.cfg.dm_eps)
        return self.cfg.w_dm * l_dm, {"L_Dm": l_dm.item()}
