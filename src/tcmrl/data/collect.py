"""Offline-data collection (SPEC §2): behaviour SAC per task, checkpoints along its learning curve,
stochastic rollouts of every kept checkpoint in every task (training AND test tasks).

``collect(family, profile, out_dir)`` writes ``out_dir/<family>-<profile>.h5``. Work is split in
chunks of tasks trained together; each finished chunk is a part file, and inside a chunk the full
learner state is checkpointed, so a killed collection resumes where it stopped and never rewrites
a finished file. Profiles are listed in ``PROFILES`` (the one place to read or change them).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm.auto import tqdm

from tcmrl.data import storage
from tcmrl.data.behaviour import BehaviourSAC, TaskReplay
from tcmrl.envs import get_family
from tcmrl.envs.base import RAND_FIELDS
from tcmrl.errors import ConfigError, DataError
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
    tasks_per_chunk: int = 0  # tasks trained together; 0 = all tasks in one chunk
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
                     n_hidden=2, batch_size=256, tasks_per_chunk=10, state_every=50_000,
                     note="reference schedule (1e6 steps, 5e4 random, checkpoints 1e5..9.5e5 every 5e4, 50 "
                          "trajectories each); behaviour nets 2x256 instead of 2x1024. Days on 2 CPU cores.")
_MUJOCO_FAST = dict(mode="conditioned", total_steps=30_000, random_steps=2_000, update_after=1_000,
                    checkpoint_every=3_000, keep_from=3_000, keep_to=30_000, n_traj=10, hidden=256,
                    n_hidden=2, batch_size=10, updates_per_step=1, tasks_per_chunk=0, state_every=6_000,
                    note="one task-conditioned SAC (input: obs + standardised task parameters) trained on "
                         "all tasks at once, 30k env steps per task; its 10 checkpoints (3k..30k) act as "
                         "behaviour policies, 10 stochastic trajectories each per task")
_MUJOCO_QUICK = dict(mode="conditioned", total_steps=1_000, random_steps=400, update_after=200,
                     checkpoint_every=200, keep_from=600, keep_to=1000, n_traj=2, hidden=64, n_hidden=2,
                     batch_size=8, tasks_per_chunk=0, note="tiny: tests only")

PROFILES: dict[str, dict[str, dict]] = {
    **{f: {"paper": _POINT_PAPER, "quick": _POINT_QUICK, "fast": _POINT_PAPER} for f in POINT_FAMILIES},
    **{f: {"paper": _MUJOCO_PAPER, "fast": _MUJOCO_FAST, "quick": _MUJOCO_QUICK}
       for f in ("cheetah-vel", "hopper-rand-params", "walker-rand-params", "ant-goal", "humanoid-dir")},
}
DEFAULT_PROFILE = {f: ("paper" if f in POINT_FAMILIES else "fast") for f in PROFILES}


def make_config(family: str, profile: str | None = None, **overrides) -> CollectConfig:
    get_family(family)  # validates the name
    profile = profile or DEFAULT_PROFILE[family]
    if profile not in PROFILES[family]:
        raise ConfigError(f"unknown profile '{profile}' for {family}; choose one of {sorted(PROFILES[family])}")
    names = {f.name for f in dataclasses.fields(CollectConfig)}
    bad = sorted(set(overrides) - names)
    if bad:
        raise ConfigError(f"unknown collect config field(s) {bad}")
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
    kept: dict = field(default_factory=dict)  # checkpoint env step -> rollout arrays


class Collector:
    """Runs the behaviour training and the rollouts for one chunk of tasks."""

    def __init__(self, cfg: CollectConfig, fam, chunk: _Chunk, feats: np.ndarray, progress: tqdm | None):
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

    def _rollouts(self, ckpt: int) -> dict:
        """``n_traj`` stochastic trajectories per task of the current policy, all envs in one batch."""
        venv = self.fam.make_vector_env(self.chunk.task_ids * self.cfg.n_traj)
        seed = int(self.cfg.seed) * 7919 + ckpt * 13 + self.chunk.index
        traj = run_episodes(venv, lambda o, t, tr: self.act(o), self.fam.horizon, seed=seed)
        venv.close()
        traj["task_id"] = np.tile(np.array(self.chunk.task_ids), self.cfg.n_traj)
        traj["checkpoint_id"] = np.full(traj["lengths"].shape, ckpt)
        return traj

    # -- resume ------------------------------------------------------------------------------
    def save_state(self) -> None:
        st = {"step": self.step, "agent": self.agent.state_dict(), "optim": self.agent.optim_state(),
              "buffer": self.buffer.state(), "gen": self.gen.get_state(),
              "kept": {str(k): {f: torch.as_tensor(v) for f, v in tr.items()} for k, tr in self.chunk.kept.items()},
              "recent_returns": torch.tensor(self.recent_returns[-200:], dtype=torch.float64)}
        tmp = f"{self.chunk.state_path}.tmp-{os.getpid()}"
        torch.save(st, tmp)
        os.replace(tmp, self.chunk.state_path)

    def load_state(self) -> None:
        try:
            st = torch.load(self.chunk.state_path, weights_only=True)
            self.agent.load_state_dict(st["agent"])
            self.agent.load_optim_state(st["optim"])
            self.buffer.load_state(st["buffer"])
            self.gen.set_state(st["gen"])
        except Exception as e:
            raise DataError(f"{self.chunk.state_path}: cannot resume from this state file ({e}); "
                            "delete it to restart this chunk") from None
        self.step = int(st["step"])
        self.chunk.kept = {int(k): {f: v.numpy() for f, v in tr.items()} for k, tr in st["kept"].items()}
        self.recent_returns = st["recent_returns"].tolist()

    def run(self) -> dict:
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
                self.chunk.kept[self.step] = self._rollouts(self.step)
            if self.step % state_every == 0 and self.step < cfg.total_steps:
                self.save_state()
        venv.close()
        return self.chunk.kept


def _concat_trajectories(parts: list[dict], has_dense: bool) -> dict[str, np.ndarray]:
    fields = list(storage.TRAJ_FIELDS) + list(storage.INDEX_FIELDS) + (["dense_rewards"] if has_dense else [])
    return {f: np.concatenate([p[f] for p in parts]) for f in fields}


def dataset_path(out_dir: str, family: str, profile: str) -> str:
    return os.path.join(out_dir, f"{family}-{profile}.h5")


def collect(family: str, profile: str | None = None, out_dir: str = "datasets", progress: bool = True,
            **overrides) -> str:
    """Generate (or resume generating) the dataset of ``family`` at ``profile``; return its path."""
    cfg = make_config(family, profile, **overrides)
    path = dataset_path(out_dir, family, cfg.profile)
    if os.path.exists(path):
        existing = storage.load(path, family=family)
        if existing.config != json.loads(json.dumps(dataclasses.asdict(cfg))):
            raise ConfigError(f"{path}: exists with a different config; remove it or choose another --out")
        return path
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    fam = get_family(family, seed=cfg.family_seed, split=cfg.split)
    parts_dir = os.path.join(out_dir, f".{family}-{cfg.profile}.parts")
    os.makedirs(parts_dir, exist_ok=True)
    cfg_path = os.path.join(parts_dir, "config.json")
    cfg_json = json.dumps(dataclasses.asdict(cfg), sort_keys=True, indent=1)
    if os.path.exists(cfg_path):
        with open(cfg_path) as fh:
            if fh.read() != cfg_json:
                raise ConfigError(f"{cfg_path}: an unfinished collection with a different config is there; "
                                  f"remove {parts_dir} to start over")
    else:
        with open(cfg_path + ".tmp", "w") as fh:
            fh.write(cfg_json)
        os.replace(cfg_path + ".tmp", cfg_path)

    all_ids = list(range(fam.n_tasks))
    size = cfg.tasks_per_chunk or fam.n_tasks
    chunks = [_Chunk(k, all_ids[s:s + size], os.path.join(parts_dir, f"chunk{k:03d}.h5"),
                     os.path.join(parts_dir, f"chunk{k:03d}.state.pt"))
              for k, s in enumerate(range(0, fam.n_tasks, size))]
    feats = task_features(fam)
    has_dense = fam.has_dense_reward
    t0 = time.time()
    todo = [c for c in chunks if not os.path.exists(c.part_path)]
    bar = tqdm(total=len(todo) and sum(len(c.task_ids) for c in todo) * cfg.total_steps, unit="env step",
               desc=f"collect {family}/{cfg.profile}", disable=not progress, dynamic_ncols=True)
    for c in todo:
        bar.set_description(f"collect {family}/{cfg.profile} tasks {c.task_ids[0]}-{c.task_ids[-1]}")
        col = Collector(cfg, fam, c, feats, bar)
        if col.step:
            bar.update(col.step * len(c.task_ids))
        kept = col.run()
        traj = _concat_trajectories([kept[k] for k in sorted(kept)], has_dense)
        _save_part(c.part_path, traj)
        if os.path.exists(c.state_path):
            os.remove(c.state_path)
    bar.close()
    parts = [_load_part(c.part_path) for c in chunks]
    traj = _concat_trajectories(parts, has_dense)
    ds = storage.Dataset(
        family=family, profile=cfg.profile, obs_dim=fam.obs_dim, act_dim=fam.act_dim, horizon=fam.horizon,
        task_params=fam.all_task_params(), is_test=np.isin(np.arange(fam.n_tasks), fam.test_tasks),
        trajectories=traj, config=dataclasses.asdict(cfg), split=fam.split_dict(),
        seeds={"family_seed": cfg.family_seed, "seed": cfg.seed},
        meta={"wall_time_s_last_session": round(time.time() - t0, 1), "torch": torch.__version__})
    storage.save(ds, path)
    for c in chunks:
        os.remove(c.part_path)
    os.remove(cfg_path)
    os.rmdir(parts_dir)
    return path


def _save_part(path: str, traj: dict) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    import h5py

    with h5py.File(tmp, "w") as f:
        for k, v in traj.items():
            if k != "mask":
                f.create_dataset(k, data=v)
    os.replace(tmp, path)


def _load_part(path: str) -> dict:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return {k: f[k][()] for k in f}
    except OSError as e:
        raise DataError(f"{path}: unreadable part file ({e}); delete it to redo that chunk") from None
