"""MuJoCo task families on the Gymnasium v5 models and the official ``mujoco`` bindings (SPEC §1).

Each env is a ``gymnasium.envs.mujoco.MujocoEnv`` (so ``env.unwrapped.model`` / ``.data`` are there)
with the learner's actions in [-1, 1] scaled onto the actuators' control range, and a task that can
be switched with ``set_task``. Rewards and terminations follow the reference (PEARL/CSRO) envs;
see docs/families.md for every deviation.
"""

from __future__ import annotations

import os
import warnings
from functools import cache

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from tcmrl.envs.base import HOPPER_XML, RAND_FIELDS, WALKER_XML, check_action, validate_params

ASSETS = os.path.join(os.path.dirname(gym.__file__), "envs", "mujoco", "assets")


def _mujoco_warning(msg: str) -> None:
    # Gymnasium's half_cheetah.xml uses `settotalmass`, which MuJoCo >= 3.3 still applies but warns
    # about at every compile; the masses are as intended (total 14), so only that warning is dropped.
    if "settotalmass" not in msg:
        warnings.warn(f"MuJoCo: {msg}", RuntimeWarning, stacklevel=2)


if mujoco.get_mju_user_warning() is None:  # never replace a handler the user installed
    mujoco.set_mju_user_warning(_mujoco_warning)

LOG_SCALE_LIMIT = 3.0  # PEARL's rand-params recipe: multipliers base**U(-3, 3)
RAND_BASES = {"body_mass": 1.5, "body_inertia": 1.5, "dof_damping": 1.3, "geom_friction": 1.5}


@cache
def model_defaults(xml: str) -> dict[str, np.ndarray]:
    """The model's default values of the randomised fields (read once from the XML)."""
    m = mujoco.MjModel.from_xml_path(os.path.join(ASSETS, xml))
    return {f: np.array(getattr(m, f), dtype=np.float64) for f in RAND_FIELDS}


@cache
def model_timestep(xml: str) -> float:
    return float(mujoco.MjModel.from_xml_path(os.path.join(ASSETS, xml)).opt.timestep)


def sample_rand_params(xml: str, rng: np.random.Generator, n: int) -> list[dict]:
    d = model_defaults(xml)
    return [{f: d[f] * RAND_BASES[f] ** rng.uniform(-LOG_SCALE_LIMIT, LOG_SCALE_LIMIT, d[f].shape)
             for f in RAND_FIELDS} for _ in range(n)]


class TaskMujocoEnv(MujocoEnv):
    """Common machinery; subclasses define the observation, reward, termination and task."""

    xml: str
    frame_skip: int
    obs_dim: int
    reset_noise: tuple[str, float, float]  # (kind of qvel noise, qpos scale, qvel scale)
    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tracking"]}

    def __init__(self, task: dict | None = None, render_mode: str | None = None):
        obs_space = gym.spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float64)
        fps = int(np.round(1.0 / (model_timestep(self.xml) * self.frame_skip)))
        self.metadata = dict(type(self).metadata, render_fps=fps)  # MujocoEnv checks it against dt
        MujocoEnv.__init__(self, os.path.join(ASSETS, self.xml), self.frame_skip, obs_space,
                           render_mode=render_mode, default_camera_config={"distance": 4.0})
        lo, hi = self.model.actuator_ctrlrange.T.copy()
        self._ctrl_lo, self._ctrl_hi = lo, hi
        self.act_dim = lo.shape[0]
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.act_dim,), np.float32)
        self.set_task(task if task is not None else self.default_task())

    # -- task -------------------------------------------------------------------------------------
    def param_shapes(self) -> dict[str, tuple[int, ...]]:
        raise NotImplementedError

    def default_task(self) -> dict:
        return {k: np.zeros(s) for k, s in self.param_shapes().items()}

    def set_task(self, params: dict) -> None:
        self.task = validate_params(params, self.param_shapes(), f"{type(self).__name__}.set_task")

    # -- dynamics ---------------------------------------------------------------------------------
    def scale_action(self, a: np.ndarray) -> np.ndarray:
        return self._ctrl_lo + 0.5 * (a + 1.0) * (self._ctrl_hi - self._ctrl_lo)

    def step(self, action):
        a = check_action(action, self.act_dim)
        if a.ndim != 1:
            raise ValueError(f"{type(self).__name__}.step takes one action of shape ({self.act_dim},)")
        ctrl = self.scale_action(a)
        before = self._before_step()
        self.do_simulation(ctrl, self.frame_skip)
        reward, info = self._reward(before, ctrl)
        terminated = self._terminated()
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), float(reward), bool(terminated), False, info

    def reset_model(self):
        kind, pos_s, vel_s = self.reset_noise
        qpos = self.init_qpos + self.np_random.uniform(-pos_s, pos_s, self.model.nq)
        if kind == "normal":
            qvel = self.init_qvel + vel_s * self.np_random.standard_normal(self.model.nv)
        else:
            qvel = self.init_qvel + self.np_random.uniform(-vel_s, vel_s, self.model.nv)
        self.set_state(qpos, qvel)
        return self._get_obs()

    def _before_step(self):
        return self.data.qpos[0]

    def _terminated(self) -> bool:
        return False


class RandParamsEnv(TaskMujocoEnv):
    """PEARL's rand-params: masses, inertias, damping and friction scaled per task."""

    def __init__(self, task: dict | None = None, render_mode: str | None = None):
        self._defaults = model_defaults(self.xml)
        super().__init__(task, render_mode)

    def param_shapes(self):
        return {f: v.shape for f, v in self._defaults.items()}

    def default_task(self) -> dict:
        return {f: v.copy() for f, v in self._defaults.items()}

    def set_task(self, params: dict) -> None:
        super().set_task(params)
        for f in RAND_FIELDS:
            getattr(self.model, f)[:] = self.task[f]

    def _get_obs(self):
        qvel = np.clip(self.data.qvel, -10.0, 10.0)
        return np.concatenate([self.data.qpos[1:], qvel])

    def _reward(self, x_before, ctrl):
        forward = (self.data.qpos[0] - x_before) / self.dt
        ctrl_cost = 1e-3 * np.square(ctrl).sum()
        return forward + 1.0 - ctrl_cost, {"x_velocity": forward}


class HopperRandParamsEnv(RandParamsEnv):
    xml, frame_skip, obs_dim = HOPPER_XML, 8, 11  # 8 x 0.002 s = 0.016 s per step (reference)
    reset_noise = ("uniform", 5e-3, 5e-3)

    def _terminated(self):
        s = self.state_vector()
        z, angle = self.data.qpos[1:3]
        healthy = np.isfinite(s).all() and (np.abs(s[2:]) < 100).all() and z > 0.7 and abs(angle) < 0.2
        return not healthy


class WalkerRandParamsEnv(RandParamsEnv):
    xml, frame_skip, obs_dim = WALKER_XML, 10, 17  # 10 x 0.002 s = 0.02 s per step
    reset_noise = ("uniform", 5e-3, 5e-3)

    def _terminated(self):
        z, angle = self.data.qpos[1:3]
        return not (0.8 < z < 2.0 and -1.0 < angle < 1.0)


class CheetahVelEnv(TaskMujocoEnv):
    """Half-Cheetah-Vel: run at a target forward velocity v* (task parameter ``velocity``)."""

    xml, frame_skip, obs_dim = "half_cheetah.xml", 5, 20
    reset_noise = ("normal", 0.1, 0.1)

    def param_shapes(self):
        return {"velocity": (1,)}

    def _get_obs(self):
        return np.concatenate([self.data.qpos[1:], self.data.qvel, self.data.body("torso").xpos])

    def _reward(self, x_before, ctrl):
        v = (self.data.qpos[0] - x_before) / self.dt
        return -abs(v - self.task["velocity"][0]) - 0.05 * np.square(ctrl).sum(), {"x_velocity": v}


class AntGoalEnv(TaskMujocoEnv):
    """Ant-Goal: reach a goal on the circle of radius 2 (task parameter ``goal``)."""

    xml, frame_skip, obs_dim = "ant.xml", 5, 29
    reset_noise = ("normal", 0.1, 0.1)

    def param_shapes(self):
        return {"goal": (2,)}

    def _get_obs(self):
        return np.concatenate([self.data.qpos, self.data.qvel])

    def _before_step(self):
        return None

    def _reward(self, _, ctrl):
        xy = self.data.body("torso").xpos[:2]
        goal_reward = -np.abs(xy - self.task["goal"]).sum()
        contact = 5e-4 * np.square(np.clip(self.data.cfrc_ext, -1.0, 1.0)).sum()
        return goal_reward - 0.1 * np.square(ctrl).sum() - contact, {"goal_distance": -goal_reward}


class HumanoidDirEnv(TaskMujocoEnv):
    """Humanoid-Dir: walk in a direction given by an angle (task parameter ``direction``)."""

    xml, frame_skip, obs_dim = "humanoid.xml", 5, 348  # v5 observation (v4/rlkit: 376), see docs
    reset_noise = ("uniform", 1e-2, 1e-2)

    def param_shapes(self):
        return {"direction": (1,)}

    def _get_obs(self):
        d = self.data
        # Gymnasium v5 layout: qpos[2:], qvel, cinert, cvel, qfrc_actuator, cfrc_ext, without world body.
        return np.concatenate([d.qpos[2:], d.qvel, d.cinert[1:].ravel(), d.cvel[1:].ravel(),
                               d.qfrc_actuator[6:], d.cfrc_ext[1:].ravel()])

    def _com(self):
        m = self.model.body_mass[:, None]
        return (m * self.data.xipos).sum(0)[:2] / m.sum()

    def _before_step(self):
        return self._com()

    def _progress_seconds(self) -> float:
        return self.dt  # SPEC §1: progress per second of the step (0.015 s)

    def _reward(self, com_before, ctrl):
        theta = self.task["direction"][0]
        direction = np.array([np.cos(theta), np.sin(theta)])
        progress = 0.25 * direction @ (self._com() - com_before) / self._progress_seconds()
        impact = min(5e-7 * np.square(self.data.cfrc_ext).sum(), 10.0)
        reward = progress - 0.1 * np.square(ctrl).sum() - impact + 5.0
        return reward, {"progress": progress}

    def _terminated(self):
        return not (1.0 < self.data.qpos[2] < 2.0)


class HumanoidDirPearlEnv(HumanoidDirEnv):
    """Humanoid-Dir with the reference code's progress weight (family ``humanoid-dir-pearl``, a variant).

    PEARL's ``HumanoidDirEnv`` (which CSRO's and FOCAL's code reuse) divides the centre-of-mass displacement
    by the model timestep (0.003 s), not by the step length (5 x 0.003 s): its progress term is 5x ours,
    1.25 per m/s. Everything else (observation, other reward terms, termination, tasks) is Humanoid-Dir's.
    """

    def _progress_seconds(self) -> float:
        return float(self.model.opt.timestep)
