"""IDAQ (Wang et al., 2023): FOCAL's training, and a return-based choice of in-distribution contexts at
test time (BASELINES.md §6; IDAQ ``OMRLOnlineAdaptAlgorithm.collect_paths``, ``update_onlineadapt_max``).

Training: 10 * L_FOCAL^code(c_task), negatives only (task contexts, one per task), encoder 3x200 tanh.

Test strategy (vectorised over the tested tasks), within Algorithm 2's episode budget:
1. z_k of every training task from its offline data (``evaluation.train_task_contexts``).
2. Exploration episodes e < n_explore, deterministic, no random actions: of ``n_cand`` random training
   tasks, act with the z_k farthest (max over candidates of the min mean-squared distance) from the z's
   this task has used; the first pick is the first candidate. The score is the episode's return.
3. The context kept is the best-scoring episode's transitions (D: only that episode's, where the code
   can keep preceding consecutive improvements too).
4. Later episodes (e >= n_explore) act with the aggregate of the kept context; one that beats the best
   score is appended to it.
5. The evaluation episode acts with the context that produced the highest return so far (which may be
   a training task's z).
Fair mapping (default): n_explore = adapt_episodes. Variant ``native``: IDAQ's own 10 exploration
episodes (ant: 2), i.e. a larger test budget than the other methods.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tcmrl.evaluation import TestStrategy
from tcmrl.methods.base import ContextBatch, ContextMethod, register
from tcmrl.methods.focal import DistanceMetricConfig, dm_loss


@dataclass
class IDAQConfig(DistanceMetricConfig):
    n_cand: int = 5  # candidate training tasks per exploration episode
    n_explore: int = 0  # exploration episodes; 0 = every adaptation episode (the fair mapping)


def farthest_candidate(candidates: torch.Tensor, used: torch.Tensor | None) -> torch.Tensor:
    """Index (n,) of the candidate (n, k, z) whose min mean-squared distance to the used contexts (n, u, z)
    is largest; with none used yet, the first candidate."""
    n = candidates.shape[0]
    if used is None or used.shape[1] == 0:
        return torch.zeros(n, dtype=torch.long, device=candidates.device)
    d = ((candidates[:, :, None, :] - used[:, None, :, :]) ** 2).mean(-1)  # (n, k, u)
    return d.min(-1).values.argmax(-1)


class IDAQStrategy(TestStrategy):
    random_explore = False
    deterministic_adaptation = True
    needs_train_contexts = True

    def __init__(self, n_cand: int, n_explore: int):
        self.n_cand, self.n_explore = n_cand, n_explore

    def begin(self, view) -> None:
        super().begin(view)
        n, z = view.n, view.train_contexts.shape[-1]
        self.dev = dev = view.train_contexts.device
        self.used = torch.zeros(n, 0, z, device=dev)
        self.best = np.full(n, -np.inf)
        self.best_context = torch.zeros(n, z, device=dev)  # the context that produced the best return (the final one)
        # the kept transitions (mean)
        self.kept_sum, self.kept_count = torch.zeros(n, z, device=dev), torch.zeros(n, 1, device=dev)

    def acting_context(self, e: int) -> torch.Tensor:
        n_explore = self.n_explore or 10 ** 9
        if e < n_explore:
            Z = self.view.train_contexts
            cand = torch.as_tensor(self.view.rng.integers(len(Z), size=(self.view.n, self.n_cand)), device=self.dev)
            pick = Z[cand[torch.arange(self.view.n, device=self.dev), farthest_candidate(Z[cand], self.used)]]
            self.used = torch.cat([self.used, pick[:, None]], 1)
            return pick
        return self.kept_sum / self.kept_count.clamp(min=1)

    def end_episode(self, e: int, returns, episode_context, used, traj=None) -> None:
        # (the kept context is a mean of episode contexts, each episode weighing the same: episodes are
        # one horizon long except after an early termination)
        better_np = returns > self.best
        better = torch.as_tensor(better_np, device=self.dev)[:, None]
        if e < (self.n_explore or 10 ** 9):  # the kept context becomes this episode's alone
            self.kept_sum = torch.where(better, episode_context, self.kept_sum)
            self.kept_count = torch.where(better, torch.ones_like(self.kept_count), self.kept_count)
        else:  # a kept-context episode that beats the best is appended to the kept context
            self.kept_sum = torch.where(better, self.kept_sum + episode_context, self.kept_sum)
            self.kept_count = torch.where(better, self.kept_count + 1, self.kept_count)
        better = better[:, 0]
        self.best_context = torch.where(better[:, None], used, self.best_context)
        self.best = np.where(better_np, returns, self.best)

    def final_context(self, running: torch.Tensor) -> torch.Tensor:
        return self.best_context


_N_EXPLORE_NATIVE = {"ant-goal": 2}


@register
class IDAQ(ContextMethod):
    name, paper_name = "idaq", "IDAQ"
    Config = IDAQConfig
    defaults = dict(enc_hidden=200, enc_layers=3, enc_out="tanh", latent=20, w_dm=10.0, dm_form="code")
    family_defaults = {"sparse-point-robot": dict(n_cand=20),
                       "point-robot": dict(n_cand=20), "point-robot-wind": dict(n_cand=20),
                       "walker-rand-params": dict(latent=40)}
    variants = {"full": {}, "native": dict(adapt_episodes=10, n_explore=10)}
    test_time_variants = ("native",)  # n_explore, n_cand and the budget act at meta-test only

    def loss(self, batch: ContextBatch):
        l_dm = dm_loss(batch.c_task, torch.arange(batch.c_task.shape[0], device=batch.c_task.device), self.cfg)
        return self.cfg.w_dm * l_dm, {"L_Dm": l_dm.detach()}

    def test_strategy(self):
        native = _N_EXPLORE_NATIVE.get(self.train_cfg.family) if self.train_cfg.variant == "native" else None
        return IDAQStrategy(self.cfg.n_cand, native or self.cfg.n_explore)
