"""Meta-training (paper Algorithm 1): the shared backbone plus a method's context objectives.

One gradient step on a meta-batch of B distinct training tasks:
  1. sample 256 transitions per task (RL batch) and J context sequences per task;
  2. c^t = e(h^t) for every context transition; sequence contexts c_{i,j} and task context c_i are
     masked means (Eq. 1);
  3. the method's loss on the contexts (TCMRL: Eq. 2, 9, 15 and 20; FOCAL: Eq. 20);
  4. BRAC: the dual critic D takes ``dual_iters`` steps (rl/brac_sac.py); then the SAC losses with c_i detached;
  5. backward of the method loss (right after step 3, freeing the encoder's graph early), backward of
     the SAC losses, one Adam step for both; alpha (a plain step toward the target divergence, SPEC §7)
     and the V target follow.

``Trainer(cfg, run_dir).fit()`` writes ``config.json``, ``metrics.jsonl``/``.csv``, TensorBoard
under ``tb/``, and ``checkpoint.pt`` (atomic) every ``checkpoint_every`` steps; ``resume=True``
continues from the checkpoint with bit-identical results to an uninterrupted run.
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import resource
import time

import numpy as np
import torch
from tqdm.auto import tqdm

from tcmrl import evaluation
from tcmrl.config import TrainConfig, load_config
from tcmrl.data import TaskData, load
from tcmrl.envs import get_family
from tcmrl.errors import ConfigError
from tcmrl.files import ensure_dir
from tcmrl.loggers import make_loggers
from tcmrl.methods import ContextBatch, get_method
from tcmrl.nets import ContextEncoder, bf16_matmul_supported, matmul_precision
from tcmrl.optim import Adam
from tcmrl.rl import ActorCritic

CHECKPOINT = "checkpoint.pt"


def pin_mmap_threshold(mib: int) -> bool:
    """Pin glibc's mmap threshold at ``mib`` MiB for this process (returns whether it was set).

    By default glibc raises the threshold to the size of every large block freed (up to 32 MiB), after
    which freed activation buffers below that stay in the heap, and peak RSS runs ~0.15 GiB above the
    live tensors (peer-equivalent: 0.51-0.54 GiB RSS for a 0.36 GiB live peak). At 16 MiB the largest
    buffers go back to the OS when freed (peer-equivalent 0.49-0.50 GiB), but are page-faulted afresh
    each step (-12% to +6% speed in three A/B runs; docs/results.md), so it is opt-in. An explicit
    MALLOC_MMAP_THRESHOLD_ in the environment wins; other C libraries are left alone.
    """
    if mib <= 0 or "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(-3, mib << 20))  # -3 = M_MMAP_THRESHOLD


def peak_rss_gib() -> float:
    """This process's peak resident memory (Linux VmHWM). Not ``ru_maxrss``: Linux carries that over
    ``exec`` from the parent, so a subprocess of a large parent reports the parent's peak (measured)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2 ** 20  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20  # elsewhere: the best there is


def _write_json(path: str, obj) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1, sort_keys=True)
    os.replace(tmp, path)


def _check_batch_fits(cfg: TrainConfig, T: int, obs_dim: int, act_dim: int) -> None:
    """Refuse a meta-batch whose context pass cannot fit in memory, before allocating it: the encoder's
    inputs and activations (forward and backward) for B x J sequences of T transitions."""
    width = cfg.enc_hidden or cfg.hidden
    layers = cfg.enc_layers or cfg.n_hidden
    per_transition = 4 * (2 * (2 * obs_dim + act_dim + 1) + 3 * width * layers + 4 * cfg.latent)
    need = cfg.meta_batch * cfg.n_ctx_traj * T * per_transition
    try:
        avail = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return
    if need > 0.8 * avail:
        raise ConfigError(f"config: a meta-batch of {cfg.meta_batch} tasks x {cfg.n_ctx_traj} context sequences of "
                          f"{T} transitions needs ~{need / 2**30:.1f} GiB for the encoder alone, more than this "
                          f"machine's {avail / 2**30:.1f} GiB (lower 'K', 'ctx_concat', 'meta_batch' or 'n_ctx_traj')")


def _context_spread(c_seq: torch.Tensor) -> dict[str, float]:
    """Mean Euclidean distance of same-task and of different-task sequence contexts in the batch (B, J, z):
    a cheap watch on collapse (both near 0) or on contexts that ignore the task (equal)."""
    B, J, z = c_seq.shape
    d = torch.cdist(c_seq.reshape(B * J, z), c_seq.reshape(B * J, z))
    same = torch.arange(B).repeat_interleave(J)
    same = same[:, None] == same[None, :]
    off = ~torch.eye(B * J, dtype=torch.bool)
    intra = d[same & off].mean().item() if J > 1 else float("nan")
    return {"ctx_dist_intra": intra, "ctx_dist_inter": d[~same].mean().item() if B > 1 else float("nan")}


class Trainer:
    def __init__(self, cfg: TrainConfig, run_dir: str, resume: bool = False, dataset=None):
        self.cfg, self.run_dir = cfg, run_dir
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        pin_mmap_threshold(cfg.malloc_mmap_threshold_mib)
        if cfg.matmul_precision == "bf16" and not bf16_matmul_supported():
            raise ConfigError("config field 'matmul_precision' = 'bf16' needs a CPU with bf16 matmul units "
                              "(AMX or AVX512-BF16); this one has none")
        self.dataset = dataset if dataset is not None else load(cfg.data, family=cfg.family)
        ds = self.dataset
        self.family = get_family(cfg.family, seed=ds.split.get("seed", 0), split=ds.split.get("split", "random"))
        if self.family.test_tasks != ds.split.get("test_tasks"):
            raise ConfigError(f"{cfg.data}: the dataset's test split differs from family '{cfg.family}' "
                              "with its seed (dataset made by another tcmrl version?)")
        self.data = TaskData.from_dataset(ds, "train")
        if cfg.meta_batch > self.data.n_tasks:
            raise ConfigError(f"config field 'meta_batch' = {cfg.meta_batch} exceeds the "
                              f"{self.data.n_tasks} training tasks")
        H = ds.horizon
        self.seq_len = cfg.ctx_len or H
        need = get_method(cfg.method).min_sequence_length(cfg)
        self.concat = 1 if cfg.ctx_len else (cfg.ctx_concat or max(1, math.ceil(need / H)))
        if need > self.seq_len * self.concat:
            raise ConfigError(f"config field 'K' = {cfg.K} exceeds the context sequence length "
                              f"{self.seq_len * self.concat}")
        _check_batch_fits(cfg, self.seq_len * self.concat, ds.obs_dim, ds.act_dim)
        obs_dim, act_dim = ds.obs_dim, ds.act_dim
        with torch.random.fork_rng(devices=[]):  # initial weights depend on the seed only
            torch.manual_seed(cfg.seed)
            self.encoder = ContextEncoder.from_config(cfg, obs_dim, act_dim)
            self.ac = ActorCritic(obs_dim, act_dim, cfg.latent, cfg.hidden, cfg.n_hidden, cfg.alpha_init)
            self.method = get_method(cfg.method)(cfg, obs_dim, act_dim)
        # fused Adam: one kernel per optimiser step instead of ~8 small ops per parameter tensor (~10% of a
        # point-robot step on 2 cores, measured), and none of torch.optim's import cost (tcmrl/optim.py)
        self.opt = Adam([*self.encoder.parameters(), *self.method.parameters(), *self.ac.rl_parameters()], cfg.lr)
        self.opt_dual = Adam(self.ac.dual.parameters(), cfg.dual_lr)
        self.opt_alpha = Adam([self.ac.alpha], cfg.alpha_lr)
        self.rng = np.random.default_rng(cfg.seed)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.step = 0
        self.train_time = 0.0
        ensure_dir(run_dir, "run directory")
        cfg_path = os.path.join(run_dir, "config.json")
        if resume:
            if not os.path.exists(os.path.join(run_dir, CHECKPOINT)):
                raise ConfigError(f"{run_dir}: nothing to resume (no {CHECKPOINT})")
            saved = load_config(cfg_path)
            if saved != cfg:
                diff = sorted(k for k in vars(cfg) if getattr(cfg, k) != getattr(saved, k) and k != "steps")
                if diff:
                    raise ConfigError(f"{cfg_path}: --resume with a different config (fields {diff})")
            self.load_checkpoint()
        elif os.path.exists(os.path.join(run_dir, CHECKPOINT)):
            raise ConfigError(f"{run_dir}: holds a run already; use --resume or another --out")
        with open(cfg_path + ".tmp", "w") as fh:
            fh.write(cfg.to_json())
        os.replace(cfg_path + ".tmp", cfg_path)

    # -- one gradient step ------------------------------------------------------------------------
    def sample(self):
        cfg, B = self.cfg, self.cfg.meta_batch
        rows = self.rng.choice(self.data.n_tasks, B, replace=False)
        rl = self.data.sample_transitions(rows, cfg.rl_batch, self.rng)
        w = self.data.sample_windows(rows, cfg.n_ctx_traj * self.concat, cfg.ctx_len or None, self.rng)
        T = self.seq_len * self.concat  # chain `concat` trajectories into one context sequence
        ctx = {k: v.reshape(B, cfg.n_ctx_traj, T, *v.shape[3:]) for k, v in w.items()}
        return rl, ctx

    def train_step(self) -> dict[str, float]:
        with matmul_precision(self.cfg.matmul_precision):
            return self._train_step()

    def _train_step(self) -> dict[str, float]:
        cfg = self.cfg
        rl, ctx = self.sample()
        mask = ctx.pop("mask")
        c_t = self.encoder(ctx["obs"], ctx["act"], ctx["ctx_rew"], ctx["next_obs"])  # (B, J, T, z)
        c_seq = ContextEncoder.aggregate(c_t, mask, 2)
        c_task = ContextEncoder.aggregate(c_t, mask, (1, 2))
        method_loss, logs = self.method.loss(ContextBatch(c_t, mask, c_seq, ctx, rl, self.rng, self.gen))
        logs.update(_context_spread(c_seq.detach()))
        # The method's losses and the RL losses train disjoint parameters, so backpropagating the method's
        # loss now gives the same gradients as one backward of the sum, and frees the encoder's graph
        # before the RL graph is built (lower peak memory).
        self.opt.zero_grad(set_to_none=True)
        method_loss.backward()

        B, n = rl["obs"].shape[:2]
        c_rl = c_task.detach()[:, None, :].expand(B, n, c_task.shape[-1])  # the RL losses never train e
        flat = lambda x: x.reshape(B * n, -1)  # noqa: E731
        sc, sc2 = flat(torch.cat([rl["obs"], c_rl], -1)), flat(torch.cat([rl["next_obs"], c_rl], -1))
        a, r, term = flat(rl["act"]), rl["rew"].reshape(-1), rl["term"].reshape(-1)

        div = pi_out = None
        if cfg.brac or cfg.train_dual_without_brac:
            a_shared = None
            if not cfg.dual_fresh_samples:  # one policy sample serves D and the actor loss (sessions 1-3)
                pi_out = self.ac.pi(sc, generator=self.gen)
                a_shared = pi_out[0].detach()
            div = self.ac.update_dual(sc, a, cfg, self.opt_dual, self.gen, a_pi=a_shared)
            logs["divergence"] = div.item()

        rl_loss, rl_logs = self.ac.losses(sc, a, r, sc2, term, cfg, cfg.brac, self.gen, pi_out)
        rl_loss.backward()
        self.opt.step()
        if cfg.brac:  # alpha rises when the divergence exceeds its target
            # "kl": D̂ at the actor's own sample, after D's steps (CSRO); "kl-exp": the dual loop's last D̂
            self.ac.adapt_alpha(rl_logs.get("divergence_pi", div), cfg, self.opt_alpha)
            logs["alpha"] = self.ac.alpha_used(cfg).item()
        self.ac.update_targets(cfg.tau)
        logs.update(rl_logs, loss_context=method_loss.item())
        return logs

    # -- checkpoints ----------------------------------------------------------------------------
    def state(self) -> dict:
        return {"step": self.step, "train_time": self.train_time, "encoder": self.encoder.state_dict(),
                "ac": self.ac.state_dict(), "method": self.method.state_dict(), "opt": self.opt.state_dict(),
                "opt_dual": self.opt_dual.state_dict(), "opt_alpha": self.opt_alpha.state_dict(),
                "rng": json.dumps(self.rng.bit_generator.state), "gen": self.gen.get_state()}

    def save_checkpoint(self) -> None:
        path = os.path.join(self.run_dir, CHECKPOINT)
        tmp = f"{path}.tmp-{os.getpid()}"
        torch.save(self.state(), tmp)
        os.replace(tmp, path)

    def load_checkpoint(self) -> None:
        path = os.path.join(self.run_dir, CHECKPOINT)
        try:
            st = torch.load(path, weights_only=True)
            self.encoder.load_state_dict(st["encoder"])
            self.ac.load_state_dict(st["ac"])
            self.method.load_state_dict(st["method"])
            self.opt.load_state_dict(st["opt"])
            self.opt_dual.load_state_dict(st["opt_dual"])
            self.opt_alpha.load_state_dict(st["opt_alpha"])
            self.rng.bit_generator.state = json.loads(st["rng"])
            self.gen.set_state(st["gen"])
        except Exception as e:
            raise ConfigError(f"{path}: cannot load checkpoint ({type(e).__name__}: {e})") from None
        self.step, self.train_time = int(st["step"]), float(st["train_time"])

    # -- the loop ---------------------------------------------------------------------------------
    def evaluate(self, split: str = "test", seed: int = 0) -> dict:
        ids = self.family.test_tasks if split == "test" else self.family.train_tasks
        with matmul_precision(self.cfg.matmul_precision):
            return evaluation.meta_test(self.encoder, self.ac, self.family, ids, self.cfg.adapt_episodes,
                                        self.cfg.explore_steps, seed=seed)

    def fit(self, stop_at: int | None = None, progress: bool = True) -> dict:
        """Train until ``cfg.steps`` (or ``stop_at``, to simulate an interruption in tests)."""
        cfg = self.cfg
        end = min(cfg.steps, stop_at) if stop_at is not None else cfg.steps
        log = make_loggers(self.run_dir, purge_after=self.step)
        bar = tqdm(total=cfg.steps, initial=self.step, desc=f"train {cfg.method}/{cfg.family}", unit="step",
                   disable=not progress, dynamic_ncols=True)
        acc: dict[str, list] = {}
        t_last, s_last = time.perf_counter(), self.step
        try:
            while self.step < end:
                t0 = time.perf_counter()
                logs = self.train_step()
                self.train_time += time.perf_counter() - t0
                self.step += 1
                bar.update(1)
                for k, v in logs.items():
                    acc.setdefault(k, []).append(v)
                if self.step % cfg.log_every == 0 or self.step == end:
                    now = time.perf_counter()
                    means = {k: float(np.mean(v)) for k, v in acc.items()}
                    means["steps_per_s"] = (self.step - s_last) / max(now - t_last, 1e-9)
                    t_last, s_last, acc = now, self.step, {}
                    log.log(self.step, means)
                    bar.set_postfix({k: f"{means[k]:.3g}" for k in ("steps_per_s", "loss_q", "loss_context")})
                if cfg.eval_every and self.step % cfg.eval_every == 0:
                    res = self.evaluate("test", seed=self.step)
                    log.log(self.step, {"eval/return_ood": float(res["final_return"].mean())})
                if self.step % cfg.checkpoint_every == 0 or self.step == end:
                    self.save_checkpoint()
        finally:
            bar.close()
            log.close()
        summary = {"step": self.step, "train_time_s": self.train_time,
                   "steps_per_s": self.step / max(self.train_time, 1e-9),
                   "peak_rss_gib_this_process": peak_rss_gib(),
                   "torch_threads": torch.get_num_threads()}
        _write_json(os.path.join(self.run_dir, "train_summary.json"), summary)
        return summary


def train(cfg: TrainConfig, run_dir: str, resume: bool = False, progress: bool = True) -> dict:
    return Trainer(cfg, run_dir, resume=resume).fit(progress=progress)
