"""GENTLE (Zhou et al., 2024): a task auto-encoder whose context sets are mostly transitions relabelled by
learned dynamics, with the current policy's actions and those of other tasks (BASELINES.md §5; GENTLE
``rlkit/torch/algo/gentle.py``, ``pretrain_dynamics.py``, ``rlkit/torch/networks.py::EnsembleDynamicsModel``).

Pretraining (E4): one ``n_members``-member ensemble per training task, (s, a) -> (r, Δs), s' = s + Δs, Swish,
``dyn_layers`` x ``dyn_hidden`` (0 = the family's net size n, as the source's ``hidden_size=net_size``: 64 on
the point robots, 256 elsewhere), per-layer L2 decay [2.5e-5, 5e-5, 7.5e-5, 7.5e-5]; MSE summed over members,
bootstrap indices per member, Adam 1e-3, batch 256, a holdout of 20% (at most 1000) per task; each task's
ensemble stops on its own (MBPO's rule, ``track_best``) once none of its members has improved its holdout MSE
by > 1% for ``dyn_patience`` epochs, each member keeping its best weights; pretraining ends when every task has
stopped (or at ``dyn_max_epochs``). All tasks' ensembles train as one batched ensemble, the stopped ones left out
of the batch (a member's Adam update depends on its own gradients only, so the others' training is as if each
task's ran alone). (D: always (r, Δs)
with 3 hidden layers, since the library's context holds s'; no observation normalisation.)

Relabel pool (E5 ``before_step``), rebuilt every ``refresh_every`` steps: for each training task k, ``pool_per_task``
real transitions, c_k = the encoder mean over them, ã = π̄(s, c_k) (the backbone's deterministic (target) policy),
(r̃, s̃') = the mean of task k's members at (s, ã), into pool_k; and for ``n_aug`` distinct other tasks j, task j's
members relabel the same (s, ã) into pool_j (negative-task augmentation).

Context sets (E5 ``prepare_context``): per task ``ctx_size`` transitions, ``ctx_size - int(ctx_size * real_ratio)``
(13 of 256) real ones from the sampled trajectories and the rest uniform from the task's pool.

Loss: L_GENTLE = w_rec * mean (Dec(s, a, c̄) - (r, s'))^2 over the same set, c̄ its mean context (encoder 3 x n
tanh, decoder 3 x n, one Adam at 3e-4: the main optimiser). No contrastive or metric term.
Backbone: the shared BRAC-SAC by default (rule 1); variant ``faithful``: TD3+BC (``rl/td3bc.py``, E9).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tcmrl.context import encode
from tcmrl.methods.base import ContextBatch, ContextMethod, TrainView, register
from tcmrl.nets import mlp
from tcmrl.optim import Adam

FIELDS = ("obs", "act", "ctx_rew", "next_obs")  # a context transition
DECAY = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5)  # per-layer L2 weight decay of the dynamics (the last for deeper layers)


@dataclass
class GENTLEConfig:
    w_rec: float = 10.0
    ctx_size: int = 256  # transitions per task's context set
    real_ratio: float = 0.95  # real transitions = ctx_size - int(ctx_size * real_ratio)
    n_aug: int = 3  # other tasks that relabel each task's (s, ã)
    refresh_every: int = 400
    pool_per_task: int = 2560
    dec_hidden: int = 0  # 0 = the encoder's width
    n_members: int = 7
    dyn_hidden: int = 0  # 0 = the encoder's width n (pretrain_dynamics.py: hidden_size=net_size)
    dyn_layers: int = 3
    dyn_lr: float = 1e-3
    dyn_batch: int = 256
    dyn_holdout: float = 0.2
    dyn_holdout_max: int = 1000
    dyn_patience: int = 5
    dyn_max_epochs: int = 200

    def check(self) -> None:
        from tcmrl.errors import ConfigError

        for k in ("ctx_size", "refresh_every", "pool_per_task", "n_members", "dyn_layers", "dyn_batch",
                  "dyn_patience", "dyn_max_epochs"):
            if getattr(self, k) < 1:
                raise ConfigError(f"config field '{k}' must be >= 1, got {getattr(self, k)}")
        if self.dec_hidden < 0 or self.dyn_hidden < 0:
            raise ConfigError("config fields 'dec_hidden' and 'dyn_hidden' must be >= 0 (0 = the encoder's width)")
        if not 0 <= self.real_ratio <= 1 or not 0 < self.dyn_holdout < 1:
            raise ConfigError("config fields 'real_ratio' must be in [0, 1] and 'dyn_holdout' in (0, 1)")


class DynamicsEnsemble(nn.Module):
    """n_tasks x n_members MLPs (s, a) -> (r, Δs) with Swish, run as one batched matmul per layer."""

    def __init__(self, n_tasks: int, n_members: int, obs_dim: int, act_dim: int, hidden: int, layers: int):
        super().__init__()
        self.n_tasks, self.n_members, self.obs_dim = n_tasks, n_members, obs_dim
        dims = [obs_dim + act_dim] + [hidden] * layers + [1 + obs_dim]
        E = n_tasks * n_members
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, o in zip(dims[:-1], dims[1:]):
            bound = 1.0 / np.sqrt(i)
            self.weights.append(nn.Parameter(torch.empty(E, i, o).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(E, 1, o).uniform_(-bound, bound)))

    def forward(self, x: torch.Tensor, tasks=None) -> torch.Tensor:
        """x (E', N, s + a) -> (E', N, 1 + s): member rows ``tasks`` (E',) of the flat (task, member) table
        (default all, in order)."""
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            if tasks is not None:
                w, b = w[tasks], b[tasks]
            x = torch.baddbmm(b, x, w)
            if k < len(self.weights) - 1:
                x = F.silu(x)
        return x

    def decay(self) -> torch.Tensor:
        return sum(0.5 * DECAY[min(k, len(DECAY) - 1)] * (w ** 2).sum() for k, w in enumerate(self.weights))

    @torch.no_grad()
    def relabel(self, task: np.ndarray, s: torch.Tensor, a: torch.Tensor, chunk: int = 8) -> tuple[torch.Tensor, ...]:
        """(r̃, s̃'): the mean over ``task``'s members (task (P,), s (P, N, obs), a (P, N, act)), in chunks of tasks."""
        M, out = self.n_members, []
        for i in range(0, len(task), chunk):
            t = torch.as_tensor(task[i:i + chunk], device=s.device)
            rows = (t[:, None] * M + torch.arange(M, device=s.device)).reshape(-1)
            x = torch.cat([s[i:i + chunk], a[i:i + chunk]], -1)
            y = self(x.repeat_interleave(M, 0), rows).reshape(len(t), M, *x.shape[1:2], -1).mean(1)
            out.append(y)
        y = torch.cat(out, 0)
        return y[..., :1], s + y[..., 1:]


def tasks_stopped(since: torch.Tensor, n_members: int, patience: int) -> torch.Tensor:
    """(n_tasks,) bool: a task's ensemble has stopped when none of its members improved for ``patience`` epochs
    (its epochs without an improving member = the least of its members' counters)."""
    return (since.view(-1, n_members) >= patience).all(1)


def track_best(hold_mse: torch.Tensor, best: torch.Tensor, since: torch.Tensor, n_members: int,
               patience: int) -> torch.Tensor:
    """One epoch of the per-task early stopping, in place on ``best`` / ``since`` (E = n_tasks x n_members):
    a member of a task still training improves when its holdout MSE is below 99% of its best so far; its
    counter of epochs since then resets or grows. A stopped task is frozen: its members' bests never change
    again. Returns ``better`` (E,): the members whose best weights are to be taken from this epoch."""
    frozen = tasks_stopped(since, n_members, patience).repeat_interleave(n_members)
    better = (hold_mse < best * 0.99) & ~frozen
    best.copy_(torch.where(better, hold_mse, best))
    since.copy_(torch.where(better, torch.zeros_like(since), since + 1))
    return better


def other_tasks(n: int, n_aug: int, rng: np.random.Generator) -> np.ndarray:
    """(n, n_aug): for each task, ``n_aug`` distinct other tasks (offsets 1..n-1 from it: never itself)."""
    return (np.arange(n)[:, None] + 1 + np.argsort(rng.random((n, n - 1)), 1)[:, :n_aug]) % n


@register
class GENTLE(ContextMethod):
    name, paper_name = "gentle", "GENTLE"
    Config = GENTLEConfig
    defaults = dict(enc_out="tanh", enc_layers=3, enc_hidden=64, latent=5)
    family_defaults = {"cheetah-vel": dict(enc_hidden=256), "hopper-rand-params": dict(latent=10, enc_hidden=256),
                       "walker-rand-params": dict(latent=10, enc_hidden=256), "ant-goal": dict(enc_hidden=256),
                       "humanoid-dir": dict(latent=10, enc_hidden=256)}
    variants = {"full": {}, "faithful": dict(backbone="td3bc")}

    def __init__(self, cfg, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        from tcmrl.envs import get_family

        m = self.cfg
        self.n_train = len(get_family(cfg.family).train_tasks)
        n = cfg.enc_hidden or cfg.hidden  # the source's net_size
        self.dec = mlp(obs_dim + act_dim + self.latent, 1 + obs_dim, m.dec_hidden or n, 3)
        self.dynamics = DynamicsEnsemble(self.n_train, m.n_members, obs_dim, act_dim, m.dyn_hidden or n, m.dyn_layers)
        self.register_buffer("dyn_epoch", torch.zeros((), dtype=torch.long))
        self.register_buffer("dyn_done", torch.zeros((), dtype=torch.bool))
        self.register_buffer("dyn_best", torch.full((self.n_train * m.n_members,), float("inf")))
        self.register_buffer("dyn_since", torch.zeros(self.n_train * m.n_members, dtype=torch.long))
        self.pool: dict | None = None  # {field: (n_total, dim)}, rows grouped by task; ``pool_start``/``pool_count``
        self._dyn_opt, self._best_weights = None, None  # the pretraining's optimiser and each member's best weights
        self._pending: dict = {}  # their checkpointed state, until pretraining resumes

    def private_parameters(self):
        return list(self.dynamics.parameters())

    # -- E4: the dynamics ensembles --------------------------------------------------------------------
    def needs_pretraining(self) -> bool:
        return not bool(self.dyn_done)

    def pretrain_steps(self) -> int:
        return int(self.dyn_epoch)

    def _splits(self, data) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Holdout and bootstrap indices, from a generator of the run's seed alone (a resume redraws them)."""
        m, M = self.cfg, self.cfg.n_members
        g = np.random.default_rng([self.train_cfg.seed, 5])
        idx, counts = data.valid_indices()
        n, width = idx.shape
        key = g.random((n, width)) + (np.arange(width)[None] >= counts[:, None])  # padding sorts last
        idx = np.take_along_axis(idx, np.argsort(key, 1), 1)
        n_hold = np.minimum((counts * m.dyn_holdout).astype(np.int64), m.dyn_holdout_max).clip(min=1)
        n_fit = (counts - n_hold).clip(min=1)
        hold = np.take_along_axis(idx, np.minimum(np.arange(n_hold.max())[None], n_hold[:, None] - 1), 1)
        boot_size = int(n_fit.max())
        pick = (g.random((n, M, boot_size)) * n_fit[:, None, None]).astype(np.int64) + n_hold[:, None, None]
        boot = np.take_along_axis(np.broadcast_to(idx[:, None], (n, M, width)), pick, 2)  # (n, M, boot)
        return hold, n_hold, boot, n_fit

    def _xy(self, data, flat_idx) -> tuple[torch.Tensor, torch.Tensor]:
        t = data.gather(flat_idx)
        return torch.cat([t["obs"], t["act"]], -1), torch.cat([t["ctx_rew"], t["next_obs"] - t["obs"]], -1)

    def pretrain(self, view: TrainView) -> None:
        from tcmrl.progress import progress_bar

        m, data, M = self.cfg, view.data, self.cfg.n_members
        dyn = self.dynamics
        if self._dyn_opt is None:
            self._dyn_opt = Adam(list(dyn.parameters()), m.dyn_lr)
            if self._pending.get("opt"):
                self._dyn_opt.load_state_dict(self._pending["opt"])
            self._best_weights = self._pending.get("best") or [p.detach().clone() for p in dyn.parameters()]
        hold, n_hold, boot, n_fit = self._splits(data)
        n = hold.shape[0]
        hx, hy = self._xy(data, hold)  # (n, H, .)
        hmask = torch.as_tensor(np.arange(hold.shape[1])[None] < n_hold[:, None], device=hx.device).float()
        bar = progress_bar(total=m.dyn_max_epochs, initial=int(self.dyn_epoch), desc="pretrain gentle dynamics",
                           unit="epoch", disable=not view.progress)
        try:
            while not bool(self.dyn_done):
                e = int(self.dyn_epoch)
                order = np.argsort(np.random.default_rng([self.train_cfg.seed, 6, e]).random(boot.shape), 2)
                shuffled = np.take_along_axis(boot, order, 2)
                live = np.flatnonzero(~tasks_stopped(self.dyn_since, M, m.dyn_patience).cpu().numpy())
                rows = None if len(live) == n else torch.as_tensor(
                    (live[:, None] * M + np.arange(M)).reshape(-1), device=hx.device)
                for b in range(0, boot.shape[2], m.dyn_batch):  # one epoch over the largest bootstrap set
                    x, y = self._xy(data, shuffled[live, :, b:b + m.dyn_batch].reshape(len(live) * M, -1))
                    pred = dyn(x, rows)  # the stopped tasks' members are left out (their bests are final)
                    loss = ((pred - y) ** 2).mean((1, 2)).sum() + dyn.decay()
                    self._dyn_opt.zero_grad(set_to_none=True)
                    loss.backward()
                    self._dyn_opt.step()
                with torch.no_grad():  # holdout MSE of every member on its task's holdout
                    pred = dyn(hx.repeat_interleave(M, 0))
                    err = ((pred - hy.repeat_interleave(M, 0)) ** 2).mean(-1)
                    w = hmask.repeat_interleave(M, 0)
                    hold_mse = (err * w).sum(1) / w.sum(1)
                    better = track_best(hold_mse, self.dyn_best, self.dyn_since, M, m.dyn_patience)
                    for p, best in zip(dyn.parameters(), self._best_weights):
                        best.copy_(torch.where(better.view(-1, 1, 1), p, best))
                self.dyn_epoch += 1
                bar.update(1)
                stopped = tasks_stopped(self.dyn_since, M, m.dyn_patience)
                live_rows = rows if rows is not None else slice(None)
                view.log(int(self.dyn_epoch), {"pretrain/dynamics_holdout_mse": float(hold_mse[live_rows].mean()),
                                               "pretrain/dynamics_best_holdout_mse": float(self.dyn_best.mean()),
                                               "pretrain/dynamics_fit_loss": float(loss.detach()) / (len(live) * M),
                                               "pretrain/dynamics_tasks_training": len(live)})
                if bool(stopped.all()) or int(self.dyn_epoch) >= m.dyn_max_epochs:
                    with torch.no_grad():  # every member keeps its best weights
                        for p, best in zip(dyn.parameters(), self._best_weights):
                            p.copy_(best)
                    self.dyn_done.fill_(True)
                view.checkpoint()
        finally:
            bar.close()

    # -- E5: the relabel pool and the mixed context sets ------------------------------------------------
    @torch.no_grad()
    def refresh_pool(self, view: TrainView) -> None:
        m, data, rng = self.cfg, view.data, view.rng
        n, N = data.n_tasks, m.pool_per_task
        t = data.sample_transitions(np.arange(n), N, rng)  # (n, N, .) real transitions of every task
        c = encode(view.encoder, t).mean(1)  # c_k: the encoder mean over them
        s = t["obs"]
        a = view.act(s, c[:, None, :].expand(n, N, c.shape[-1]), True)
        others = other_tasks(n, m.n_aug, rng)
        giver = np.concatenate([np.arange(n), np.repeat(np.arange(n), others.shape[1])])  # whose (s, ã)
        taker = np.concatenate([np.arange(n), others.reshape(-1)])  # whose ensemble relabels, whose pool
        g = torch.as_tensor(giver, device=s.device)
        r, s2 = self.dynamics.relabel(taker, s[g], a[g])
        order = torch.as_tensor(np.argsort(taker, kind="stable"), device=s.device)
        counts = np.bincount(taker, minlength=n) * N
        cat = lambda x: x[order].reshape(-1, x.shape[-1])  # noqa: E731  (rows grouped by taking task)
        self.pool = {"obs": cat(s[g]), "act": cat(a[g]), "ctx_rew": cat(r), "next_obs": cat(s2)}
        self.pool_count = counts
        self.pool_start = np.concatenate([[0], np.cumsum(counts)[:-1]])

    def before_step(self, step: int, view: TrainView) -> None:
        if self.pool is None or step % self.cfg.refresh_every == 0:
            self.refresh_pool(view)

    def n_real(self) -> int:
        return self.cfg.ctx_size - int(self.cfg.ctx_size * self.cfg.real_ratio)

    def prepare_context(self, ctx: dict, task_rows, rng) -> dict:
        """Per task one set of ``ctx_size`` transitions: ``n_real`` of the sampled trajectories' valid steps and
        the rest uniform from the task's pool (all real where no pool exists yet): fields (B, 1, ctx_size, .)."""
        B = ctx["mask"].shape[0]
        dev = ctx["obs"].device
        flat = {k: ctx[k].reshape(B, -1, ctx[k].shape[-1]) for k in FIELDS}
        width = flat["obs"].shape[1]
        n_real = self.cfg.ctx_size if self.pool is None else self.n_real()
        # n_real of the valid steps, uniformly (random keys, padding sorted last; wrapped if there are fewer)
        keys = torch.as_tensor(rng.random((B, width)), device=dev) + (~ctx["mask"].reshape(B, -1)).double()
        pick_t = torch.argsort(keys, 1)[:, torch.arange(n_real, device=dev) % width]
        out = {k: torch.take_along_dim(v, pick_t[..., None], 1) for k, v in flat.items()}
        if self.pool is not None:
            rows = np.asarray(task_rows)
            u = rng.random((B, self.cfg.ctx_size - n_real))
            j = self.pool_start[rows][:, None] + (u * self.pool_count[rows][:, None]).astype(np.int64)
            j_t = torch.as_tensor(j, device=dev)
            out = {k: torch.cat([v, self.pool[k][j_t]], 1) for k, v in out.items()}
        out = {k: v[:, None] for k, v in out.items()}
        out["mask"] = torch.ones(B, 1, self.cfg.ctx_size, dtype=torch.bool, device=dev)
        return out

    # -- the loss ---------------------------------------------------------------------------------
    def loss(self, batch: ContextBatch):
        ctx = batch.ctx
        c = batch.c_task[:, None, None, :].expand(*ctx["obs"].shape[:3], batch.c_task.shape[-1])
        x_hat = self.dec(torch.cat([ctx["obs"], ctx["act"], c], -1))
        x = torch.cat([ctx["ctx_rew"], ctx["next_obs"]], -1)
        l_rec = ((x_hat - x) ** 2).mean()
        return self.cfg.w_rec * l_rec, {"L_rec": l_rec.detach()}

    # -- E6: the pool and the pretraining optimiser in the checkpoint ---------------------------------------
    def extra_state(self) -> dict:
        st = {}
        if self.pool is not None:
            st["pool"] = {k: v.cpu() for k, v in self.pool.items()}
            st["pool_count"] = torch.as_tensor(self.pool_count)
        if not bool(self.dyn_done) and self._dyn_opt is not None:
            st["dyn_opt"] = self._dyn_opt.state_dict()
            st["dyn_best_weights"] = [w.cpu() for w in self._best_weights]
        return st

    def load_extra_state(self, state: dict) -> None:
        dev = self.dyn_best.device
        if "pool" in state:
            self.pool = {k: v.to(dev) for k, v in state["pool"].items()}
            self.pool_count = state["pool_count"].cpu().numpy()
            self.pool_start = np.concatenate([[0], np.cumsum(self.pool_count)[:-1]])
        self._pending = {"opt": state.get("dyn_opt"),
                         "best": [w.to(dev) for w in state["dyn_best_weights"]] if "dyn_best_weights" in state
                         else None}
        self._dyn_opt = None
