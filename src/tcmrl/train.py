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

from tcmrl import evaluation
from tcmrl.agent import CHECKPOINT, SPLIT, Agent, check_same_data, read_checkpoint, write_run_info
from tcmrl.config import RUNTIME_FIELDS, TrainConfig, check_new, load_config
from tcmrl.context import infer
from tcmrl.data import TaskData, load
from tcmrl.device import make_generator, resolve_device
from tcmrl.envs import get_family
from tcmrl.errors import ConfigError
from tcmrl.files import RunLock, atomic_open, atomic_path, ensure_dir, write_json
from tcmrl.loggers import JsonlLogger, Loggers, TensorBoardLogger, make_loggers
from tcmrl.methods import ContextBatch, TrainView, get_method
from tcmrl.nets import effective_matmul_precision, matmul_precision
from tcmrl.optim import Adam
from tcmrl.progress import progress_bar
from tcmrl.rl import BACKBONES

__all__ = ["CHECKPOINT", "Trainer", "train", "train_and_evaluate"]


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


def _check_batch_fits(cfg: TrainConfig, T: int, obs_dim: int, act_dim: int, device=None) -> None:
    """Refuse a meta-batch whose context pass cannot fit in memory, before allocating it: the encoder's
    inputs and activations (forward and backward) for B x J sequences of T transitions."""
    width = cfg.enc_hidden or cfg.hidden  # (the method's own modules are left out: a lower bound)
    layers = cfg.enc_layers or cfg.n_hidden
    per_transition = 4 * (2 * (2 * obs_dim + act_dim + 1) + 3 * width * layers + 4 * cfg.latent)
    need = cfg.meta_batch * cfg.n_ctx_traj * T * per_transition
    try:
        if device is not None and device.type == "cuda":
            avail = torch.cuda.get_device_properties(device).total_memory
        else:
            avail = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return
    # the networks: ~10 MLPs of n_hidden layers (policy, Q ensemble, V, V target, D, the encoder, a method's
    # estimators), each weight with its gradient and two Adam moments (16 bytes)
    width = max(cfg.hidden, cfg.enc_hidden)
    weights = 10 * (max(cfg.n_hidden, cfg.enc_layers, 1) * width * width + width * (2 * obs_dim + act_dim + cfg.latent))
    if 16 * weights > 0.8 * avail:
        raise ConfigError(f"config: networks of width {width} and {max(cfg.n_hidden, cfg.enc_layers)} layers need "
                          f"~{16 * weights / 2**30:.0f} GiB, more than this machine's {avail / 2**30:.1f} GiB "
                          "(lower 'hidden' / 'enc_hidden' or 'n_hidden')")
    if need > 0.8 * avail:
        raise ConfigError(f"config: a meta-batch of {cfg.meta_batch} tasks x {cfg.n_ctx_traj} context sequences of "
                          f"{T} transitions needs ~{need / 2**30:.1f} GiB for the encoder alone, more than this "
                          f"machine's {avail / 2**30:.1f} GiB (lower 'K', 'ctx_concat', 'meta_batch' or 'n_ctx_traj')")


def _context_spread(c_seq: torch.Tensor, bounded: bool = False) -> dict[str, torch.Tensor]:
    """Mean Euclidean distance of same-task and of different-task sequence contexts in the batch (B, J, z):
    a cheap watch on collapse (both near 0) or on contexts that ignore the task (equal). ``bounded`` (a tanh
    encoder): also ``ctx_saturated_dims``, the latent units beyond ±0.99 with one sign in every context of the
    batch: a unit there carries no task information and its gradient through tanh is ~0, so it seldom comes
    back (Ant-Goal TCMRL: all 20 for 2,100 steps, then 17 for good; docs/results.md session 26)."""
    B, J, z = c_seq.shape
    d = torch.cdist(c_seq.reshape(B * J, z), c_seq.reshape(B * J, z))
    same = torch.arange(B, device=c_seq.device).repeat_interleave(J)
    same = same[:, None] == same[None, :]
    off = ~torch.eye(B * J, dtype=torch.bool, device=c_seq.device)
    # a masked sum over a known count, not d[mask].mean(): boolean indexing waits on the device for the count
    out = {}
    if J > 1:  # (one sequence per task, as GENTLE's context sets: no same-task pair)
        out["ctx_dist_intra"] = (d * (same & off)).sum() / (B * J * (J - 1))
    if B > 1:
        out["ctx_dist_inter"] = (d * ~same).sum() / (B * J * (B - 1) * J)
    if bounded:
        flat = c_seq.reshape(B * J, z)
        out["ctx_saturated_dims"] = ((flat > 0.99).all(0) | (flat < -0.99).all(0)).sum().float()
    return out


def _device_of(values) -> torch.device | None:
    return next((v.device for v in values if isinstance(v, torch.Tensor)), None)


def host_values(logs: dict) -> dict[str, float]:
    """Logged values (0-dim tensors or numbers) as floats, read back from the device in one copy."""
    if not logs:
        return {}
    dev = _device_of(logs.values())
    vals = torch.stack([torch.as_tensor(v, dtype=torch.float64, device=dev).reshape(()) for v in logs.values()])
    return dict(zip(logs, vals.tolist()))


def mean_values(acc: dict[str, list]) -> dict[str, float]:
    """The mean of each metric over the steps since the last log (in float64), in one device-to-host copy."""
    return host_values({k: torch.stack([torch.as_tensor(x, dtype=torch.float64, device=_device_of(v)).reshape(())
                                        for x in v]).mean() for k, v in acc.items()})


class Trainer:
    """Algorithm 1 over the parts it is given: the dataset (read from ``cfg.data`` if not given) and the
    agent (``Agent.build`` if not given); the backbone's update is ``rl.BACKBONES[cfg.backbone]``
    (``rl.BRACSAC``), the method's losses its ``loss``."""

    def __init__(self, cfg: TrainConfig, run_dir: str, resume: bool = False, dataset=None, agent: Agent | None = None,
                 read_only: bool = False):
        """``read_only`` (with ``resume``): load the run's state to sample and compute from it, writing nothing
        (``tcmrl landscape``)."""
        self.cfg, self.run_dir = cfg, run_dir
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        pin_mmap_threshold(cfg.malloc_mmap_threshold_mib)
        self.device = agent.device if agent is not None else resolve_device(cfg.device)
        # what the matmuls really run at: a bf16 run (its config fixed for life) may resume on a CPU without bf16
        # units, where oneDNN ignores the setting; it goes on in exact float32, says so, and run.json records it
        self.matmul_precision_effective = effective_matmul_precision(cfg.matmul_precision, self.device)
        if self.matmul_precision_effective != cfg.matmul_precision:
            import warnings

            warnings.warn("config field 'matmul_precision' = 'bf16': this CPU has no bf16 matmul units that "
                          "oneDNN uses (tcmrl.nets.bf16_matmul_supported), so its matmuls run in exact float32",
                          stacklevel=2)
        ds = dataset if dataset is not None else load(cfg.data, family=cfg.family)
        self.dataset = ds = ds.with_checkpoints(*cfg.data_selection)
        self.family = get_family(cfg.family, seed=ds.split.get("seed", 0), split=ds.split.get("split", "random"))
        if self.family.test_tasks != ds.split.get("test_tasks"):
            raise ConfigError(f"{cfg.data}: the dataset's test split differs from family '{cfg.family}' "
                              "with its seed (dataset made by another tcmrl version?)")
        data, self.heldout = TaskData.from_dataset(ds, "train"), None
        if cfg.dual_holdout > 0:  # trajectories no loss trains on: alpha's D̂ is read on them (TrainConfig)
            try:
                data, held = data.split_trajectories(cfg.dual_holdout, cfg.seed)
            except ValueError as e:
                raise ConfigError(f"config field 'dual_holdout' = {cfg.dual_holdout}: {cfg.data}: {e}") from None
            self.heldout = held.to(self.device)
        self.data = data.to(self.device)
        if cfg.meta_batch > self.data.n_tasks:
            raise ConfigError(f"config field 'meta_batch' = {cfg.meta_batch} exceeds the "
                              f"{self.data.n_tasks} training tasks")
        H = ds.horizon
        self.seq_len = cfg.ctx_len or H
        need = get_method(cfg.method).min_sequence_length(cfg.method_config)
        self.concat = 1 if cfg.ctx_len else (cfg.ctx_concat or max(1, math.ceil(need / H)))
        if need > self.seq_len * self.concat:
            raise ConfigError(f"config field 'K' = {need} exceeds the context sequence length "
                              f"{self.seq_len * self.concat}")
        _check_batch_fits(cfg, self.seq_len * self.concat, ds.obs_dim, ds.act_dim, self.device)
        self.agent = agent if agent is not None else Agent.build(cfg, ds.obs_dim, ds.act_dim, self.device)
        self.encoder, self.ac, self.method = self.agent.encoder, self.agent.ac, self.agent.method
        self.encoder.keep_preact = cfg.enc_preact_reg > 0
        if self.encoder.input_scale and agent is None:  # a resumed run's buffers come back with its checkpoint
            self.encoder.set_input_stats(*(torch.as_tensor(x, dtype=torch.float32, device=self.device)
                                           for x in self.data.context_input_stats()))
        # fused Adam: one kernel per optimiser step instead of ~8 small ops per parameter tensor (~10% of a
        # point-robot step on 2 cores, measured), and none of torch.optim's import cost (tcmrl/optim.py)
        self.opt = Adam([*self.encoder.parameters(), *self.method.main_parameters(), *self.ac.rl_parameters()],
                        cfg.lr)
        self.backbone = BACKBONES[cfg.backbone](self.ac, cfg)
        self.opt_dual, self.opt_alpha = (getattr(self.backbone, k, None) for k in ("opt_dual", "opt_alpha"))
        self.rng = np.random.default_rng(cfg.seed)
        self.gen = make_generator(self.device, cfg.seed)
        self._step_view = TrainView(self.data, self.encoder, self.rng, self.gen, None, None, cfg.log_every, False,
                                    self._act)
        self.step = 0
        self.train_time = self.pretrain_time = 0.0
        if read_only and not resume:
            raise ValueError("read_only needs resume")
        self._lock = None
        if not read_only:
            ensure_dir(run_dir, "run directory")
            self._lock = RunLock(run_dir).__enter__()  # held until fit() ends: one writer per run
        try:  # a refusal below must not keep the lock
            cfg_path = os.path.join(run_dir, "config.json")
            if resume:
                if not os.path.exists(os.path.join(run_dir, CHECKPOINT)):
                    raise ConfigError(f"{run_dir}: nothing to resume (no {CHECKPOINT})")
                saved = load_config(cfg_path)
                if saved != cfg:
                    diff = sorted(k for k in vars(cfg)
                                  if getattr(cfg, k) != getattr(saved, k) and k not in RUNTIME_FIELDS)
                    if diff:
                        raise ConfigError(f"{cfg_path}: --resume with a different config (fields {diff})")
                check_same_data(run_dir, ds.path)
                self.load_checkpoint()
            elif os.path.exists(os.path.join(run_dir, CHECKPOINT)):
                raise ConfigError(f"{run_dir}: holds a run already; use --resume or another --out")
            if read_only:
                return
            with atomic_open(cfg_path) as fh:
                fh.write(cfg.to_json())
            split = {k: ds.split[k] for k in ("seed", "split", "test_tasks") if k in ds.split}
            write_json(os.path.join(run_dir, SPLIT), split)
            if ds.path:
                write_run_info(run_dir, ds.path, resumed=resume, summary={
                    "family": ds.family, "profile": ds.profile, "avg_return": float(ds.returns().mean()),
                    **({"checkpoints": [cfg.data_first_checkpoint, cfg.data_last_checkpoint]}
                       if cfg.data_first_checkpoint or cfg.data_last_checkpoint else {}),
                    **({"traj_per_checkpoint": cfg.data_traj_per_checkpoint} if cfg.data_traj_per_checkpoint else {}),
                    **({"written_on": ds.meta["cpu"]} if ds.meta.get("cpu") else {})},
                    start={"matmul_precision": self.matmul_precision_effective})
        except BaseException:
            self.release()
            raise

    # -- one gradient step ------------------------------------------------------------------------
    def sample(self):
        rows = self.rng.choice(self.data.n_tasks, self.cfg.meta_batch, replace=False)
        return self.sample_at(rows)

    def sample_at(self, rows, data: TaskData | None = None, rng: np.random.Generator | None = None):
        """The RL batch and context windows of task ``rows`` of ``data`` (default: the training data), drawn
        from ``rng`` (default: the run's)."""
        cfg, data, rng, B = self.cfg, self.data if data is None else data, self.rng if rng is None else rng, len(rows)
        rl = data.sample_transitions(rows, cfg.rl_batch, rng)
        w = data.sample_windows(rows, cfg.n_ctx_traj * self.concat, cfg.ctx_len or None, rng)
        T = self.seq_len * self.concat  # chain `concat` trajectories into one context sequence
        ctx = {k: v.reshape(B, cfg.n_ctx_traj, T, *v.shape[3:]) for k, v in w.items()}
        ctx = self.method.prepare_context(ctx, rows, rng)  # (E5) default: as sampled
        ctx["rows"] = rows
        return rl, ctx

    def context_batch(self, rl: dict, ctx: dict, rng=None, generator=None) -> ContextBatch:
        """Encode the context sequences of a sampled meta-batch: c^t, c_seq (per sequence), c_task (per task)."""
        ctx = dict(ctx)
        mask, rows = ctx.pop("mask"), ctx.pop("rows", None)
        gen = self.gen if generator is None else generator
        c_t, c_seq = infer(self.encoder, self.method, ctx, mask, 2, gen)
        c_task = self.method.aggregate(c_t, mask, (1, 2))
        return ContextBatch(c_t, mask, c_seq, ctx, rl, self.rng if rng is None else rng, gen, c_task=c_task,
                            task_rows=rows, step=self.step, encoder=self.encoder)

    def train_step(self, sync: bool = True) -> dict:
        """One gradient step; its logs as floats, or (``sync=False``, as ``fit`` and the benchmark call it) as
        0-dim tensors still on the device, so that the step never waits for the device."""
        with matmul_precision(self.matmul_precision_effective):
            logs = self._train_step()
        return host_values(logs) if sync else logs

    def _act(self, obs: torch.Tensor, c: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        sc = torch.cat([obs, c], -1)
        return self.backbone.target_act(sc) if deterministic else self.ac.act(sc, generator=self.gen)

    def _train_step(self) -> dict:
        self.method.before_step(self.step, self._step_view)  # (E5) periodic work (GENTLE's relabelling)
        batch = self.context_batch(*self.sample())
        preact, self.encoder.preact = self.encoder.preact, None  # (before the method's loss, which may encode more)
        method_loss, logs = self.method.loss(batch)
        if self.cfg.enc_preact_reg > 0:  # mean u^2 over the real context transitions (TrainConfig.enc_preact_reg)
            m = batch.mask.to(preact.dtype)
            u2 = (preact.pow(2).mean(-1) * m).sum() / m.sum().clamp_min(1.0)
            method_loss = method_loss + self.cfg.enc_preact_reg * u2
            logs["enc_preact_sq"] = u2.detach()
        logs.update(_context_spread(batch.c_seq.detach(), bounded=getattr(self.encoder, "out", "") == "tanh"))
        # The method's losses and the RL losses train disjoint parameters, so backpropagating the method's
        # loss now gives the same gradients as one backward of the sum, and frees the encoder's graph
        # before the RL graph is built (lower peak memory).
        self.opt.zero_grad(set_to_none=True)
        if method_loss.requires_grad:  # (a method whose encoder is frozen after pretraining has no loss here)
            method_loss.backward()
        c_rl, grad_to_q = self.method.rl_context(batch)  # (E7) default: c_task, detached
        extra = [self.data.sample_transitions(batch.task_rows, self.cfg.rl_batch, self.rng)  # D's own batches
                 for _ in range(self.cfg.dual_iters - 1)] if self.cfg.dual_batches == "fresh" else []
        # (dual_holdout 0: no draw and no argument, so CSRO's form draws as before and any backbone fits the call)
        held = {} if self.heldout is None else {
            "heldout": self.heldout.sample_transitions(batch.task_rows, self.cfg.rl_batch, self.rng)}
        rl_loss, rl_logs = self.backbone.losses(batch.rl, c_rl, self.gen, grad_to_q, dual_extra=extra, **held)
        if rl_loss.requires_grad:  # (backbone "context_only": no RL loss)
            rl_loss.backward()
        # the encoder's gradient from every loss that reaches it (the method's, and the critic's under E7), logged
        # before any bound: a burst of it is what kills tanh units (TrainConfig.enc_grad_clip)
        grads = [p.grad for p in self.encoder.parameters() if p.grad is not None]
        g_norm = torch.nn.utils.get_total_norm(grads) if grads else torch.zeros((), device=self.device)
        if self.cfg.enc_grad_clip > 0 and grads:
            torch.nn.utils.clip_grads_with_norm_(self.encoder.parameters(), self.cfg.enc_grad_clip, g_norm)
        self.opt.step()
        self.backbone.after_step(rl_logs)
        logs.update(rl_logs, loss_context=method_loss.detach(), enc_grad_norm=g_norm.detach())
        return logs

    def release(self) -> None:
        """Give up the run directory's lock (``fit`` does at its end)."""
        if self._lock is not None:
            self._lock.__exit__(None, None, None)
            self._lock = None

    # -- checkpoints ----------------------------------------------------------------------------
    def state(self) -> dict:
        st = {"step": self.step, "train_time": self.train_time, "pretrain_time": self.pretrain_time,
              **{k: m.state_dict() for k, m in
                                                                    self.agent.modules().items()},
              "opt": self.opt.state_dict(), **{k: o.state_dict() for k, o in self.backbone.optimisers().items()},
              "rng": json.dumps(self.rng.bit_generator.state), "gen": self.gen.get_state(),
              "gen_device": self.device.type, "backbone": self.backbone.state_dict()}
        extra = self.method.extra_state()
        if extra:
            st["method_extra"] = extra
        return st

    def _set_generator_state(self, st: dict) -> None:
        """The torch generator's state of the checkpoint; a run moved between CPU and CUDA (whose generator
        states differ) continues from a generator seeded with (seed, step) instead, and says so."""
        if st.get("gen_device", "cpu") == self.device.type:
            self.gen.set_state(st["gen"].cpu())
            return
        import warnings

        made = st.get("gen_device", "cpu")
        warnings.warn(f"{self.run_dir}: checkpoint made on {made}, resumed on {self.device.type}: continues from a "
                      "fresh random stream (not bit-identical to an uninterrupted run)", stacklevel=2)
        self.gen.manual_seed(int(np.random.SeedSequence([self.cfg.seed, int(st["step"])]).generate_state(1)[0]))

    def save_checkpoint(self) -> None:
        with atomic_path(os.path.join(self.run_dir, CHECKPOINT)) as tmp:
            torch.save(self.state(), tmp)

    def load_checkpoint(self) -> None:
        st = read_checkpoint(self.run_dir, self.device)
        try:
            self.agent.load_state(st)
            self.opt.load_state_dict(st["opt"])
            for k, o in self.backbone.optimisers().items():
                o.load_state_dict(st[k])
            self.backbone.load_state_dict(st.get("backbone", {}))
            self.rng.bit_generator.state = json.loads(st["rng"])
            self._set_generator_state(st)
        except Exception as e:
            raise ConfigError(f"{os.path.join(self.run_dir, CHECKPOINT)}: cannot load checkpoint "
                              f"({type(e).__name__}: {e})") from None
        self.step, self.train_time = int(st["step"]), float(st["train_time"])
        self.pretrain_time = float(st.get("pretrain_time", 0.0))

    # -- pretraining (E4) ---------------------------------------------------------------------------
    def _pretrain(self, progress: bool) -> None:
        """The method's phase before RL step 0, checkpointed as it goes: its progress is in the method's
        state, so an interrupted pretraining resumes where it stopped, bit for bit. Its metrics have their
        own step axis: ``pretrain_metrics.jsonl`` and TensorBoard ``tb/pretrain``."""
        done = self.method.pretrain_steps()
        plog = Loggers([JsonlLogger(os.path.join(self.run_dir, "pretrain_metrics.jsonl"), purge_after=done),
                        TensorBoardLogger(os.path.join(self.run_dir, "tb", "pretrain"), purge_after=done)])
        t_last = [time.perf_counter()]

        def checkpoint() -> None:
            now = time.perf_counter()
            self.pretrain_time += now - t_last[0]
            t_last[0] = now
            self.save_checkpoint()

        view = TrainView(self.data, self.encoder, self.rng, self.gen, plog.log, checkpoint, self.cfg.log_every,
                         progress)
        try:
            with matmul_precision(self.matmul_precision_effective):
                self.method.pretrain(view)
        finally:
            plog.close()
        checkpoint()

    # -- the loop ---------------------------------------------------------------------------------
    def evaluate(self, split: str = "test", seed: int = 0) -> dict:
        ids = self.family.test_tasks if split == "test" else self.family.train_tasks
        with matmul_precision(self.matmul_precision_effective):
            train_ctx = None
            if self.method.test_strategy().needs_train_contexts:
                train_ctx = evaluation.train_task_contexts(self.agent, self.data, seed=seed)
            return evaluation.meta_test(self.agent, self.family, ids, self.cfg.adapt_episodes,
                                        self.cfg.explore_steps, seed=seed, train_contexts=train_ctx)

    def fit(self, stop_at: int | None = None, progress: bool = True) -> dict:
        """Train until ``cfg.steps`` (or ``stop_at``, to simulate an interruption in tests)."""
        cfg = self.cfg
        end = min(cfg.steps, stop_at) if stop_at is not None else cfg.steps
        log = make_loggers(self.run_dir, purge_after=self.step, wandb_project=cfg.wandb_project,
                           config=json.loads(cfg.to_json()))
        if self.step == 0:
            log.text("config", "```json\n" + cfg.to_json() + "\n```")
        bar = None
        try:
            if self.method.needs_pretraining():
                self._pretrain(progress)
            bar = progress_bar(total=cfg.steps, initial=self.step, desc=f"train {cfg.method}/{cfg.family}",
                               unit="step", disable=not progress)
            acc: dict[str, list] = {}
            t_last, s_last = time.perf_counter(), self.step
            while self.step < end:
                t0 = time.perf_counter()
                logs = self.train_step(sync=False)
                self.train_time += time.perf_counter() - t0
                self.step += 1
                bar.update(1)
                for k, v in logs.items():
                    acc.setdefault(k, []).append(v)
                if self.step % cfg.log_every == 0 or self.step == end:
                    now = time.perf_counter()
                    means = mean_values(acc)
                    means["steps_per_s"] = (self.step - s_last) / max(now - t_last, 1e-9)
                    t_last, s_last, acc = now, self.step, {}
                    log.log(self.step, means)
                    bar.set_postfix({k: f"{means[k]:.3g}" for k in ("steps_per_s", "loss_q", "loss_context")
                                     if k in means})
                if cfg.eval_every and self.step % cfg.eval_every == 0 and cfg.backbone != "context_only":
                    res = self.evaluate("test", seed=self.step)
                    log.log(self.step, {"eval/return_ood": float(res["final_return"].mean())})
                if self.step % cfg.checkpoint_every == 0 or self.step == end:
                    self.save_checkpoint()
                    if cfg.keep_every and self.step % cfg.keep_every == 0:
                        keep_checkpoint(self.run_dir, self.step)
        finally:
            if bar is not None:
                bar.close()
            log.close()
            self.release()
        summary = {"step": self.step, "train_time_s": self.train_time,
                   "steps_per_s": self.step / max(self.train_time, 1e-9),
                   "peak_rss_gib_this_process": peak_rss_gib(),
                   "torch_threads": torch.get_num_threads(), "device": str(self.device),
                   "matmul_precision_effective": self.matmul_precision_effective}
        if self.method.pretrain_steps():
            summary.update(pretrain_steps=self.method.pretrain_steps(), pretrain_time_s=self.pretrain_time)
        if self.device.type == "cuda":
            summary["peak_gpu_memory_gib"] = torch.cuda.max_memory_allocated(self.device) / 2 ** 30
        write_json(os.path.join(self.run_dir, "train_summary.json"), summary, sort_keys=True)
        return summary


KEPT = "checkpoints"  # a run's kept checkpoints (``TrainConfig.keep_every``): KEPT/step-N.pt


def keep_checkpoint(run_dir: str, step: int) -> str:
    """Keep the checkpoint just written as ``checkpoints/step-N.pt``: a hard link where the file system
    allows (``checkpoint.pt`` is later replaced by a rename, so the link goes on holding this step's file),
    else a copy; atomic either way. Returns its path."""
    import shutil

    os.makedirs(os.path.join(run_dir, KEPT), exist_ok=True)
    dst = os.path.join(run_dir, KEPT, f"step-{step:07d}.pt")
    with atomic_path(dst) as tmp:
        try:
            os.link(os.path.join(run_dir, CHECKPOINT), tmp)
        except OSError:
            shutil.copyfile(os.path.join(run_dir, CHECKPOINT), tmp)
    return dst


def train(cfg: TrainConfig, run_dir: str, resume: bool = False, progress: bool = True) -> dict:
    return Trainer(cfg, run_dir, resume=resume).fit(progress=progress)


def evaluated_at(run_dir: str) -> int:
    """The step at which ``run_dir`` was last evaluated (-1: never)."""
    try:
        with open(os.path.join(run_dir, "eval", "results.json")) as fh:
            return int(json.load(fh).get("step", -1))
    except (OSError, ValueError, TypeError, AttributeError):
        return -1


def train_and_evaluate(cfg: TrainConfig, run_dir: str, offline: bool = True, progress: bool = False) -> dict:
    """Train ``cfg`` in ``run_dir`` unless it was already evaluated at ``cfg.steps`` or later, then meta-test it.

    Safe to call again after any interruption: an interrupted run continues from its checkpoint with the
    config it started with (defaults may have moved since), trained to ``cfg.steps``; a run evaluated
    before its requested steps (a look at a checkpoint mid-way) is trained on, not skipped.
    """
    done = evaluated_at(run_dir)
    if done >= cfg.steps:
        with open(os.path.join(run_dir, "eval", "results.json")) as fh:
            return json.load(fh)
    resume = os.path.exists(os.path.join(run_dir, CHECKPOINT))
    if resume:  # the saved config, with the runtime fields (steps, device, ...) as requested now
        requested, cfg = cfg, load_config(os.path.join(run_dir, "config.json"))
        for k in RUNTIME_FIELDS:
            setattr(cfg, k, getattr(requested, k))
        check_new(cfg)
    Trainer(cfg, run_dir, resume=resume).fit(progress=progress)
    with RunLock(run_dir):  # still this run's one writer while it meta-tests (``sweep --plan``: running)
        return evaluation.evaluate_run(run_dir, offline=offline, eval_seeds=cfg.eval_seeds)
