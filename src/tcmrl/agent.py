"""A trained agent: the encoder, the method's modules and the actor-critic, rebuilt from a run.

``Agent.load(run_dir)`` reads ``config.json``, ``split.json`` and ``checkpoint.pt`` (weights only):
no dataset is read and nothing is written, so a run directory copied to another machine can be
meta-tested there (``evaluation.meta_test(agent, family, tasks)``). ``Agent.build(cfg, obs_dim,
act_dim)`` makes the untrained agent that the Trainer starts from.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np
import torch

from tcmrl.config import TrainConfig, load_config
from tcmrl.context import infer
from tcmrl.device import make_generator, resolve_device
from tcmrl.errors import ConfigError
from tcmrl.methods import ContextMethod, get_method
from tcmrl.nets import ContextEncoder
from tcmrl.rl import ActorCritic

CHECKPOINT = "checkpoint.pt"
SPLIT = "split.json"  # the family's task split of the run's dataset: {"seed", "split", "test_tasks"}
RUN_INFO = "run.json"  # where the run's data is and where the run came from (``write_run_info``)


@dataclass
class Agent:
    cfg: TrainConfig
    encoder: ContextEncoder
    method: ContextMethod
    ac: ActorCritic
    device: torch.device = torch.device("cpu")

    @classmethod
    def build(cls, cfg: TrainConfig, obs_dim: int, act_dim: int, device=None) -> Agent:
        """``device``: a torch.device or name (default: ``cfg.device``, resolved by ``tcmrl.device``)."""
        dev = resolve_device(cfg.device) if device is None else resolve_device(str(device), "--device")
        with torch.random.fork_rng(devices=[]):  # initial weights depend on the seed only (made on the CPU)
            torch.manual_seed(cfg.seed)
            encoder = ContextEncoder.from_config(cfg, obs_dim, act_dim)
            ac = ActorCritic(obs_dim, act_dim, cfg.latent, cfg.hidden, cfg.n_hidden, cfg.alpha_init)
            method = get_method(cfg.method)(cfg, obs_dim, act_dim)
        return cls(cfg, encoder.to(dev), method.to(dev), ac.to(dev), dev)

    @classmethod
    def load(cls, run_dir: str, device=None, test_variant: str | None = None) -> Agent:
        """The agent of ``run_dir`` at its last checkpoint, on ``device`` (default: the run's ``device``);
        ``test_variant``: configured as that test-time variant of its method (``config.test_time_variant``)."""
        from tcmrl.config import test_time_variant
        from tcmrl.envs import get_family

        cfg = load_config(os.path.join(run_dir, "config.json"))
        if test_variant is not None:
            cfg = test_time_variant(cfg, test_variant)
        fam = get_family(cfg.family, **read_split(run_dir, cfg))
        agent = cls.build(cfg, fam.obs_dim, fam.act_dim, device)
        st = read_checkpoint(run_dir, agent.device)
        try:
            agent.load_state(st)
        except Exception as e:
            raise ConfigError(f"{os.path.join(run_dir, CHECKPOINT)}: does not fit config.json "
                              f"({type(e).__name__}: {e})") from None
        agent.step = int(st["step"])
        return agent

    def modules(self) -> dict:
        return {"encoder": self.encoder, "ac": self.ac, "method": self.method}

    def load_state(self, st: dict) -> None:
        for k, mod in self.modules().items():
            mod.load_state_dict(st[k])
        self.method.load_extra_state(st.get("method_extra", {}))

    @property
    def latent(self) -> int:
        return self.encoder.latent

    @torch.no_grad()
    def context(self, fields: dict, mask: torch.Tensor, dims) -> torch.Tensor:
        """The context of offline transitions (``tcmrl.context.infer``), without encoder noise."""
        return infer(self.encoder, self.method, fields, mask, dims)[1]

    def tensor(self, x, dtype=torch.float32) -> torch.Tensor:
        """``x`` (array-like) as a tensor on the agent's device."""
        return torch.as_tensor(np.asarray(x), dtype=dtype, device=self.device)

    @torch.no_grad()
    def act(self, obs, c: torch.Tensor, deterministic: bool = False, generator=None) -> torch.Tensor:
        """Actions on the agent's device for observations ``obs`` (array-like, (n, obs_dim)) and contexts ``c``."""
        return self.ac.act(torch.cat([self.tensor(obs), c], -1), deterministic, generator)

    def act_numpy(self, obs, c: torch.Tensor, deterministic: bool = False, generator=None) -> np.ndarray:
        return self.act(obs, c, deterministic, generator).cpu().numpy()


def read_checkpoint(run_dir: str, device=None) -> dict:
    """The run's checkpoint (weights only), its tensors on ``device`` (default: as saved)."""
    from tcmrl.files import load_weights

    path = os.path.join(run_dir, CHECKPOINT)
    if not os.path.exists(path):
        raise ConfigError(f"{run_dir}: no {CHECKPOINT} (not trained yet?)")
    return load_weights(path, map_location=device)


def write_run_info(run_dir: str, data_path: str, resumed: bool, summary: dict | None = None,
                   start: dict | None = None) -> None:
    """``run.json``: the dataset as an absolute path, a path relative to the run and a content fingerprint
    (so a moved run still finds its data, and a different file is refused), the dataset's ``summary``
    (family, profile, average return: the report's Table 9 for a run whose dataset is not on this machine),
    and the provenance of every start of the run (versions, git commit, command line, and ``start``: the
    matmul precision it really runs at)."""
    from tcmrl.data.storage import fingerprint
    from tcmrl.files import write_json
    from tcmrl.provenance import provenance

    path = os.path.join(run_dir, RUN_INFO)
    info = {}
    if resumed and os.path.exists(path):
        try:
            with open(path) as fh:
                info = json.load(fh)
        except (OSError, ValueError):
            info = {}
    absolute = os.path.abspath(data_path)
    info["data"] = {"path": data_path, "absolute": absolute, "relative_to_run": os.path.relpath(absolute, run_dir),
                    "fingerprint": fingerprint(absolute), **({"summary": summary} if summary else {})}
    info.setdefault("starts", []).append({**provenance(), **(start or {})})
    write_json(path, info)


def recorded_data(run_dir: str) -> dict:
    """``run.json``'s record of the run's dataset (path, fingerprint, summary); {} for a run without one."""
    try:
        with open(os.path.join(run_dir, RUN_INFO)) as fh:
            info = json.load(fh).get("data", {})
    except (OSError, ValueError, AttributeError):
        return {}
    return info if isinstance(info, dict) else {}


def check_same_data(run_dir: str, data_path: str | None) -> None:
    """Refuse to resume a run on a dataset whose content differs from the one it started on: one run trained
    on two datasets is no experiment. A dataset remade on a fresh machine with the same command and seed
    passes when collection reproduces it bit for bit (its fingerprint is over the arrays' checksums)."""
    from tcmrl.data.storage import has_fingerprint

    rec = recorded_data(run_dir)
    want = rec.get("fingerprint")
    if want and data_path and not has_fingerprint(data_path, want):
        raise ConfigError(f"{data_path}: not the dataset run {run_dir} started on (fingerprint differs from "
                          f"{os.path.join(run_dir, RUN_INFO)}){_cpu_hint(rec, data_path)}; resume on that file or "
                          f"start a new run")


def _cpu_hint(rec: dict, data_path: str) -> str:
    """Why a remade dataset can differ: the kinds of CPU that collected the run's file and this one, if known."""
    from tcmrl.data.storage import read_meta

    was = (rec.get("summary") or {}).get("written_on", {}).get("capability")
    now = (read_meta(data_path).get("cpu") or {}).get("capability")
    if was and now and was != now:
        return (f"; the run's dataset was collected on an {was} CPU, this one on an {now} CPU, and float32 "
                f"collection reproduces only within one kind (docs/data.md)")
    if not was:  # runs started before session 16 did not record it
        return (f"; if it was remade on another kind of CPU than the run's dataset (this one: {now or 'unknown'}), "
                f"its content differs: float32 collection reproduces only within one kind (docs/data.md)")
    return ""


def resolve_data(run_dir: str, cfg: TrainConfig, override: str | None = None) -> str:
    """The run's dataset file: ``override`` if given, else the first of the configured path, its absolute
    path and its path relative to the run that exists and has the recorded content (``run.json``)."""
    from tcmrl.data.storage import has_fingerprint

    info = recorded_data(run_dir)
    want = info.get("fingerprint")
    if override:
        if not os.path.isfile(override):
            raise ConfigError(f"--data {override}: no such dataset file")
        if want and not has_fingerprint(override, want):
            raise ConfigError(f"--data {override}: not the dataset run {run_dir} was trained on (content differs)")
        return override
    candidates = [cfg.data, info.get("absolute"),
                  os.path.join(run_dir, info["relative_to_run"]) if info.get("relative_to_run") else None]
    for c in dict.fromkeys(c for c in candidates if c):
        if os.path.isfile(c) and (not want or has_fingerprint(c, want)):
            return c
    raise ConfigError(f"{run_dir}: cannot find its dataset (tried {', '.join(c for c in candidates if c)}); "
                      "pass --data PATH")


def load_run_data(run_dir: str, cfg: TrainConfig, override: str | None = None):
    """The dataset the run trained on, as it trained on it: its file (``resolve_data``) and its part
    (``data_first_checkpoint``, ``data_last_checkpoint``, ``data_traj_per_checkpoint``)."""
    from tcmrl.data import load

    ds = load(resolve_data(run_dir, cfg, override), family=cfg.family)
    return ds.with_checkpoints(*cfg.data_selection)


def read_split(run_dir: str, cfg: TrainConfig) -> dict:
    """``get_family`` arguments of the run's task split: from ``split.json`` (written by the Trainer), or,
    for runs made before it existed, from the dataset file's attributes."""
    path = os.path.join(run_dir, SPLIT)
    if os.path.exists(path):
        with open(path) as fh:
            sp = json.load(fh)
    else:
        from tcmrl.data.storage import read_split as dataset_split

        sp = dataset_split(resolve_data(run_dir, cfg))
    return {"seed": int(sp.get("seed", 0)), "split": str(sp.get("split", "random"))}


class MetaPolicy:
    """A trained agent acting in n tasks at once, keeping each task's running context (paper Algorithm 2).

    ``reset(n)`` forgets every task's transitions; ``act(obs)`` acts on the context of everything observed
    so far in each task; ``observe(obs, action, reward, next_obs)`` adds one step of each task (``valid``:
    which tasks have a step, e.g. after an early termination). ``context()`` is the current (n, z)
    context. Nothing is read from a dataset: the context comes only from what is observed here.
    """

    def __init__(self, agent: Agent, seed: int = 0):
        from tcmrl.context import RunningContext

        self.agent = agent
        self._running_cls = RunningContext
        self.generator = make_generator(agent.device, seed)
        self.running = None

    def reset(self, n: int, capacity: int = 1024) -> None:
        self.running = self._running_cls(self.agent.method, n, capacity, self.agent.latent, self.agent.device)

    def _need(self):
        if self.running is None:
            raise ConfigError("MetaPolicy: call reset(n) before act/observe")
        return self.running

    def context(self) -> torch.Tensor:
        return self._need().value()

    def count(self) -> torch.Tensor:
        """Transitions observed per task so far."""
        return self._need().count()

    def act(self, obs, deterministic: bool = False, context: torch.Tensor | None = None):
        """Actions (n, act_dim) as a numpy array; ``context`` overrides the running one (e.g. held fixed)."""
        c = self.context() if context is None else context
        return self.agent.act_numpy(obs, c, deterministic, self.generator)

    @torch.no_grad()
    def observe(self, obs, action, reward, next_obs, valid=None) -> None:
        from tcmrl.context import encode

        t = self.agent.tensor
        fields = {"obs": t(obs), "act": t(action), "ctx_rew": t(reward).reshape(-1, 1), "next_obs": t(next_obs)}
        n = fields["obs"].shape[0]
        v = torch.ones(n, dtype=torch.bool, device=self.agent.device) if valid is None else t(valid, torch.bool)
        self._need().add(encode(self.agent.encoder, fields), v)


def load_run(run_dir: str, seed: int = 0, device=None) -> MetaPolicy:
    """The meta-policy of a trained run (``Agent.load``): ``reset(n)``, ``act``, ``observe``."""
    return MetaPolicy(Agent.load(run_dir, device), seed)
