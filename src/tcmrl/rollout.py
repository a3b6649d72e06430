"""Stepping a batch of task envs in lockstep: shared by data collection and meta-testing."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def vector_step(venv, actions: np.ndarray):
    """Step a same-step-autoreset vector env.

    Returns ``(obs, next_obs, reward, dense_reward, terminated, truncated)`` where ``next_obs`` is the
    true successor (``info['final_obs']`` where an episode ended) and ``obs`` is what to act on next.
    """
    obs, reward, term, trunc, info = venv.step(actions)
    next_obs = np.array(obs, dtype=np.float32, copy=True)
    if "_final_obs" in info:
        for i in np.flatnonzero(info["_final_obs"]):  # only at episode ends
            next_obs[i] = info["final_obs"][i]
    dense = np.asarray(info.get("dense_reward", reward), dtype=np.float64)
    return (np.asarray(obs, np.float32), next_obs, np.asarray(reward, np.float64), dense,
            np.asarray(term, bool), np.asarray(trunc, bool))


def run_episodes(venv, act_fn: Callable[[np.ndarray, int, dict], np.ndarray], horizon: int,
                 seed: int | None = None) -> dict[str, np.ndarray]:
    """One episode in every sub-env, all in lockstep, for at most ``horizon`` steps.

    ``act_fn(obs (n, obs_dim), t, traj)`` returns actions (n, act_dim); ``traj`` holds the arrays
    filled so far (steps < t valid where ``mask``), e.g. for computing a context online.
    Steps after a sub-env's episode ended are masked out (``mask`` False, zeros).
    """
    obs, _ = venv.reset(seed=seed)
    n = obs.shape[0]
    obs_dim = obs.shape[1]
    act_dim = venv.single_action_space.shape[0]
    traj = {
        "observations": np.zeros((n, horizon, obs_dim), np.float32),
        "actions": np.zeros((n, horizon, act_dim), np.float32),
        "rewards": np.zeros((n, horizon), np.float32),
        "dense_rewards": np.zeros((n, horizon), np.float32),
        "next_observations": np.zeros((n, horizon, obs_dim), np.float32),
        "terminated": np.zeros((n, horizon), bool),
        "truncated": np.zeros((n, horizon), bool),
        "mask": np.zeros((n, horizon), bool),
    }
    alive = np.ones(n, bool)
    lengths = np.zeros(n, np.int64)
    obs = np.asarray(obs, np.float32)
    for t in range(horizon):
        actions = np.asarray(act_fn(obs, t, traj), np.float32)
        nxt_act, nxt, r, dense, term, trunc = vector_step(venv, actions)
        trunc = trunc | (t == horizon - 1)
        a = alive
        traj["observations"][a, t] = obs[a]
        traj["actions"][a, t] = np.clip(actions[a], -1, 1)
        traj["rewards"][a, t] = r[a]
        traj["dense_rewards"][a, t] = dense[a]
        traj["next_observations"][a, t] = nxt[a]
        traj["terminated"][a, t] = term[a]
        traj["truncated"][a, t] = trunc[a] & ~term[a]
        traj["mask"][a, t] = True
        lengths[a] += 1
        alive = alive & ~term & ~trunc
        obs = nxt_act
        if not alive.any():
            break
    traj["lengths"] = lengths
    return traj
