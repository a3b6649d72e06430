"""Point-robot families (numpy): Point-Robot, Sparse-Point-Robot, Point-Robot-Wind (SPEC §1).

The robot starts at (0, 0) and moves ``s' = s + 0.1·a (+ w)``; the observation is its position.
Rewards are computed on the new position s'. The physics below works on batches, so the single
env and the vector env run the very same code.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from tcmrl.envs.base import check_action, validate_params

STEP_SCALE = 0.1
GOAL_RADIUS = 0.2  # sparse family: reward only within this distance of the goal
WIND_GOAL = np.array([1.0, 0.0])
# "sparse": 1 - d/0.2 within the radius (FOCAL/IDAQ code, SPEC default); "sparse-pearl": 1 - d within it
# (PEARL's code, which made the paper's data: SPEC §7; Table 9's 7.24 looks like this one).
VARIANTS = ("dense", "sparse", "sparse-pearl", "wind")
SPARSE = ("sparse", "sparse-pearl")
PARAM_SHAPES = {"dense": {"goal": (2,)}, "sparse": {"goal": (2,)}, "sparse-pearl": {"goal": (2,)},
                "wind": {"wind": (2,)}}


def point_dynamics(pos: np.ndarray, action: np.ndarray, wind: np.ndarray) -> np.ndarray:
    return pos + STEP_SCALE * action + wind


def dense_reward(pos: np.ndarray, goal: np.ndarray) -> np.ndarray:
    return -np.linalg.norm(pos - goal, axis=-1)


def sparse_reward(pos: np.ndarray, goal: np.ndarray, form: str = "sparse") -> np.ndarray:
    """Zero outside ``GOAL_RADIUS``; inside it 1 - d/0.2 (``form="sparse"``) or 1 - d ("sparse-pearl")."""
    d = np.linalg.norm(pos - goal, axis=-1)
    inside = 1.0 - d / GOAL_RADIUS if form == "sparse" else 1.0 - d
    return np.where(d <= GOAL_RADIUS, inside, 0.0)


def _goal_wind(variant: str, params: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    n = len(params)
    if variant == "wind":
        return np.tile(WIND_GOAL, (n, 1)), np.stack([p["wind"] for p in params])
    return np.stack([p["goal"] for p in params]), np.zeros((n, 2))


def _step_batch(variant, pos, action, goal, wind):
    new = point_dynamics(pos, action, wind)
    dense = dense_reward(new, goal)
    reward = sparse_reward(new, goal, variant) if variant in SPARSE else dense
    return new, reward, dense


class PointRobotEnv(gym.Env):
    """One point-robot task. ``variant``: 'dense' (Point-Robot), 'sparse', 'sparse-pearl' or 'wind'.

    The sparse variant returns the sparse reward and puts the dense one in ``info['dense_reward']``
    (the critic trains on the dense reward, context and reported returns use the sparse one).
    """

    metadata = {"render_modes": []}

    def __init__(self, task: dict | None = None, variant: str = "dense"):
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}")
        self.variant = variant
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._pos = np.zeros(2)
        self.set_task(task if task is not None else {k: np.zeros(s) for k, s in self.param_shapes.items()})

    @property
    def param_shapes(self):
        return PARAM_SHAPES[self.variant]

    def set_task(self, params: dict) -> None:
        self.task = validate_params(params, self.param_shapes, f"PointRobotEnv[{self.variant}].set_task")
        goal, wind = _goal_wind(self.variant, [self.task])
        self._goal, self._wind = goal[0], wind[0]

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._pos = np.zeros(2)
        return self._pos.astype(np.float32), {}

    def step(self, action):
        a = check_action(action, 2)
        if a.ndim != 1:
            raise ValueError("PointRobotEnv.step takes one action of shape (2,)")
        self._pos, r, dense = _step_batch(self.variant, self._pos[None], a[None], self._goal[None],
                                          self._wind[None])
        self._pos = self._pos[0]
        info = {"dense_reward": float(dense[0])} if self.variant in SPARSE else {}
        return self._pos.astype(np.float32), float(r[0]), False, False, info


class PointRobotVectorEnv(gym.vector.VectorEnv):
    """All tasks of a point family stepped as one numpy batch.

    Same contract as ``gymnasium.vector.SyncVectorEnv`` with same-step autoreset: an episode ends by
    truncation after ``horizon`` steps, the returned observation is then the reset one and the last
    one is in ``info['final_obs']`` (with mask ``info['_final_obs']``).
    """

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, params: list[dict], variant: str, horizon: int):
        self.variant = variant
        self.horizon = horizon
        self.num_envs = len(params)
        checked = [validate_params(p, PARAM_SHAPES[variant], "PointRobotVectorEnv") for p in params]
        self._goal, self._wind = _goal_wind(variant, checked)
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self._pos = np.zeros((self.num_envs, 2))
        self._t = np.zeros(self.num_envs, dtype=np.int64)

    def reset(self, *, seed=None, options=None):
        self._pos = np.zeros((self.num_envs, 2))
        self._t[:] = 0
        return self._pos.astype(np.float32), {}

    def step(self, actions):
        a = check_action(actions, 2)
        if a.shape != (self.num_envs, 2):
            from tcmrl.errors import ActionError

            raise ActionError(f"actions have shape {a.shape}, expected ({self.num_envs}, 2)")
        self._pos, reward, dense = _step_batch(self.variant, self._pos, a, self._goal, self._wind)
        self._t += 1
        truncated = self._t >= self.horizon
        terminated = np.zeros(self.num_envs, dtype=bool)
        obs = self._pos.astype(np.float32)
        info: dict = {}
        if self.variant in SPARSE:
            info["dense_reward"] = dense
        if truncated.any():
            final = np.empty(self.num_envs, dtype=object)
            for i in np.flatnonzero(truncated):  # only on the last step: one small loop per episode
                final[i] = obs[i].copy()
            info["final_obs"], info["_final_obs"] = final, truncated.copy()
            self._pos[truncated] = 0.0
            self._t[truncated] = 0
            obs = self._pos.astype(np.float32)
        return obs, reward.astype(np.float64), terminated, truncated, info


def sample_semicircle_goals(rng: np.random.Generator, n: int) -> list[dict]:
    angle = rng.uniform(0.0, np.pi, size=n)
    return [{"goal": np.array([np.cos(t), np.sin(t)])} for t in angle]


def sample_winds(rng: np.random.Generator, n: int) -> list[dict]:
    return [{"wind": w} for w in rng.uniform(-0.05, 0.05, size=(n, 2))]
