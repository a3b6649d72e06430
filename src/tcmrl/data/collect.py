"""Offline-data collection (SPEC §2): behaviour SAC per task, checkpoints along its learning curve,
stochastic rollouts of every kept checkpoint in every task (training AND test tasks).

``collect(family, profile, out_dir)`` writes ``out_dir/<family>-<profile>.h5``. Work is split in
chunks of tasks trained together; each finished chunk is a part file, and inside a chunk the full
learner state is checkpointed, so a killed collection resumes where it stopped and never rewrites
a finished file. Profiles are listed in ``PROFILES`` (the one place to read or change them).

Memory is bounded: the rollouts of each kept checkpoint are written to a part file as soon as they
are made (``rollout_envs`` envs at a time), never held in memory or in the learner state, and the
final file is written one part and one field at a time (``storage.save_streamed``).

Scaling out: chunks are independent, so ``shard=(i, n)`` runs only the chunks k with k % n == i (a
separate process, or machine with a shared file system, per shard) and leaves their part files;
``merge=True`` (the default, and ``tcmrl collect --merge``) writes the dataset once every chunk is
there. ``backend="ray"`` runs one Ray task per chunk and merges. The merged file is identical in
content (arrays and checksums) to a single-process run with the same config and seed.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass

import numpy as np
import torch

from tcmrl.data import storage
from tcmrl.data.behaviour import BehaviourSAC, TaskReplay
from tcmrl.envs import FAMILIES, get_family
from tcmrl.envs.base import RAND_FIELDS
from tcmrl.errors import ConfigError, DataError
from tcmrl.files import RunLock, atomic_open, atomic_path, ensure_dir
from tcmrl.progress import progress_bar
from tcmrl.provenance import cpu_kind
from tcmrl.rollout import run_episodes, vector_step

POINT_FAMILIES = ("point-robot", "sparse-point-robot", "sparse-point-robot-pearl", "point-robot-wind")


@dataclass
class CollectConfig:
    """How a dataset is generated. Every field is saved in the file (attribute ``config``)."""

    family: str
    profile: str
    mode: str = "per-task"  # "per-task": one SAC per task (paper); "conditioned": one SAC on all tasks
    total_steps: int = 5000  # env steps per task of behaviour training
    random_steps: int = 2000  # first steps with uniform random actions
    update_after: int = 1000  # gradient updates start after this many steps
    checkpoint_every: int = 200  # behaviour checkpoint schedule (env steps per task)
    keep_from: int = 2200  # kept checkpoints: keep_from, keep_from + checkpoint_every, ..., keep_to
    keep_to: int = 4800
    n_traj: int = 50  # stochastic trajectories per kept checkpoint and task
    hidden: int = 256
    n_hidden: int = 2
    batch_size: int = 256  # transitions per task per update (conditioned: per task, pooled)
    updates_per_step: int = 1
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    tasks_per_chunk: int = 0  # tasks trained together; 0 = all tasks in one chunk (the unit of sharding)
    rollout_envs: int = 0  # envs stepped at once for a checkpoint's rollouts (bounds memory); 0 = all
    # (per-task mode: rounded down to whole repeats of the chunk's tasks, at least one)
    state_every: int = 0  # learner-state checkpoint interval for resume (0 = every checkpoint)
    family_seed: int = 0  # seeds the tasks and the split (tcmrl.envs.get_family)
    split: str = "random"
    seed: int = 0  # seeds the behaviour agents and the rollouts
    torch_threads: int = 0  # 0 = leave torch's default
    note: str = ""

    def kept_checkpoints(self) -> list[int]:
        return list(range(self.keep_from, self.keep_to + 1, self.checkpoint_every))

    def check(self) -> None:
        if self.mode not in ("per-task", "conditioned"):
            raise ConfigError(f"collect config 'mode' must be 'per-task' or 'conditioned', got {self.mode!r}")
        ks = self.kept_checkpoints()
        if not ks or ks[-1] > self.total_steps or any(k % self.checkpoint_every for k in ks):
            raise ConfigError("collect config: kept checkpoints must be multiples of 'checkpoint_every' "
                              f"within 'total_steps' (got {self.keep_from}..{self.keep_to})")
        if self.n_traj < 1 or self.batch_size < 1:
            raise ConfigError("collect config: 'n_traj' and 'batch_size' must be >= 1")
        if self.rollout_envs < 0 or self.tasks_per_chunk < 0:
            raise ConfigError("collect config: 'rollout_envs' and 'tasks_per_chunk' must be >= 0")
        for k in ("seed", "family_seed"):  # the same rule as every command's --seed
            if not 0 <= getattr(self, k) < 2**31:
                raise ConfigError(f"collect config field '{k}' must be in [0, 2^31), got {getattr(self, k)}")


_POINT_PAPER = dict(mode="per-task", total_steps=5000, random_steps=2000, update_after=1000,
                    checkpoint_every=200, keep_from=2200, keep_to=4800, n_traj=50, hidden=64, n_hidden=2,
                    batch_size=256, tasks_per_chunk=25,
                    note="reference schedule (5000 steps, 2000 random, checkpoints 2200..4800 every 200, "
                         "50 trajectories each); behaviour nets 2x64 instead of the reference 2x1024")
_POINT_QUICK = dict(mode="per-task", total_steps=1500, random_steps=300, update_after=200,
                    checkpoint_every=300, keep_from=600, keep_to=1500, n_traj=5, hidden=32, n_hidden=2,
                    batch_size=64, lr=1e-3, tasks_per_chunk=0, note="tiny: tests and the quickstart")
_MUJOCO_PAPER = dict(mode="per-task", total_steps=1_000_000, random_steps=50_000, update_after=10_000,
                     checkpoint_every=50_000, keep_from=100_000, keep_to=950_000, n_traj=50, hidden=256,
                     n_hidden=2, batch_size=256, tasks_per_chunk=10, state_every=50_000, rollout_envs=200,
                     note="reference schedule (1e6 steps, 5e4 random, checkpoints 1e5..9.5e5 every 5e4, 50 "
                          "trajectories each); behaviour nets 2x256 instead of 2x1024. Days on 2 CPU cores.")
_MUJOCO_FAST = dict(mode="conditioned", total_steps=30_000, random_steps=2_000, update_after=1_000,
                    checkpoint_every=3_000, keep_from=3_000, keep_to=30_000, n_traj=10, hidden=256,
                    n_hidden=2, batch_size=10, updates_per_step=1, tasks_per_chunk=0, state_every=6_000,
                    rollout_envs=200,
                    note="one task-conditioned SAC (input: obs + standardised task parameters) trained on "
                         "all tasks at once, 30k env steps per task; its 10 checkpoints (3k..30k) act as "
                         "behaviour policies, 10 stochastic trajectories each per task")
_MUJOCO_QUICK = dict(mode="conditioned", total_steps=1_000, random_steps=400, update_after=200,
                     checkpoint_every=200, keep_from=600, keep_to=1000, n_traj=2, hidden=64, n_hidden=2,
                     batch_size=8, tasks_per_chunk=0, rollout_envs=200, note="tiny: tests only")

PROFILES: dict[str, dict[str, dict]] = {
    **{f: {"paper": _POINT_PAPER, "quick": _POINT_QUICK, "fast": _POINT_PAPER} for f in POINT_FAMILIES},
    **{f: {"paper": _MUJOCO_PAPER, "fast": _MUJOCO_FAST, "quick": _MUJOCO_QUICK}
       for f in FAMILIES if f not in POINT_FAMILIES},  # every MuJoCo family, its reward variants included
}
DEFAULT_PROFILE = {f: ("paper" if f in POINT_FAMILIES else "fast") for f in PROFILES}


def make_config(family: str, profile: str | None = None, **overrides) -> CollectConfig:
    get_family(family)  # validates the name
    profile = profile or DEFAULT_PROFILE[family]
    if profile not in PROFILES[family]:
        raise ConfigError(f"unknown profile '{profile}' for {family}; choose one of {sorted(PROFILES[family])}")
    from tcmrl.config import coerce_fields

    overrides = coerce_fields(CollectConfig, overrides, "collect config", reserved=("family", "profile"))
    cfg = CollectConfig(family=family, profile=profile, **{**PROFILES[family][profile], **overrides})
    cfg.check()
    return cfg


def task_features(fam) -> np.ndarray:
    """Standardised task descriptors (n_tasks, F) for the task-conditioned behaviour agent."""
    p = fam.all_task_params()
    cols = []
    for k, v in p.items():
        v = v.reshape(v.shape[0], -1)
        if k in RAND_FIELDS:
            v = np.log(np.where(v > 0, v, 1.0))  # zero defaults stay zero: constant column
        if k == "direction":
            v = np.concatenate([np.cos(v), np.sin(v)], 1)
        cols.append(v)
    x = np.concatenate(cols, 1)
    std = x.std(0)
    keep = std > 1e-9
    return ((x[:, keep] - x[:, keep].mean(0)) / std[keep]).astype(np.float32)


@dataclass
class _Chunk:
    index: int
    task_ids: list[int]
    part_path: str
    state_path: str

    def rollout_path(self, ckpt: int, block: int) -> str:
        """Part file of one rollout block of one kept checkpoint (sorted names = dataset order)."""
        return self.part_path.replace(".h5", f"-ckpt{ckpt:09d}-b{block:04d}.h5")

    def rollout_paths(self) -> list[str]:
        d, stem = os.path.split(self.part_path.replace(".h5", "-ckpt"))
        return sorted(os.path.join(d, f) for f in os.listdir(d) if f.startswith(stem) and f.endswith(".h5"))


class Collector:
    """Runs the behaviour training and the rollouts for one chunk of tasks."""

    def __init__(self, cfg: CollectConfig, fam, chunk: _Chunk, feats: np.ndarray, progress):
        self.cfg, self.fam, self.chunk, self.progress = cfg, fam, chunk, progress
        ids = chunk.task_ids
        self.n = len(ids)
        self.cond = cfg.mode == "conditioned"
        self.feats = torch.as_tensor(feats[ids]) if self.cond else None
        in_dim = fam.obs_dim + (feats.shape[1] if self.cond else 0)
        self.gen = torch.Generator().manual_seed(int(cfg.seed) * 1000 + chunk.index)
        with torch.random.fork_rng(devices=[]):  # weight init from the seed, not the global RNG state
            torch.manual_seed(int(cfg.seed) * 1000 + chunk.index)
            self.agent = BehaviourSAC(1 if self.cond else self.n, in_dim, fam.act_dim, cfg.hidden,
                                      cfg.n_hidden, cfg.lr, cfg.gamma, cfg.tau, generator=self.gen)
        self.buffer = TaskReplay(self.n, cfg.total_steps, fam.obs_dim, fam.act_dim)
        self.step = 0
        self.recent_returns: list[float] = []

    # inputs of the agent for observations of envs ordered (repeat, task)
    def _inputs(self, obs: np.ndarray) -> torch.Tensor:
        x = torch.as_tensor(obs, dtype=torch.float32)
        if self.cond:
            reps = x.shape[0] // self.n
            return torch.cat([x, self.feats.repeat(reps, 1)], -1)[None]  # (1, R*n, in)
        return x.view(-1, self.n, x.shape[-1]).transpose(0, 1)  # (n, R, obs)

    def _outputs(self, a: torch.Tensor) -> np.ndarray:
        if self.cond:
            return a[0].numpy()
        return a.transpose(0, 1).reshape(-1, a.shape[-1]).numpy()

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        return self._outputs(self.agent.act(self._inputs(obs), deterministic))

    def _update(self) -> None:
        b = self.buffer.sample(self.cfg.batch_size, self.gen)
        if self.cond:
            f = self.feats[:, None, :].expand(-1, self.cfg.batch_size, -1)
            cat = lambda k: torch.cat([b[k], f], -1).reshape(1, -1, b[k].shape[-1] + f.shape[-1])  # noqa: E731
            flat = lambda k: b[k].reshape(1, -1, *b[k].shape[2:])  # noqa: E731
            self.agent.update(cat("obs"), flat("act"), flat("rew"), cat("next_obs"), flat("term"))
        else:
            self.agent.update(b["obs"], b["act"], b["rew"], b["next_obs"], b["term"])

    def _rollouts(self, ckpt: int) -> None:
        """``n_traj`` stochastic trajectories per task of the current policy, ``rollout_envs`` envs in one
        batch, each block written to its part file at once (one block = all envs: as sessions 1-3)."""
        envs = self.chunk.task_ids * self.cfg.n_traj  # env order (repeat, task), as the dataset rows
        size = self.cfg.rollout_envs or len(envs)
        if not self.cond:  # per-task agents act as one batched ensemble on whole repeats of the chunk's tasks
            size = max(self.n, size // self.n * self.n)
        for b, s0 in enumerate(range(0, len(envs), size)):
            ids = envs[s0:s0 + size]
            venv = self.fam.make_vector_env(ids)
            seed = int(self.cfg.seed) * 7919 + ckpt * 13 + self.chunk.index + 104729 * b
            traj = run_episodes(venv, lambda o, t, tr: self.act_on(o, s0), self.fam.horizon, seed=seed)
            venv.close()
            traj["task_id"] = np.array(ids)
            traj["checkpoint_id"] = np.full(traj["lengths"].shape, ckpt)
            if not self.fam.has_dense_reward:
                traj.pop("dense_rewards")
            _save_part(self.chunk.rollout_path(ckpt, b), traj)

    def act_on(self, obs: np.ndarray, first_env: int) -> np.ndarray:
        """Actions for a block of rollout envs starting at env ``first_env`` of the (repeat, task) order."""
        n = self.n
        if self.cond:
            ids = (np.arange(first_env, first_env + obs.shape[0]) % n)
            x = torch.cat([torch.as_tensor(obs, dtype=torch.float32), self.feats[ids]], -1)[None]
            return self.agent.act(x)[0].numpy()
        if first_env % n == 0 and obs.shape[0] % n == 0:  # whole repeats: the batched ensemble layout
            return self.act(obs)
        raise ValueError("per-task rollouts need 'rollout_envs' to be a multiple of the chunk's task count")

    # -- resume ------------------------------------------------------------------------------
    def save_state(self) -> None:
        st = {"step": self.step, "agent": self.agent.state_dict(), "optim": self.agent.optim_state(),
              "buffer": self.buffer.state(), "gen": self.gen.get_state(),
              "recent_returns": torch.tensor(self.recent_returns[-200:], dtype=torch.float64)}
        with atomic_path(self.chunk.state_path) as tmp:
            torch.save(st, tmp)

    def load_state(self) -> None:
        from tcmrl.files import load_weights

        st = load_weights(self.chunk.state_path, "collection state")
        try:
            self.agent.load_state_dict(st["agent"])
            self.agent.load_optim_state(st["optim"])
            self.buffer.load_state(st["buffer"])
            self.gen.set_state(st["gen"])
        except Exception as e:
            raise DataError(f"{self.chunk.state_path}: cannot resume from this state file ({e}); "
                            "delete it to restart this chunk") from None
        self.step = int(st["step"])
        self.recent_returns = st["recent_returns"].tolist()

    def run(self) -> None:
        cfg = self.cfg
        if os.path.exists(self.chunk.state_path):
            self.load_state()
        keep = set(cfg.kept_checkpoints())
        state_every = cfg.state_every or cfg.checkpoint_every
        venv = self.fam.make_vector_env(self.chunk.task_ids)
        obs, _ = venv.reset(seed=int(cfg.seed) * 104729 + self.chunk.index * 31 + self.step)
        ep_ret = np.zeros(self.n)
        while self.step < cfg.total_steps:
            if self.step < cfg.random_steps:
                u = torch.rand((self.n, self.fam.act_dim), generator=self.gen)
                actions = (2 * u - 1).numpy()
            else:
                actions = self.act(obs)
            nxt_act, nxt, r, dense, term, trunc = vector_step(venv, actions)
            # The critic of the sparse family learns from the dense reward (SPEC §1).
            self.buffer.add(obs, actions, dense, nxt, term.astype(np.float32))
            ep_ret += r
            done = term | trunc
            if done.any():
                self.recent_returns.extend(ep_ret[done].tolist())
                ep_ret[done] = 0.0
            obs = nxt_act
            self.step += 1
            if self.step >= cfg.update_after:
                for _ in range(cfg.updates_per_step):
                    self._update()
            if self.progress is not None:
                self.progress.update(self.n)
                if self.step % 100 == 0 and self.recent_returns:
                    self.progress.set_postfix(chunk=self.chunk.index, ret=f"{np.mean(self.recent_returns[-50:]):.2f}")
            if self.step % cfg.checkpoint_every == 0 and self.step in keep:
                self._rollouts(self.step)
            if self.step % state_every == 0 and self.step < cfg.total_steps:
                self.save_state()
        venv.close()


def _fields(has_dense: bool) -> list[str]:
    return list(storage.TRAJ_FIELDS) + list(storage.INDEX_FIELDS) + (["dense_rewards"] if has_dense else [])


def dataset_path(out_dir: str, family: str, profile: str) -> str:
    return os.path.join(out_dir, f"{family}-{profile}.h5")


def collect(family: str, profile: str | None = None, out_dir: str = "datasets", progress: bool = True,
            shard: tuple[int, int] | None = None, merge: bool = True, backend: str = "local", workers: int = 0,
            wait: bool = False, **overrides) -> str | None:
    """Generate (or resume generating) the dataset of ``family`` at ``profile``; return its path.

    ``shard=(i, n)``: only the chunks k with k % n == i, and no merge (returns None). ``merge=False``:
    leave the part files (returns None). ``backend="ray"``: one Ray task per unfinished chunk
    (``workers`` CPUs on a new local instance, or the cluster at ``RAY_ADDRESS``), then merge.
    A chunk (or the merge) that another process is writing is refused at once, unless ``wait``: then this
    call waits for it and takes its result (two evidence lanes whose runs need one file).
    """
    cfg = make_config(family, profile, **overrides)
    if backend not in ("local", "ray"):
        raise ConfigError(f"collect: unknown backend '{backend}' (local | ray)")
    path = dataset_path(out_dir, family, cfg.profile)
    _remove_stale_temporaries(path)
    if os.path.exists(path):
        existing = storage.load(path, family=family)
        if existing.config != json.loads(json.dumps(dataclasses.asdict(cfg))):
            raise ConfigError(f"{path}: exists with a different config; remove it or choose another --out")
        return path
    if shard is not None:
        i, n = shard
        if not (isinstance(i, int) and isinstance(n, int) and n >= 1 and 0 <= i < n):
            raise ConfigError(f"collect: shard must be i/n with 0 <= i < n, got {i}/{n}")
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    fam = get_family(family, seed=cfg.family_seed, split=cfg.split)
    parts_dir = ensure_dir(os.path.join(ensure_dir(out_dir), f".{family}-{cfg.profile}.parts"))
    _claim_parts_dir(parts_dir, cfg)
    chunks = _chunks(cfg, fam, parts_dir)
    if backend == "ray":
        out_dir = os.path.abspath(out_dir)  # Ray workers may start elsewhere; the file system must be shared
        _run_ray(family, cfg, out_dir, [c for c in chunks if not os.path.exists(c.part_path)], overrides, workers)
    mine = chunks if shard is None else [c for c in chunks if c.index % shard[1] == shard[0]]
    t0 = time.time()
    todo = [c for c in mine if not os.path.exists(c.part_path)]
    bar = progress_bar(total=len(todo) and sum(len(c.task_ids) for c in todo) * cfg.total_steps, unit="env step",
                       desc=f"collect {family}/{cfg.profile}", disable=not progress)
    for c in todo:
        # one writer per chunk: a second collection of the same file (two evidence lanes, a shard started twice)
        # is refused at once, not left to race this one's part files
        with RunLock(parts_dir, "dataset chunk", name=f".lock-chunk{c.index:03d}", wait=wait):
            if os.path.exists(path):  # another process finished and merged everything while this one waited
                bar.close()
                return path if shard is None and merge else None
            if os.path.exists(c.part_path):  # finished by another process since ``todo`` was listed
                continue
            bar.set_description(f"collect {family}/{cfg.profile} tasks {c.task_ids[0]}-{c.task_ids[-1]}")
            col = Collector(cfg, fam, c, task_features(fam), bar)
            if col.step:
                bar.update(col.step * len(c.task_ids))
            col.run()
            del col  # the learner and its replay buffer before the chunk's parts are joined
            rollouts = c.rollout_paths()
            _join_parts(c.part_path, rollouts, _fields(fam.has_dense_reward))
            for p in rollouts:
                os.remove(p)
            if os.path.exists(c.state_path):
                os.remove(c.state_path)
    bar.close()
    if shard is not None or not merge:
        return None
    with RunLock(parts_dir, "dataset merge", name=".lock-merge", wait=wait):
        if os.path.exists(path):  # merged by the process this one waited for
            return path
        return _merge(family, cfg, fam, chunks, parts_dir, path, time.time() - t0)


def merge_shards(family: str, profile: str | None = None, out_dir: str = "datasets", **overrides) -> str:
    """Write the dataset from finished shards (``tcmrl collect --merge``); refuses if a chunk is missing."""
    cfg = make_config(family, profile, **overrides)
    path = dataset_path(out_dir, family, cfg.profile)
    _remove_stale_temporaries(path)
    if os.path.exists(path):
        return collect(family, profile, out_dir, progress=False, **overrides)
    fam = get_family(family, seed=cfg.family_seed, split=cfg.split)
    parts_dir = os.path.join(out_dir, f".{family}-{cfg.profile}.parts")
    if not os.path.isdir(parts_dir):
        raise DataError(f"{parts_dir}: no shards to merge (run 'tcmrl collect --shard i/n' first)")
    _claim_parts_dir(parts_dir, cfg)
    chunks = _chunks(cfg, fam, parts_dir)
    missing = [c.index for c in chunks if not os.path.exists(c.part_path)]
    if missing:
        raise DataError(f"{parts_dir}: chunks {missing} are not finished; run their shards first")
    with RunLock(parts_dir, "dataset merge", name=".lock-merge"):
        return _merge(family, cfg, fam, chunks, parts_dir, path, 0.0)


def _claim_parts_dir(parts_dir: str, cfg: CollectConfig) -> None:
    """The parts directory records its config; a different config may not mix its parts in."""
    cfg_path = os.path.join(parts_dir, "config.json")
    cfg_json = json.dumps(dataclasses.asdict(cfg), sort_keys=True, indent=1)
    if os.path.exists(cfg_path):
        with open(cfg_path) as fh:
            same = fh.read() == cfg_json
        if same:
            return
        work = [f for f in os.listdir(parts_dir) if f != "config.json" and not f.startswith(".lock")]
        if work:  # parts or learner states of the other config: never mixed, never silently deleted
            raise ConfigError(f"{cfg_path}: an unfinished collection with a different config is there; "
                              f"remove {parts_dir} to start over")
        # nothing was made under the old config (it failed before its first state): the new one takes over
    with atomic_open(cfg_path) as fh:
        fh.write(cfg_json)


def _chunks(cfg: CollectConfig, fam, parts_dir: str) -> list[_Chunk]:
    all_ids = list(range(fam.n_tasks))
    size = cfg.tasks_per_chunk or fam.n_tasks
    return [_Chunk(k, all_ids[s:s + size], os.path.join(parts_dir, f"chunk{k:03d}.h5"),
                   os.path.join(parts_dir, f"chunk{k:03d}.state.pt"))
            for k, s in enumerate(range(0, fam.n_tasks, size))]


def _merge(family, cfg, fam, chunks, parts_dir, path, wall_s) -> str:
    has_dense = fam.has_dense_reward
    header = storage.Dataset(
        family=family, profile=cfg.profile, obs_dim=fam.obs_dim, act_dim=fam.act_dim, horizon=fam.horizon,
        task_params=fam.all_task_params(), is_test=np.isin(np.arange(fam.n_tasks), fam.test_tasks),
        trajectories={f: np.zeros(0) for f in _fields(has_dense)}, config=dataclasses.asdict(cfg),
        split=fam.split_dict(), seeds={"family_seed": cfg.family_seed, "seed": cfg.seed},
        meta={"wall_time_s_last_session": round(wall_s, 1), "torch": torch.__version__, "cpu": cpu_kind()})
    storage.save_streamed(header, [c.part_path for c in chunks], path)
    for c in chunks:
        os.remove(c.part_path)
    for f in os.listdir(parts_dir):  # config.json, and temp files of killed writers
        os.remove(os.path.join(parts_dir, f))
    os.rmdir(parts_dir)
    return path


def _run_ray(family, cfg, out_dir, todo, overrides, workers) -> None:
    """One Ray task per unfinished chunk; every task writes its part file into the shared ``out_dir``."""
    if not todo:
        return
    from tcmrl.parallel import init_ray

    ray = init_ray(workers)
    n_chunks = len(_chunks(cfg, get_family(family, seed=cfg.family_seed, split=cfg.split), ""))

    def one_chunk(k: int) -> int:
        torch.set_num_threads(1)
        collect(family, cfg.profile, out_dir, progress=False, shard=(k, n_chunks), **overrides)
        return k

    remote = ray.remote(num_cpus=1)(one_chunk)
    ray.get([remote.remote(c.index) for c in todo])


def _remove_stale_temporaries(path: str) -> None:
    """Temporary files of a killed earlier call (``<file>.tmp-<pid>``, beside the dataset and in its parts
    folder) whose process is gone: removed, so that the resumed call starts clean."""
    import glob

    folder = os.path.join(os.path.dirname(path) or ".", f".{os.path.basename(path)[:-3]}.parts")
    for tmp in glob.glob(f"{glob.escape(path)}.tmp-*") + glob.glob(os.path.join(glob.escape(folder), "*.tmp-*")):
        pid = tmp.rsplit(".tmp-", 1)[-1].split(".")[0]
        if pid.isdigit() and not os.path.exists(f"/proc/{pid}"):
            os.remove(tmp)


def _save_part(path: str, traj: dict) -> None:
    import h5py

    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for k, v in traj.items():
            if k != "mask":
                f.create_dataset(k, data=v)


def _join_parts(path: str, sources: list[str], fields: list[str]) -> None:
    """Concatenate the part files ``sources`` (in order) into ``path``, one source and field at a time."""
    import h5py

    try:
        shapes = []
        for p in sources:
            with h5py.File(p, "r") as f:
                shapes.append({k: (f[k].shape, f[k].dtype) for k in fields})
    except (OSError, KeyError) as e:
        raise DataError(f"{os.path.dirname(path)}: unreadable rollout part ({e}); delete the chunk's "
                        "files to redo it") from None
    if not sources:
        raise DataError(f"{path}: the chunk made no rollouts (no kept checkpoint reached?)")
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as out:
        for k in fields:
            n = sum(s[k][0][0] for s in shapes)
            d = out.create_dataset(k, shape=(n, *shapes[0][k][0][1:]), dtype=shapes[0][k][1])
            r0 = 0
            for p, s in zip(sources, shapes):
                with h5py.File(p, "r") as f:
                    d[r0:r0 + s[k][0][0]] = f[k][()]
                r0 += s[k][0][0]
