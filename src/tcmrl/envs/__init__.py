"""The eight task families of the paper (SPEC §1), as Gymnasium envs with switchable tasks, and two reward
variants in the reference code's form (``*-pearl``: they report against their base family's paper rows).

>>> fam = get_family("cheetah-vel")
>>> fam.n_tasks, fam.horizon, fam.obs_dim, fam.act_dim
(100, 200, 20, 6)
>>> env = fam.make_env(fam.test_tasks[0])          # gymnasium.Env, time limit = horizon
>>> venv = fam.make_vector_env(fam.train_tasks)    # one sub-env per task, one batch

All per-family facts live in ``FAMILIES`` below: the one place to read or change them.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from tcmrl.envs import point
from tcmrl.envs.base import HOPPER_XML, WALKER_XML, Family, FamilySpec, TaskParams, check_action, validate_params
from tcmrl.errors import UnknownFamilyError


def _scalar(key):
    return lambda p: float(p[key][0])


def _angle(p):
    return float(np.arctan2(p["goal"][1], p["goal"][0]) % (2 * np.pi))


def _velocities(rng, n):
    return [{"velocity": np.array([v])} for v in rng.uniform(0.0, 3.0, n)]


def _circle_goals(rng, n):
    return [{"goal": 2.0 * np.array([np.cos(t), np.sin(t)])} for t in rng.uniform(0, 2 * np.pi, n)]


def _directions(rng, n):
    return [{"direction": np.array([t])} for t in rng.uniform(0, 2 * np.pi, n)]


def _point_vector(variant, horizon):
    return lambda params: point.PointRobotVectorEnv(params, variant, horizon)


# MuJoCo is imported on first use only: point-robot work never loads it (~19 MB resident).
def _rand_params(xml):
    def sample(rng, n):
        from tcmrl.envs import mujoco_tasks as mj

        return mj.sample_rand_params(xml, rng, n)

    return sample


def _mass_scalar(xml):
    def scalar(p):
        from tcmrl.envs import mujoco_tasks as mj

        return float(np.log(p["body_mass"].sum() / mj.model_defaults(xml)["body_mass"].sum()))

    return scalar


FAMILIES: dict[str, FamilySpec] = {s.name: s for s in [
    FamilySpec("point-robot", "tcmrl/PointRobot-v0", 2, 2, 20, 100, 80,
               point.sample_semicircle_goals, _angle, "goal angle (rad)", make_vector=_point_vector("dense", 20),
               description="goal on the unit semicircle; reward -||s - g||"),
    FamilySpec("sparse-point-robot", "tcmrl/SparsePointRobot-v0", 2, 2, 20, 100, 80,
               point.sample_semicircle_goals, _angle, "goal angle (rad)", has_dense_reward=True,
               make_vector=_point_vector("sparse", 20),
               description="goal on the unit semicircle; reward 1 - d/0.2 within d <= 0.2"),
    FamilySpec("sparse-point-robot-pearl", "tcmrl/SparsePointRobotPearl-v0", 2, 2, 20, 100, 80,
               point.sample_semicircle_goals, _angle, "goal angle (rad)", has_dense_reward=True,
               make_vector=_point_vector("sparse-pearl", 20), paper_name="sparse-point-robot",
               description="Sparse-Point-Robot with PEARL's reward 1 - d within d <= 0.2 (a variant)"),
    FamilySpec("point-robot-wind", "tcmrl/PointRobotWind-v0", 2, 2, 25, 50, 40,
               point.sample_winds, _scalar("wind"), "wind, x component", make_vector=_point_vector("wind", 25),
               description="wind w ~ U(-0.05, 0.05)^2, goal (1, 0)"),
    FamilySpec("cheetah-vel", "tcmrl/CheetahVel-v0", 20, 6, 200, 100, 80, _velocities,
               _scalar("velocity"), "target velocity", description="target velocity v* ~ U(0, 3)"),
    FamilySpec("hopper-rand-params", "tcmrl/HopperRandParams-v0", 11, 3, 200, 40, 30,
               _rand_params(HOPPER_XML), _mass_scalar(HOPPER_XML), "log total-mass ratio",
               description="mass/inertia/friction x1.5^U(-3,3), damping x1.3^U(-3,3)"),
    FamilySpec("walker-rand-params", "tcmrl/WalkerRandParams-v0", 17, 6, 200, 40, 30,
               _rand_params(WALKER_XML), _mass_scalar(WALKER_XML), "log total-mass ratio",
               description="mass/inertia/friction x1.5^U(-3,3), damping x1.3^U(-3,3)"),
    FamilySpec("ant-goal", "tcmrl/AntGoal-v0", 29, 8, 200, 40, 30, _circle_goals,
               lambda p: float(np.arctan2(p["goal"][1], p["goal"][0]) % (2 * np.pi)), "goal angle (rad)",
               description="goal on the circle of radius 2"),
    FamilySpec("humanoid-dir", "tcmrl/HumanoidDir-v0", 348, 17, 200, 40, 30, _directions,
               _scalar("direction"), "walking direction (rad)", description="walking direction angle U(0, 2pi)"),
    FamilySpec("humanoid-dir-pearl", "tcmrl/HumanoidDirPearl-v0", 348, 17, 200, 40, 30, _directions,
               _scalar("direction"), "walking direction (rad)", paper_name="humanoid-dir",
               description="Humanoid-Dir with the reference code's progress weight, 5x ours (a variant)"),
]}

_ENTRY = {
    "point-robot": ("tcmrl.envs.point:PointRobotEnv", {"variant": "dense"}),
    "sparse-point-robot": ("tcmrl.envs.point:PointRobotEnv", {"variant": "sparse"}),
    "sparse-point-robot-pearl": ("tcmrl.envs.point:PointRobotEnv", {"variant": "sparse-pearl"}),
    "point-robot-wind": ("tcmrl.envs.point:PointRobotEnv", {"variant": "wind"}),
    "cheetah-vel": ("tcmrl.envs.mujoco_tasks:CheetahVelEnv", {}),
    "hopper-rand-params": ("tcmrl.envs.mujoco_tasks:HopperRandParamsEnv", {}),
    "walker-rand-params": ("tcmrl.envs.mujoco_tasks:WalkerRandParamsEnv", {}),
    "ant-goal": ("tcmrl.envs.mujoco_tasks:AntGoalEnv", {}),
    "humanoid-dir": ("tcmrl.envs.mujoco_tasks:HumanoidDirEnv", {}),
    "humanoid-dir-pearl": ("tcmrl.envs.mujoco_tasks:HumanoidDirPearlEnv", {}),
}
for _name, (_entry, _kw) in _ENTRY.items():
    _spec = FAMILIES[_name]
    if _spec.env_id not in gym.registry:
        gym.register(_spec.env_id, entry_point=_entry, max_episode_steps=_spec.horizon, kwargs=_kw)


def family_names() -> list[str]:
    return list(FAMILIES)


def paper_family(name: str) -> str:
    """The paper's family whose rows a family reproduces (a reward variant shares its base family's rows)."""
    spec = FAMILIES.get(name)
    return (spec.paper_name or name) if spec is not None else name


def get_family(name: str, seed: int = 0, split: str = "random") -> Family:
    """The family ``name`` with tasks and split drawn from ``seed`` (see ``Family``)."""
    if name not in FAMILIES:
        raise UnknownFamilyError(f"unknown family '{name}'; choose one of: {', '.join(FAMILIES)}")
    return Family(FAMILIES[name], seed=seed, split=split)


__all__ = ["FAMILIES", "Family", "FamilySpec", "TaskParams", "check_action", "family_names",
           "get_family", "paper_family", "validate_params"]
