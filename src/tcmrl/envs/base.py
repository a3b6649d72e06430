"""What every task family shares: action checking, task-parameter validation and the Family object.

A *family* is a distribution over MDPs (tasks) that differ in reward or dynamics. A ``Family`` holds
a fixed, seeded list of ``n_tasks`` task parameters and a seeded train/test split; each task is an
ordinary Gymnasium env whose task can be switched with ``env.unwrapped.set_task(params)``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from tcmrl.errors import ActionError, TaskError

TaskParams = dict[str, np.ndarray]

# MuJoCo facts that the family table needs without importing MuJoCo (tcmrl.envs.mujoco_tasks does).
RAND_FIELDS = ("body_mass", "body_inertia", "dof_damping", "geom_friction")  # randomised in rand-params tasks
HOPPER_XML, WALKER_XML = "hopper.xml", "walker2d_v5.xml"


def check_action(action, act_dim: int) -> np.ndarray:
    """Validate a learner action (shape ``(act_dim,)`` or ``(n, act_dim)``) and clip it to [-1, 1]."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape[-1:] != (act_dim,) or a.ndim not in (1, 2):
        raise ActionError(f"action has shape {a.shape}, expected ({act_dim},) (or (n_envs, {act_dim}))")
    if not np.all(np.isfinite(a)):
        raise ActionError("action contains NaN or inf")
    return np.clip(a, -1.0, 1.0)


def validate_params(params: Mapping, shapes: Mapping[str, tuple[int, ...]], where: str) -> TaskParams:
    """Check that ``params`` has exactly the keys of ``shapes`` with those shapes; return float copies."""
    if not isinstance(params, Mapping):
        raise TaskError(f"{where}: task parameters must be a dict, got {type(params).__name__}")
    missing = sorted(set(shapes) - set(params))
    extra = sorted(set(params) - set(shapes))
    if missing or extra:
        raise TaskError(f"{where}: task parameters missing {missing} / unexpected {extra}")
    out: TaskParams = {}
    for key, shape in shapes.items():
        v = np.array(params[key], dtype=np.float64)
        if v.shape != tuple(shape):
            raise TaskError(f"{where}: task parameter '{key}' has shape {v.shape}, expected {tuple(shape)}")
        if not np.all(np.isfinite(v)):
            raise TaskError(f"{where}: task parameter '{key}' contains NaN or inf")
        out[key] = v
    return out


@dataclass(frozen=True)
class FamilySpec:
    """Static description of a family (SPEC §1). ``sample_params(rng, n)`` draws n task parameters."""

    name: str
    env_id: str
    obs_dim: int
    act_dim: int
    horizon: int
    n_tasks: int
    n_train: int
    sample_params: Callable[[np.random.Generator, int], list[TaskParams]]
    # 1-D summary of a task used for the evenly spaced ("interpolate") split and for plots.
    task_scalar: Callable[[TaskParams], float] | None = None
    task_scalar_name: str = "task parameter"  # what task_scalar measures (plot labels)
    has_dense_reward: bool = False  # sparse family: critic trains on info["dense_reward"]
    make_vector: Callable[[list[TaskParams]], gym.vector.VectorEnv] | None = None
    description: str = ""
    paper_name: str = ""  # the paper's family this one reports against ("" = its own name): reward variants
    defaults_note: str = field(default="", compare=False)


class Family:
    """A seeded set of tasks of one family with a fixed train/test split.

    Parameters
    ----------
    spec: the family's static description.
    seed: seeds the task parameters and the split (never the global numpy state).
    split: ``"random"`` (default; seeded permutation) or ``"interpolate"`` (test tasks evenly spaced
        along the task's 1-D summary, e.g. goal angle or target velocity).
    """

    def __init__(self, spec: FamilySpec, seed: int = 0, split: str = "random"):
        self.spec = spec
        self.seed = int(seed)
        self.split = split
        rng = np.random.default_rng([self.seed, 0x7C3])
        self._params = spec.sample_params(rng, spec.n_tasks)
        n_test = spec.n_tasks - spec.n_train
        if split == "random":
            perm = np.random.default_rng([self.seed, 0x5E1]).permutation(spec.n_tasks)
            test = np.sort(perm[:n_test])
        elif split == "interpolate":
            if spec.task_scalar is None:
                raise TaskError(f"family '{spec.name}' has no 1-D task summary for split='interpolate'")
            order = np.argsort([spec.task_scalar(p) for p in self._params], kind="stable")
            # Evenly spaced ranks strictly inside the range, so test tasks lie between train tasks.
            ranks = np.round((np.arange(n_test) + 1) * spec.n_tasks / (n_test + 1)).astype(int)
            test = np.sort(order[ranks])
        else:
            raise TaskError(f"unknown split '{split}' (expected 'random' or 'interpolate')")
        self.test_tasks: list[int] = [int(i) for i in test]
        test_set = set(self.test_tasks)
        self.train_tasks: list[int] = [i for i in range(spec.n_tasks) if i not in test_set]

    # -- static facts ---------------------------------------------------------------------------
    name = property(lambda self: self.spec.name)
    n_tasks = property(lambda self: self.spec.n_tasks)
    horizon = property(lambda self: self.spec.horizon)
    obs_dim = property(lambda self: self.spec.obs_dim)
    act_dim = property(lambda self: self.spec.act_dim)
    env_id = property(lambda self: self.spec.env_id)
    has_dense_reward = property(lambda self: self.spec.has_dense_reward)

    def __repr__(self) -> str:
        return (f"Family({self.name!r}, seed={self.seed}, split={self.split!r}, "
                f"tasks={len(self.train_tasks)}/{len(self.test_tasks)})")

    def _check_id(self, i) -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TaskError(f"{self.name}: task id must be an integer, got {i!r}")
        if not 0 <= int(i) < self.n_tasks:
            raise TaskError(f"{self.name}: task id {i} out of range [0, {self.n_tasks})")
        return int(i)

    def task_params(self, i: int) -> TaskParams:
        """The parameters of task ``i`` (copies: changing them does not change the family)."""
        return {k: v.copy() for k, v in self._params[self._check_id(i)].items()}

    def all_task_params(self) -> dict[str, np.ndarray]:
        """All tasks' parameters stacked: ``{key: array (n_tasks, *shape)}``."""
        return {k: np.stack([p[k] for p in self._params]) for k in self._params[0]}

    def make_env(self, i: int, **kwargs) -> gym.Env:
        """A Gymnasium env (time limit = horizon) set to task ``i``."""
        return gym.make(self.env_id, task=self.task_params(i), **kwargs)

    def make_vector_env(self, task_ids: Sequence[int]) -> gym.vector.VectorEnv:
        """One sub-env per task id, stepped as one batch (same-step autoreset, ``info['final_obs']``)."""
        ids = [self._check_id(i) for i in task_ids]
        if not ids:
            raise TaskError(f"{self.name}: make_vector_env needs at least one task id")
        params = [self.task_params(i) for i in ids]
        if self.spec.make_vector is not None:
            return self.spec.make_vector(params)
        fns = [(lambda p=p: gym.make(self.env_id, task=p)) for p in params]
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)

    def split_dict(self) -> dict:
        """What is saved with every dataset and run to pin the tasks down."""
        return {"family": self.name, "seed": self.seed, "split": self.split,
                "train_tasks": list(self.train_tasks), "test_tasks": list(self.test_tasks)}
