"""CORRO (Yuan & Lu, 2022): a contrastive transition encoder, pretrained and then frozen, with an attention
aggregator that the critic trains (BASELINES.md §3; CORRO ``train_contrastive.py``, ``models/generative.py``,
``train_offpolicy_with_trained_encoder.py``).

Phases (E4 ``pretrain``, before RL step 0; both resumable mid-way, their steps and time logged apart):
1. CVAE, pooled over all training tasks (``cvae_steps``, batch 128, Adam 3e-4):
       Enc(s, a, r, s') -> (mu, log sigma^2) in R^{2 z_c};  Dec(s, a, z) -> (s'_hat, r_hat);  z = mu + sigma * eps
       L_CVAE = beta * KL(N(mu, sigma^2) || N(0, I)) + MSE(s'_hat, s') + MSE(r_hat, r),  beta = 0.2
2. The transition encoder e(s, a, r, s') = normalize(MLP[h, h]) in S^{d-1} (``enc_out="l2"``), by InfoNCE over
   64 (task, query, key) triples per step, query and key two independent random transitions of one task:
       L_CORRO = -mean_b log[exp(q.k / tau) / (exp(q.k / tau) + sum_{n=1..16} exp(q.n_n / tau))],  tau = 0.1
   with 16 negatives per query sharing its (s, a), made without gradient (the encoder's gradient flows
   through q, k and every negative): ``negatives="cvae"``: (s~', r~) = Dec(s_q, a_q, eps), eps ~ N(0, I);
   variant ``rr`` (reward randomisation): r~ = r_q + N(0, 0.5^2), s~' = s'_q. As many contrastive steps as
   the family's RL step budget (``contrastive_steps`` = 0; BASELINES.md's D), whatever the run's ``steps``.
RL (the shared BRAC-SAC): the transition encoder is frozen; the aggregator
       alpha_t = softmax_t(w . e_t + b),   c = sum_t alpha_t e_t          (E2 ``aggregate``)
is trained only by L_Q (E7 ``rl_context``, grad_to_q); the actor, V and D see c detached. There is no
encoder loss in this phase: ``loss`` only logs L_CORRO of the RL batch's transitions (and is that loss, live,
for the landscape). Meta-testing is Algorithm 2 with the attention aggregate; the paper's CORRO row is the
better of the CVAE and RR variants (``best_of_variants``; the report adds it).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from tcmrl.context import encode
from tcmrl.methods.base import ContextBatch, ContextMethod, TrainView, register
from tcmrl.nets import mlp
from tcmrl.optim import Adam


@dataclass
class CORROConfig:
    negatives: str = "cvae"  # "cvae" | "rr"
    temperature: float = 0.1  # tau of InfoNCE
    n_neg: int = 16
    contrast_batch: int = 64  # (task, query, key) triples per contrastive step
    contrastive_steps: int = 0  # 0 = the family's RL step budget (FAMILY_DEFAULTS: 50k point robots, 40k cheetah)
    rr_std: float = 0.5
    cvae_latent: int = 5  # z_c
    cvae_hidden: int = 64  # h_c (one hidden layer)
    cvae_beta: float = 0.2
    cvae_steps: int = 50_000
    cvae_batch: int = 128
    pretrain_lr: float = 3e-4
    pretrain_checkpoint_every: int = 5_000

    def check(self) -> None:
        from tcmrl.errors import ConfigError

        if self.negatives not in ("cvae", "rr"):
            raise ConfigError(f"config field 'negatives' must be 'cvae' or 'rr', got {self.negatives!r}")
        for k in ("n_neg", "contrast_batch", "cvae_latent", "cvae_hidden", "cvae_batch", "pretrain_checkpoint_every"):
            if getattr(self, k) < 1:
                raise ConfigError(f"config field '{k}' must be >= 1, got {getattr(self, k)}")
        for k in ("contrastive_steps", "cvae_steps"):
            if getattr(self, k) < 0:
                raise ConfigError(f"config field '{k}' must be >= 0, got {getattr(self, k)}")
        if not self.temperature > 0:
            raise ConfigError(f"config field 'temperature' must be > 0, got {self.temperature}")


def info_nce(q: torch.Tensor, k: torch.Tensor, negatives: torch.Tensor, tau: float) -> torch.Tensor:
    """L_CORRO for queries q (b, d), keys k (b, d) and negatives (b, n, d)."""
    logits = torch.cat([(q * k).sum(-1, keepdim=True), torch.einsum("bd,bnd->bn", q, negatives)], 1) / tau
    return F.cross_entropy(logits, torch.zeros(q.shape[0], dtype=torch.long, device=q.device))


class CVAE(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, z: int, hidden: int):
        super().__init__()
        self.obs_dim, self.z = obs_dim, z
        self.enc = mlp(2 * obs_dim + act_dim + 1, 2 * z, hidden, 1)
        self.dec = mlp(obs_dim + act_dim + z, obs_dim + 1, hidden, 1)

    def decode(self, s, a, z) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.dec(torch.cat([s, a, z], -1))
        return out[..., :self.obs_dim], out[..., self.obs_dim:]  # s'_hat (s' itself, not a difference), r_hat

    def loss(self, t: dict, beta: float, generator) -> torch.Tensor:
        mu, log_var = self.enc(torch.cat([t["obs"], t["act"], t["ctx_rew"], t["next_obs"]], -1)).chunk(2, -1)
        z = mu + (0.5 * log_var).exp() * torch.randn(mu.shape, generator=generator, device=mu.device)
        s2, r = self.decode(t["obs"], t["act"], z)
        kl = 0.5 * (mu ** 2 + log_var.exp() - log_var - 1).sum(-1).mean()
        return beta * kl + F.mse_loss(s2, t["next_obs"]) + F.mse_loss(r, t["ctx_rew"])


@register
class CORRO(ContextMethod):
    name, paper_name = "corro", "CORRO"
    Config = CORROConfig
    encoder_trained_by_loss = False  # trained in pretraining, then frozen
    defaults = dict(enc_out="l2", enc_layers=2, enc_hidden=64, latent=5)
    family_defaults = {
        "hopper-rand-params": dict(latent=40, enc_hidden=128, cvae_latent=64, cvae_hidden=128),
        "walker-rand-params": dict(latent=32, enc_hidden=128, cvae_latent=64, cvae_hidden=128),
        "ant-goal": dict(cvae_latent=64, cvae_hidden=128),
        "humanoid-dir": dict(latent=32, enc_hidden=128, cvae_latent=64, cvae_hidden=128),
    }
    variants = {"full": {}, "rr": dict(negatives="rr")}
    best_of_variants = ("full", "rr")

    def __init__(self, cfg, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        m = self.cfg
        self.attn = nn.Linear(self.latent, 1)  # the aggregator's (w, b): trained by L_Q only
        self.cvae = CVAE(obs_dim, act_dim, m.cvae_latent, m.cvae_hidden) if m.negatives == "cvae" else None
        # pretraining progress (in the state dict, so a resume continues or skips it)
        self.register_buffer("cvae_done", torch.zeros((), dtype=torch.long))
        self.register_buffer("contrast_done", torch.zeros((), dtype=torch.long))
        self.register_buffer("contrast_total", torch.full((), -1, dtype=torch.long))  # -1: not started
        self._opt_state: dict = {}
        self._opts: dict = {}

    # -- E2: attention over transitions ----------------------------------------------------------
    def aggregate(self, c_t: torch.Tensor, mask: torch.Tensor, dims) -> torch.Tensor:
        """sum_t softmax_t(w . c^t + b) c^t over ``dims``, padding excluded (zeros for a set with none)."""
        dims = (dims,) if isinstance(dims, int) else tuple(dims)
        if any(c_t.shape[d] == 0 for d in dims):  # nothing collected yet
            return c_t.sum(dims)
        score = self.attn(c_t).squeeze(-1).masked_fill(~mask, float("-inf"))
        top = score.amax(dim=dims, keepdim=True)
        top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
        w = torch.exp(score - top) * mask
        w = w / w.sum(dims, keepdim=True).clamp(min=1e-12)
        return (w.unsqueeze(-1) * c_t).sum(dims)

    # -- negatives ----------------------------------------------------------------------------------
    @torch.no_grad()
    def negatives(self, t: dict, n: int, generator) -> dict:
        """``n`` negatives per transition of ``t`` (b, .), sharing its (s, a): fields (b, n, .)."""
        rep = {k: t[k][:, None].expand(t[k].shape[0], n, t[k].shape[-1]) for k in ("obs", "act", "ctx_rew", "next_obs")}
        if self.cfg.negatives == "rr":
            noise = torch.randn(rep["ctx_rew"].shape, generator=generator, device=rep["ctx_rew"].device)
            return {**rep, "ctx_rew": rep["ctx_rew"] + self.cfg.rr_std * noise}
        z = torch.randn(*rep["obs"].shape[:2], self.cvae.z, generator=generator, device=rep["obs"].device)
        s2, r = self.cvae.decode(rep["obs"], rep["act"], z)
        return {**rep, "next_obs": s2, "ctx_rew": r}

    def contrastive_loss(self, encoder, query: dict, key: dict, generator) -> torch.Tensor:
        neg = self.negatives(query, self.cfg.n_neg, generator)
        return info_nce(encode(encoder, query), encode(encoder, key), encode(encoder, neg), self.cfg.temperature)

    # -- E4: pretraining ------------------------------------------------------------------------------
    def private_parameters(self):
        return list(self.cvae.parameters()) if self.cvae is not None else []

    def needs_pretraining(self) -> bool:
        return int(self.contrast_total) < 0 or int(self.contrast_done) < int(self.contrast_total)

    def pretrain_steps(self) -> int:
        return int(self.cvae_done) + int(self.contrast_done)

    def _optimisers(self, encoder) -> dict:
        if not self._opts:
            lr = self.cfg.pretrain_lr
            self._opts = {"encoder": Adam(list(encoder.parameters()), lr)}
            if self.cvae is not None:
                self._opts["cvae"] = Adam(list(self.cvae.parameters()), lr)
            for k, st in self._opt_state.items():
                self._opts[k].load_state_dict(st)
        return self._opts

    def extra_state(self) -> dict:
        return {k: o.state_dict() for k, o in self._opts.items()} or dict(self._opt_state)

    def load_extra_state(self, state: dict) -> None:
        self._opt_state = dict(state)
        self._opts = {}

    def pretrain(self, view: TrainView) -> None:
        from tcmrl.progress import progress_bar

        cfg, data, rng, gen = self.cfg, view.data, view.rng, view.generator
        if int(self.contrast_total) < 0:  # fixed once, when pretraining starts
            from tcmrl.config import FAMILY_DEFAULTS

            self.contrast_total.fill_(cfg.contrastive_steps or FAMILY_DEFAULTS[self.train_cfg.family]["steps"])
        opts = self._optimisers(view.encoder)
        n_cvae = cfg.cvae_steps if self.cvae is not None else 0
        total = n_cvae + int(self.contrast_total)
        bar = progress_bar(total=total, initial=self.pretrain_steps(), desc=f"pretrain corro ({cfg.negatives})",
                           unit="step", disable=not view.progress)
        acc: list[torch.Tensor] = []

        def after(step: int, loss: torch.Tensor, key: str) -> None:
            bar.update(1)
            acc.append(loss.detach())
            if step % view.log_every == 0:
                view.log(self.pretrain_steps(), {f"pretrain/{key}": torch.stack(acc).mean().item()})
                acc.clear()
            if step % cfg.pretrain_checkpoint_every == 0:
                view.checkpoint()

        try:
            while int(self.cvae_done) < n_cvae:  # 1. the CVAE, pooled over the training tasks
                t = data.sample_transitions(rng.integers(data.n_tasks, size=cfg.cvae_batch), 1, rng)
                loss = self.cvae.loss({k: v[:, 0] for k, v in t.items()}, cfg.cvae_beta, gen)
                opts["cvae"].zero_grad(set_to_none=True)
                loss.backward()
                opts["cvae"].step()
                self.cvae_done += 1
                after(int(self.cvae_done), loss, "loss_cvae")
            acc.clear()
            while int(self.contrast_done) < int(self.contrast_total):  # 2. the contrastive encoder
                t = data.sample_transitions(rng.integers(data.n_tasks, size=cfg.contrast_batch), 2, rng)
                loss = self.contrastive_loss(view.encoder, {k: v[:, 0] for k, v in t.items()},
                                             {k: v[:, 1] for k, v in t.items()}, gen)
                opts["encoder"].zero_grad(set_to_none=True)
                loss.backward()
                opts["encoder"].step()
                self.contrast_done += 1
                after(int(self.contrast_done), loss, "L_CORRO")
        finally:
            bar.close()

    # -- RL phase ---------------------------------------------------------------------------------
    def loss(self, batch: ContextBatch):
        """No encoder loss while RL trains (the encoder is frozen): L_CORRO of the RL batch is logged, and
        returned live only where the loss itself is wanted (``batch.train`` False: the landscape)."""
        rl = batch.rl  # (B, n, .): two transitions of each task as query and key
        with torch.set_grad_enabled(not batch.train):
            l_corro = self.contrastive_loss(batch.encoder, {k: v[:, 0] for k, v in rl.items()},
                                            {k: v[:, 1] for k, v in rl.items()}, batch.generator)
        if batch.train:
            return torch.zeros((), device=l_corro.device), {"L_CORRO": l_corro.detach()}
        return l_corro, {"L_CORRO": l_corro.detach()}

    def rl_context(self, batch: ContextBatch):
        """(E7) the attention aggregate over the frozen encoder's c^t: only (w, b) get L_Q's gradient."""
        return self.aggregate(batch.c_t.detach(), batch.mask, (1, 2)), True

