"""ANOLE (Ren et al., 2022) in the minimal offline form of BASELINES.md §8: an embedding table of the
training tasks, trained by fragment preferences and by the critic, and a test-time search over candidate
embeddings driven by noisy preference queries (Berlekamp's volume; ANOLE ``binary_search/berlekamp.py``).

This is an adaptation of an online method. ANOLE collects its data while meta-training (PEARL-style) and asks
a reward oracle at test time; here the table learns from the offline data, and the test-time oracle compares
fragments of the test task's own adaptation rollouts by their observed return, flipped with probability
``noise`` (a weaker signal than a reward function). Where every task shares one reward function
(``SHARED_REWARD``: the task changes the dynamics), a preference carries no task information, and the report
prints that in ANOLE's cell instead of a number.

Training (ANOLE ``sac.py::_take_step``, ``sample_pref_comparison``; d = 5):
    z_k = mu_k + sigma_k * eps                 one (mu, log sigma) row per training task, mu ~ N(0, 1), log sigma = 0
    r̂(s, a, s') = tanh(phi(s, a, s') . z_k)     phi: MLP 3 x 200, identity output in R^d
    P = sigmoid(sum r̂(frag_1) - sum r̂(frag_2))  two min(64, T)-step fragments of the task's offline sequences
    L = kl_weight * 1/2 mean(mu^2 + sigma^2 - log sigma^2 - 1) + pref_weight * BCE(P, 1[R_1 >= R_2])
and L_Q trains z_k as well (E7 ``rl_context``, grad_to_q): the critic learns from the environment's rewards
with a live z_k. No transition encoder takes part (the library's encoder is built and left untrained).

Test (``ANOLEStrategy``), within Algorithm 2's episode budget, all tested tasks at once:
    N_c = max(n_train, floor(2^K / sum_{i <= E} C(K, i))) candidates per task, each a reparameterised sample of a
    random training task's embedding; E = floor(noise * K) wrong answers allowed. The K queries are split over
    the adaptation episodes; every episode acts with the best-scoring candidate (ties broken by U(-0.01, 0.01);
    the first t_r steps random, as Algorithm 2). One query: of ``query_pairs`` random pairs of fragments of the
    transitions collected in the task so far, take the pair whose worst case over the two answers of
        V = sum_c sum_{i <= E - (q + 1 - x_c)} C(K - q - 1, i)       (x_c: candidate c's score after the answer)
    is smallest; the answer is 1[R_1 > R_2] of the observed returns XOR a flip of probability ``noise``; every
    candidate whose predicted preference agrees scores 1; then E <- max(E, min_c(q - x_c)). The final episode
    acts with the arg-max candidate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tcmrl.evaluation import TestStrategy
from tcmrl.methods.base import ContextBatch, ContextMethod, register
from tcmrl.nets import mlp

# Families whose tasks share one reward function (they differ in dynamics): no preference tells them apart.
SHARED_REWARD = ("point-robot-wind", "hopper-rand-params", "walker-rand-params")


@dataclass
class ANOLEConfig:
    kl_weight: float = 0.1
    pref_weight: float = 10.0
    fragment: int = 64  # fragment length, at most the sequence (min(64, H))
    pref_pairs: int = 4  # fragment pairs per task per step
    phi_hidden: int = 200
    phi_layers: int = 3
    n_queries: int = 10  # K
    noise: float = 0.2  # epsilon: the probability that the oracle's answer is flipped
    query_pairs: int = 100  # random fragment pairs considered per query

    def check(self) -> None:
        from tcmrl.errors import ConfigError

        for k in ("fragment", "pref_pairs", "phi_hidden", "n_queries", "query_pairs"):
            if getattr(self, k) < 1:
                raise ConfigError(f"config field '{k}' must be >= 1, got {getattr(self, k)}")
        if not 0 <= self.noise < 0.5:
            raise ConfigError(f"config field 'noise' must be in [0, 0.5), got {self.noise}")


def lie_budget(K: int, noise: float) -> int:
    """E = floor(noise * K): the wrong answers a search of K queries tolerates."""
    return int(math.floor(noise * K + 1e-9))


def n_candidates(n_train: int, K: int, noise: float) -> int:
    """N_c = max(n_train, floor(2^K / sum_{i <= E} C(K, i))): as many candidates as K noisy answers can tell apart."""
    ball = sum(math.comb(K, i) for i in range(lie_budget(K, noise) + 1))
    return max(n_train, 2 ** K // ball)


def volume_table(K: int) -> np.ndarray:
    """``table[r, l + 1] = sum_{i <= l} C(r, i)`` for r remaining questions and l remaining lies (0 for l < 0)."""
    table = np.zeros((K + 1, K + 2))
    for r in range(K + 1):
        table[r, 1:] = np.cumsum([math.comb(r, i) for i in range(K + 1)])
    return table


def berlekamp_choice(prefers_1: np.ndarray, scores: np.ndarray, E: np.ndarray, q: int, K: int,
                     table: np.ndarray) -> np.ndarray:
    """Per task, the query pair (of P) whose worst case over both answers of the Berlekamp volume
    sum_c sum_{i <= E - (q + 1 - x_c)} C(K - q - 1, i) is smallest. ``prefers_1`` (n, N_c, P): each candidate's
    predicted answer; ``scores`` (n, N_c); ``E`` (n,); ``table``: ``volume_table(K)``. Returns (n,) indices."""
    worst = np.zeros((prefers_1.shape[0], prefers_1.shape[2]))
    for answer in (False, True):
        x = scores[:, :, None] + (prefers_1 == answer)  # the scores after this answer
        lies_left = E[:, None, None] - (q + 1 - x)
        worst = np.maximum(worst, table[K - q - 1, np.clip(lies_left, -1, K) + 1].sum(1))
    return worst.argmin(1)


def preference_loss(pred_1: torch.Tensor, pred_2: torch.Tensor, ret_1: torch.Tensor, ret_2: torch.Tensor):
    """BCE(sigmoid(pred_1 - pred_2), 1[ret_1 >= ret_2]): predicted and true fragment returns of pairs."""
    return F.binary_cross_entropy_with_logits(pred_1 - pred_2, (ret_1 >= ret_2).to(pred_1.dtype))


def window_sums(x: torch.Tensor, L: int) -> torch.Tensor:
    """Sums of every L-step window along the last dim (prefix sums): (..., T) -> (..., T - L + 1)."""
    s = F.pad(torch.cumsum(x, -1), (1, 0))
    return s[..., L:] - s[..., :-L]


class ANOLEStrategy(TestStrategy):
    """The preference search of the module docstring, over all tested tasks at once."""

    random_explore = True

    def __init__(self, method: ANOLE):
        self.m, self.cfg = method, method.cfg

    def begin(self, view) -> None:
        super().begin(view)
        cfg, m, n = self.cfg, self.m, view.n
        self.K, self.q = cfg.n_queries, 0
        self.E = np.full(n, lie_budget(self.K, cfg.noise))
        self.table = volume_table(self.K)
        n_c = n_candidates(m.n_train, self.K, cfg.noise)
        rows = torch.as_tensor(view.rng.integers(m.n_train, size=(n, n_c)))
        eps = torch.as_tensor(view.rng.standard_normal((n, n_c, m.latent)), dtype=torch.float32)
        with torch.no_grad():
            self.candidates = m.mu.cpu()[rows] + m.log_sigma.cpu()[rows].exp() * eps  # (n, N_c, d)
        self.scores = np.zeros((n, n_c), dtype=np.int64)
        self.steps: list[dict] = []  # the adaptation episodes' transitions
        self.plan = [len(p) for p in np.array_split(np.arange(self.K), max(view.adapt_episodes, 1))]

    def best(self) -> torch.Tensor:
        """(n, d) the best-scoring candidate of each task (ties broken by U(-0.01, 0.01))."""
        noisy = self.scores + self.view.rng.uniform(-0.01, 0.01, self.scores.shape)
        pick = noisy.argmax(1)
        return self.candidates[np.arange(len(pick)), pick].to(self.view.agent.device)

    def acting_context(self, e: int) -> torch.Tensor:
        return self.best()

    def final_context(self, running: torch.Tensor) -> torch.Tensor:
        return self.best()

    def end_episode(self, e, returns, episode_context, used, traj=None) -> None:
        self.steps.append({k: traj[k] for k in ("observations", "actions", "next_observations", "rewards", "mask")})
        for _ in range(self.plan[e] if e < len(self.plan) else 0):
            self.ask()

    @torch.no_grad()
    def predicted_rewards(self, steps: dict) -> np.ndarray:
        """r̂ of every collected step for every candidate, (n, N_c, T), zero on padding."""
        m = self.m
        dev = next(m.phi.parameters()).device
        t = lambda k: torch.as_tensor(steps[k], dtype=torch.float32, device=dev)  # noqa: E731
        phi = m.phi(torch.cat([t("observations"), t("actions"), t("next_observations")], -1))  # (n, T, d)
        r = torch.tanh(torch.einsum("ntd,ncd->nct", phi, self.candidates.to(dev)))
        return (r * t("mask")[:, None, :]).cpu().numpy()

    def ask(self) -> None:
        """One query in every task: choose the pair (Berlekamp), ask the noisy oracle, score the candidates."""
        rng, K, q = self.view.rng, self.K, self.q
        if q >= K:
            return
        steps = {k: np.concatenate([s[k] for s in self.steps], 1) for k in self.steps[0]}
        n, T = steps["mask"].shape
        L = min(self.cfg.fragment, T)
        pred = window_sums(torch.as_tensor(self.predicted_rewards(steps)), L).numpy()  # (n, N_c, W)
        observed = window_sums(torch.as_tensor(steps["rewards"] * steps["mask"]), L).numpy()  # (n, W)
        n_c, P = pred.shape[1], self.cfg.query_pairs
        pairs = rng.integers(pred.shape[-1], size=(n, P, 2))  # window starts of each side
        side = lambda k: np.broadcast_to(pairs[:, None, :, k], (n, n_c, P))  # noqa: E731
        prefers_1 = np.take_along_axis(pred, side(0), 2) > np.take_along_axis(pred, side(1), 2)  # (n, N_c, P)
        best_pair = berlekamp_choice(prefers_1, self.scores, self.E, q, K, self.table)
        rows = np.arange(n)
        chosen = pairs[rows, best_pair]  # (n, 2)
        truth = observed[rows, chosen[:, 0]] > observed[rows, chosen[:, 1]]
        answer = truth ^ (rng.random(n) < self.cfg.noise)
        self.scores += prefers_1[rows, :, best_pair] == answer[:, None]
        self.q = q + 1
        self.E = np.maximum(self.E, (self.q - self.scores).min(1))


@register
class ANOLE(ContextMethod):
    name, paper_name = "anole", "ANOLE"
    Config = ANOLEConfig
    encoder_trained_by_loss = False  # no transition encoder: the table is the context
    offline_contexts = False  # an offline trajectory gives no table row (the untrained encoder's is noise)
    defaults = dict(latent=5)
    no_result_families = {f: "tasks share one reward function: a preference carries no task information"
                          for f in SHARED_REWARD}

    def __init__(self, cfg, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        from tcmrl.envs import get_family

        self.n_train = len(get_family(cfg.family).train_tasks)
        self.mu = nn.Parameter(torch.randn(self.n_train, self.latent))
        self.log_sigma = nn.Parameter(torch.zeros(self.n_train, self.latent))
        self.phi = mlp(2 * obs_dim + act_dim, self.latent, self.cfg.phi_hidden, self.cfg.phi_layers)

    def embedding(self, task_rows, generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(z, mu, log sigma) of the training tasks at ``task_rows``: z = mu + sigma * eps."""
        rows = torch.as_tensor(task_rows, device=self.mu.device)
        mu, ls = self.mu[rows], self.log_sigma[rows]
        eps = torch.randn(mu.shape, generator=generator, device=mu.device)
        return mu + ls.exp() * eps, mu, ls

    def loss(self, batch: ContextBatch):
        cfg = self.cfg
        z, mu, ls = self.embedding(batch.task_rows, batch.generator)
        ctx, mask = batch.ctx, batch.mask.to(z.dtype)  # (B, J, T, .), (B, J, T)
        B, J, T = mask.shape
        L = min(cfg.fragment, T)
        phi = self.phi(torch.cat([ctx["obs"], ctx["act"], ctx["next_obs"]], -1))  # (B, J, T, d)
        r_hat = torch.tanh((phi * z[:, None, None, :]).sum(-1)) * mask
        pred, true = window_sums(r_hat, L), window_sums(ctx["ctx_rew"][..., 0] * mask, L)  # (B, J, W)
        # pref_pairs pairs of fragments per task: a random sequence and window start for each side
        seq = torch.as_tensor(batch.rng.integers(J, size=(2, B, cfg.pref_pairs)), device=z.device)
        start = torch.as_tensor(batch.rng.integers(T - L + 1, size=(2, B, cfg.pref_pairs)), device=z.device)
        b = torch.arange(B, device=z.device)[:, None]
        l_pref = preference_loss(pred[b, seq[0], start[0]], pred[b, seq[1], start[1]],
                                 true[b, seq[0], start[0]], true[b, seq[1], start[1]])
        l_kl = 0.5 * (mu ** 2 + (2 * ls).exp() - 2 * ls - 1).mean()
        return cfg.kl_weight * l_kl + cfg.pref_weight * l_pref, {"L_pref": l_pref.detach(), "L_kl": l_kl.detach()}

    def rl_context(self, batch: ContextBatch):
        """(E7) the tasks' sampled embeddings, trained by L_Q (a fresh sample: ``loss``'s graph is gone)."""
        return self.embedding(batch.task_rows, batch.generator)[0], True

    def test_strategy(self):
        return ANOLEStrategy(self)
