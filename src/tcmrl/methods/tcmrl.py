"""TCMRL: task characteristic contexts (the paper's method), as context objectives over the backbone.

Total encoder loss (paper Sec. 4, SPEC §4):
    L = w_r L_r + w_s L_s + w_dm L_Dm + w_cm L_Cm + w_cycl (L_For + L_Back + L_Inv)

* Estimators (Eq. 2): r̂(s, a, c) and ŝ(s, a, c) (ŝ predicts s' - s internally). Each sequence
  context c_{i,j} predicts the transitions of the *next* sequence j+1 of the same task (the primed
  h'_i of Eq. 2: same task, other data), trained end to end into the encoder.
* Characteristic metric (Eq. 5-9): for context pairs (c_i, c_j) and an anchor task k,
      d_Cm(c_i, c_j) = mean_t |r̂(s_k, a_k, c_i) - r̂(s_k, a_k, c_j)| + ||ŝ(s_k, a_k, c_i) - ŝ(s_k, a_k, c_j)||_2
  (the ground truth of Eq. 5-7 cancels), d = ||c_i - c_j||_2 (Eq. 8), L_Cm = mean (d_Cm^2 - d^2)^2 (Eq. 9;
  ``cm_form`` selects a bounded-gradient variant).
  Pairs are drawn so that the label cases i=j=k, two equal, all distinct each make up ~1/3.
* Cyclic interrelation (Eq. 10-15) on per-transition contexts c^t, for every window start t:
      forward   prior mean(c^t .. c^{t+K-2}),   target c^{t+K-1}   (InfoNCE over tasks, score m W c)
      backward  prior mean(c^{t+1} .. c^{t+K-1}), target c^t
      inverse   Inv(c^t, c^{t+K-1}) regresses mean(c^{t+1} .. c^{t+K-2})   (zero for K = 2)
  Window means come from prefix sums; all windows and tasks are computed at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tcmrl.errors import ConfigError
from tcmrl.methods.base import ContextBatch, ContextMethod, register
from tcmrl.methods.focal import DistanceMetricConfig, dm_loss
from tcmrl.nets import mlp

CASES = ("all_equal", "two_equal", "all_distinct")
STATE_NORMS = ("l2", "l1")  # d_Cm's norm of the state estimates' difference (``cm_state_norm``)
CM_FORMS = ("squared", "distance", "huber")  # the penalty of L_Cm (``cm_form``; Eq. 9 is "squared")


# -- L_r, L_s (Eq. 2) ----------------------------------------------------------------------------


def estimator_losses(r_est, s_est, c_seq, ctx, mask, steps=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Context j of each task predicts the transitions of sequence j+1 (mod J) of that task.

    ``steps``: optional indices along T of the transitions used (an unbiased subsample of the MSE).
    """
    sel = (lambda x: x) if steps is None else (lambda x: x[:, :, steps])  # noqa: E731
    tgt = {k: sel(torch.roll(ctx[k], shifts=-1, dims=1)) for k in ("obs", "act", "ctx_rew", "next_obs")}
    m = sel(torch.roll(mask, shifts=-1, dims=1)).float()
    c = c_seq[:, :, None, :].expand(*tgt["obs"].shape[:3], c_seq.shape[-1])
    x = torch.cat([tgt["obs"], tgt["act"], c], -1)
    r_hat = r_est(x)
    s_hat = tgt["obs"] + s_est(x)
    denom = m.sum().clamp(min=1)
    l_r = (((r_hat - tgt["ctx_rew"]) ** 2).squeeze(-1) * m).sum() / denom
    l_s = (((s_hat - tgt["next_obs"]) ** 2).mean(-1) * m).sum() / denom
    return l_r, l_s


# -- L_Cm (Eq. 5-9) --------------------------------------------------------------------------


def draw_cm_triples(n_tasks: int, per_task: int, n_pairs: int, rng: np.random.Generator):
    """Context pairs (i, j) and anchor tasks k with the three label cases in roughly equal shares.

    Contexts are indexed task * per_task + slot. Returns (i, j, k, case) arrays of length n_pairs;
    ``case`` is the realised label case (0 all equal, 1 two equal, 2 all distinct). With fewer than 3
    tasks the impossible cases are replaced by possible ones.
    """
    B, J, P = n_tasks, per_task, n_pairs
    a = rng.integers(B * J, size=P)
    ta, ja = a // J, a % J
    case = np.arange(P) % 3
    if B == 1:
        case[:] = 0
    elif B == 2:
        case[case == 2] = 1
    sub = rng.integers(3, size=P)  # case 1: 0 -> i=j!=k, 1 -> i=k!=j, 2 -> j=k!=i
    same_partner = (case == 0) | ((case == 1) & (sub == 0))
    jb_same = (ja + 1 + rng.integers(max(J - 1, 1), size=P)) % J if J > 1 else ja
    other = (ta + 1 + rng.integers(max(B - 1, 1), size=P)) % B
    tb = np.where(same_partner, ta, other)
    jb = np.where(same_partner, jb_same, rng.integers(J, size=P))
    lo, hi = np.minimum(ta, tb), np.maximum(ta, tb)
    third = rng.integers(max(B - 2, 1), size=P)  # uniform over tasks other than ta, tb
    third = third + (third >= lo)
    third = third + (third >= hi)
    other_k = (ta + 1 + rng.integers(max(B - 1, 1), size=P)) % B
    tk = np.select([case == 0, (case == 1) & (sub == 0), (case == 1) & (sub == 1), case == 1],
                   [ta, other_k, ta, tb], default=third)
    realised = np.where((ta == tb) & (tb == tk), 0,
                        np.where((ta != tb) & (tb != tk) & (ta != tk), 2, 1))
    return ta * J + ja, tb * J + jb, tk, realised


def characteristic_metric(r_est, s_est, c_i, c_j, anchor_obs, anchor_act, state_norm: str = "l2",
                          terms: bool = False):
    """d_Cm for each pair (Eq. 5-7): (P,) from contexts (P, z) and anchor transitions (P, n, .).

    ``state_norm``: the norm of the state estimates' difference, "l2" (SPEC §4) or "l1" (Eq. 7 names none).
    ``terms``: return the reward and state terms apart, ((P,), (P,)), whose sum is d_Cm (to diagnose which one
    carries the task: scripts/diagnose_context_terms.py).
    """
    n = anchor_obs.shape[1]
    c = torch.stack([c_i, c_j])[:, :, None, :].expand(2, c_i.shape[0], n, c_i.shape[-1])
    sa = torch.cat([anchor_obs, anchor_act], -1).expand(2, *anchor_obs.shape[:2], -1)
    x = torch.cat([sa, c], -1)
    r = r_est(x).squeeze(-1)  # (2, P, n)
    s = s_est(x)  # the s + delta offset cancels in the difference
    ds = s[0] - s[1]
    ds = ds.norm(dim=-1) if state_norm == "l2" else ds.abs().sum(-1)  # norm(): bit for bit as before the option
    dr = (r[0] - r[1]).abs()
    if terms:
        return dr.mean(-1), ds.mean(-1)
    return (dr + ds).mean(-1)  # one mean of the sum: bit for bit as before ``terms``


def characteristic_metric_loss(r_est, s_est, c, i, j, anchor_obs, anchor_act, detach_target: bool = True,
                               state_norm: str = "l2", form: str = "squared", huber_delta: float = 1.0):
    """L_Cm over context pairs (Eq. 9 or a bounded form: ``cm_penalty``)."""
    return cm_penalty(*cm_distances(r_est, s_est, c, i, j, anchor_obs, anchor_act, detach_target, state_norm),
                      form, huber_delta)


def cm_distances(r_est, s_est, c, i, j, anchor_obs, anchor_act, detach_target: bool = True, state_norm: str = "l2"):
    """(d_Cm, d^2) for each pair: the characteristic metric (a target unless ``detach_target`` is False) and the
    squared context distance ||c_i - c_j||^2 (no sqrt: smooth when c_i = c_j)."""
    c_i, c_j = c[i], c[j]
    if detach_target:
        with torch.no_grad():
            d_cm = characteristic_metric(r_est, s_est, c_i.detach(), c_j.detach(), anchor_obs, anchor_act,
                                         state_norm)
    else:
        d_cm = characteristic_metric(r_est, s_est, c_i, c_j, anchor_obs, anchor_act, state_norm)
    return d_cm, (c_i - c_j).pow(2).sum(-1)


def cm_penalty(d_cm, d2, form: str = "squared", huber_delta: float = 1.0):
    """L_Cm from the pairs' (d_Cm, d^2), by ``form``:

    * "squared" (Eq. 9): mean (d_Cm^2 - d^2)^2 with d = ||c_i - c_j||_2. Quartic in the contexts: its gradient
      grows as residual x d, and one batch of large residuals can saturate tanh units for good (docs/methods.md).
    * "distance": mean (d_Cm - d)^2, the same isometry on distances; its gradient in c is at most 2|d_Cm - d|.
    * "huber": Eq. 9's residual r = d_Cm^2 - d^2 through 2·Huber_δ: r^2 where |r| <= δ (Eq. 9 itself), linear
      beyond, so a pair's gradient in r is at most 2δ.
    """
    if form == "distance":  # the 1e-12 keeps d's gradient finite (zero) for a pair of one context with itself
        return ((d_cm - (d2 + 1e-12).sqrt()) ** 2).mean()
    res = d_cm ** 2 - d2
    if form == "huber":
        return 2 * F.huber_loss(res, torch.zeros_like(res), delta=huber_delta)
    return (res ** 2).mean()


# -- L_Cycl (Eq. 10-15) -------------------------------------------------------------------------


def _info_nce(prior, target, W, labels, win_valid) -> torch.Tensor:
    """Mean over valid (row, t) of -log softmax_b(prior_a^t W target_b^t)[a]; same-task b != a masked."""
    n = prior.shape[0]
    scores = torch.einsum("atz,zy,bty->tab", prior, W, target)  # (Tw, N, N)
    eye = torch.eye(n, dtype=torch.bool, device=prior.device)
    same_task = (labels[:, None] == labels[None, :]) & ~eye
    invalid_col = (~win_valid).T[:, None, :] & ~eye  # partner windows that run past an episode end
    scores = scores.masked_fill(same_task[None] | invalid_col, float("-inf"))
    logp = torch.log_softmax(scores, dim=-1).diagonal(dim1=1, dim2=2)  # (Tw, N)
    valid = win_valid.T
    return -torch.where(valid, logp, torch.zeros_like(logp)).sum() / valid.sum().clamp(min=1)


def cyclic_losses(c_t, step_valid, labels, W, inv, K: int, use_for=True, use_back=True, use_inv=True,
                  starts=None):
    """(L_For, L_Back, L_Inv) on per-transition contexts ``c_t`` (N, T, z), all windows at once.

    ``starts``: optional subset of window starts t (default all 0..T-K), an unbiased subsample.
    """
    n, T, z = c_t.shape
    if K > T:
        raise ValueError(f"subtrajectory length K={K} exceeds the context sequence length {T}")
    zero = c_t.sum() * 0.0
    S = F.pad(torch.cumsum(c_t, 1), (0, 0, 1, 0))  # S[:, u] = sum of c^0 .. c^{u-1}
    Mv = F.pad(torch.cumsum(step_valid.float(), 1), (1, 0))
    dev = c_t.device
    t = torch.arange(T - K + 1, device=dev) if starts is None else torch.as_tensor(starts, device=dev)
    win_valid = (Mv[:, t + K] - Mv[:, t]) == K  # (N, Tw) every step of the window is real data
    l_for = l_back = l_inv = zero
    if use_for:
        prior = (S[:, t + K - 1] - S[:, t]) / (K - 1)
        l_for = _info_nce(prior, c_t[:, t + K - 1], W, labels, win_valid)
    if use_back:
        prior = (S[:, t + K] - S[:, t + 1]) / (K - 1)
        l_back = _info_nce(prior, c_t[:, t], W, labels, win_valid)
    if use_inv and K > 2:
        target = (S[:, t + K - 1] - S[:, t + 1]) / (K - 2)
        pred = inv(torch.cat([c_t[:, t], c_t[:, t + K - 1]], -1))
        err = ((pred - target) ** 2).mean(-1)
        l_inv = (err * win_valid).sum() / win_valid.sum().clamp(min=1)
    return l_for, l_back, l_inv


@dataclass
class TCMRLConfig(DistanceMetricConfig):
    """TCMRL's fields (SPEC §4); L_Dm's come from ``DistanceMetricConfig``."""

    w_r: float = 1.0
    w_s: float = 1.0
    w_cm: float = 1.0  # characteristic metric (Eq. 5-9)
    w_cycl: float = 1.0  # cyclic interrelation (Eq. 10-15)
    use_for: bool = True
    use_back: bool = True
    use_inv: bool = True
    K: int = 16  # subtrajectory length of L_Cycl (Table 4)
    est_steps: int = 64  # L_r/L_s on this many random steps of each sequence (0 = all; point robots: all 20)
    cycl_windows: int = 64  # L_Cycl on this many random window starts per step (0 = all T-K+1)
    cm_pairs: int = 0  # context pairs per step for L_Cm; 0 = as many as contexts in the batch
    cm_anchor: int = 32  # anchor transitions (s_k, a_k) per pair
    cm_grad: bool = False  # let d_Cm carry gradient (default: a target, as in bisimulation learning)
    cm_state_norm: str = "l2"  # d_Cm's state term: "l2" (SPEC §4) or "l1" (Eq. 7 names no norm)
    cm_form: str = "squared"  # L_Cm's penalty: "squared" (Eq. 9), "distance" or "huber" (bounded gradients)
    cm_huber_delta: float = 1.0  # "huber": the residual |d_Cm^2 - d^2| beyond which the penalty is linear

    def check(self) -> None:
        super().check()
        if self.K < 2:
            raise ConfigError(f"config field 'K' must be >= 2, got {self.K}")
        if self.cm_state_norm not in STATE_NORMS:
            raise ConfigError(f"config field 'cm_state_norm' must be one of {sorted(STATE_NORMS)}, "
                              f"got {self.cm_state_norm!r}")
        if self.cm_form not in CM_FORMS:
            raise ConfigError(f"config field 'cm_form' must be one of {list(CM_FORMS)}, got {self.cm_form!r}")
        if not self.cm_huber_delta > 0:
            raise ConfigError(f"config field 'cm_huber_delta' must be > 0, got {self.cm_huber_delta}")


def _paper_ablations():
    from tcmrl.paper import table3_ablations

    return table3_ablations()


def _paper_k():
    from tcmrl.paper import table4_subtrajectory_length

    return table4_subtrajectory_length()


@register
class TCMRL(ContextMethod):
    name, paper_name = "tcmrl", "TCMRL"
    Config = TCMRLConfig
    # K per family from the paper's Appendix H.2
    family_defaults = {"point-robot": dict(K=16), "sparse-point-robot": dict(K=32), "point-robot-wind": dict(K=32),
                       "cheetah-vel": dict(K=32), "hopper-rand-params": dict(K=64), "walker-rand-params": dict(K=8),
                       "ant-goal": dict(K=32), "humanoid-dir": dict(K=4)}
    # Table 3's ablations
    variants = {
        "full": {},
        "no-cm": dict(w_cm=0.0),
        "no-cycl": dict(w_cycl=0.0),
        "no-for": dict(use_for=False),
        "no-back": dict(use_back=False),
        "no-inv": dict(use_inv=False),
        "only-for": dict(use_back=False, use_inv=False),
        "only-back": dict(use_for=False, use_inv=False),
        "only-inv": dict(use_for=False, use_back=False),
    }
    paper_ablations = staticmethod(_paper_ablations)
    swept_fields = {"K": ("Table 4: subtrajectory length K", _paper_k)}
    in_quickstart = True

    def __init__(self, cfg, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        z, h, nh = cfg.latent, cfg.hidden, cfg.n_hidden
        self.r_est = mlp(obs_dim + act_dim + z, 1, h, nh)
        self.s_est = mlp(obs_dim + act_dim + z, obs_dim, h, nh)
        self.inv = mlp(2 * z, z, h, nh)
        # The bilinear score of Eq. 11/13; a parameter of this module, so it is in the optimiser.
        self.W = nn.Parameter(torch.eye(z) + 0.01 * torch.randn(z, z))

    @staticmethod
    def min_sequence_length(cfg) -> int:
        return cfg.K if cfg.w_cycl and (cfg.use_for or cfg.use_back or cfg.use_inv) else 1

    def loss(self, batch: ContextBatch):
        cfg = self.cfg
        B, J, T, z = batch.c_t.shape
        c = batch.c_seq.reshape(B * J, z)
        labels = batch.labels
        logs: dict = {}  # 0-dim tensors (read back to the host only when logged) and floats
        steps = None
        if cfg.est_steps and cfg.est_steps < T:  # long sequences: a random subset of steps
            steps = torch.as_tensor(np.sort(batch.rng.choice(T, cfg.est_steps, replace=False)), device=c.device)
        l_r, l_s = estimator_losses(self.r_est, self.s_est, batch.c_seq, batch.ctx, batch.mask, steps)
        total = cfg.w_r * l_r + cfg.w_s * l_s
        logs.update(L_r=l_r.detach(), L_s=l_s.detach())
        if cfg.w_dm:
            l_dm = dm_loss(c, labels, cfg)
            total = total + cfg.w_dm * l_dm
            logs["L_Dm"] = l_dm.detach()
        if cfg.w_cm:
            i, j, k, case = draw_cm_triples(B, J, cfg.cm_pairs or B * J, batch.rng)
            n = min(cfg.cm_anchor, batch.rl["obs"].shape[1])
            kt, it, jt = (torch.as_tensor(x, device=c.device) for x in (k, i, j))
            d_cm, d2 = cm_distances(self.r_est, self.s_est, c, it, jt, batch.rl["obs"][kt, :n],
                                    batch.rl["act"][kt, :n], not cfg.cm_grad, cfg.cm_state_norm)
            l_cm = cm_penalty(d_cm, d2, cfg.cm_form, cfg.cm_huber_delta)
            total = total + cfg.w_cm * l_cm
            logs["L_Cm"] = l_cm.detach()
            if cfg.cm_form != "squared":  # Eq. 9's value as well, to read a bounded run beside the others
                logs["L_Cm_eq9"] = ((d_cm ** 2 - d2) ** 2).mean().detach()
            freq = np.bincount(case, minlength=3) / len(case)
            logs.update({f"cm_case_{name}": float(f) for name, f in zip(CASES, freq)})
        if cfg.w_cycl and (cfg.use_for or cfg.use_back or cfg.use_inv):
            n_win = T - cfg.K + 1
            starts = None
            if cfg.cycl_windows and cfg.cycl_windows < n_win:  # long sequences: a random subset of windows
                starts = np.sort(batch.rng.choice(n_win, cfg.cycl_windows, replace=False))
            l_for, l_back, l_inv = cyclic_losses(batch.c_t.reshape(B * J, T, z), batch.mask.reshape(B * J, T),
                                                 labels, self.W, self.inv, cfg.K, cfg.use_for, cfg.use_back,
                                                 cfg.use_inv, starts)
            total = total + cfg.w_cycl * (l_for + l_back + l_inv)
            logs.update(L_For=l_for.detach(), L_Back=l_back.detach(), L_Inv=l_inv.detach())
        return total, logs
