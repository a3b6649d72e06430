"""Meta-testing (paper Algorithm 2, SPEC §5): adapt to each task from the transitions collected in it.

All tasks roll out together through one vector env, with one encoder and one policy forward per step.

Online protocol, per task: ``adapt_episodes`` episodes in which the first ``explore_steps`` (t_r)
collected steps use uniform random actions and the rest the stochastic policy pi(a | s, c), with c the
mean of e(h^t) over every transition collected in the task so far (previous episodes included, and
updated after every step); then c from all collected transitions and one deterministic evaluation
rollout. Reported: the final evaluation return, the return of every episode (adaptation curve) and
the context of every episode. Offline-context protocol: c from one trajectory of the task's offline
data, then the deterministic rollout.
"""

from __future__ import annotations

import numpy as np
import torch

from tcmrl.rollout import run_episodes


def _encode(encoder, traj, t=None):
    sl = slice(None) if t is None else t
    f = {k: torch.as_tensor(traj[k][:, sl]) for k in ("observations", "actions", "rewards", "next_observations")}
    return encoder(f["observations"], f["actions"], f["rewards"][..., None], f["next_observations"])


@torch.no_grad()
def meta_test(encoder, ac, fam, task_ids, adapt_episodes: int = 2, explore_steps: int = -1, seed: int = 0) -> dict:
    """Online adaptation on ``task_ids`` (one batch). Returns per-task arrays (see module doc)."""
    task_ids = [int(i) for i in task_ids]
    n, H = len(task_ids), fam.horizon
    t_r = H if explore_steps < 0 else explore_steps
    z = encoder.net[-1].out_features
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    venv = fam.make_vector_env(task_ids)
    sum_c = torch.zeros(n, z)
    count = torch.zeros(n)
    ep_returns, ep_contexts, ep_lengths = [], [], []
    for e in range(adapt_episodes + 1):
        final = e == adapt_episodes
        run_sum, run_cnt = torch.zeros(n, z), torch.zeros(n)

        def act(obs, t, traj):
            if t > 0 and not final:  # add the previous step's transition to the running context
                valid = torch.as_tensor(traj["mask"][:, t - 1]).float()
                run_sum.add_(_encode(encoder, traj, t - 1) * valid[:, None])
                run_cnt.add_(valid)
            c = (sum_c + run_sum) / (count + run_cnt).clamp(min=1)[:, None]
            a = ac.act(torch.cat([torch.as_tensor(obs), c], -1), deterministic=final, generator=gen).numpy()
            if not final:
                explore = (count + run_cnt).numpy() < t_r
                a[explore] = rng.uniform(-1, 1, (int(explore.sum()), a.shape[1]))
            return a

        traj = run_episodes(venv, act, H, seed=int(rng.integers(2**31)))
        c_ep = _encode(encoder, traj)  # (n, H, z): the whole episode, once
        m = torch.as_tensor(traj["mask"]).float()
        ep_sum, ep_cnt = (c_ep * m[..., None]).sum(1), m.sum(1)
        ep_contexts.append((ep_sum / ep_cnt.clamp(min=1)[:, None]).numpy())
        ep_returns.append(traj["rewards"].sum(1))
        ep_lengths.append(traj["lengths"])
        if not final:
            sum_c += ep_sum
            count += ep_cnt
    venv.close()
    return {"task_ids": np.array(task_ids), "episode_returns": np.stack(ep_returns, 1),
            "final_return": ep_returns[-1], "episode_contexts": np.stack(ep_contexts, 1),
            "adapted_context": (sum_c / count.clamp(min=1)[:, None]).numpy(),
            "episode_lengths": np.stack(ep_lengths, 1)}


@torch.no_grad()
def offline_context_test(encoder, ac, fam, task_ids, data, seed: int = 0) -> dict:
    """Context from one offline trajectory of each task (``data``: TaskData holding those tasks)."""
    rows = np.searchsorted(data.task_ids, task_ids)
    assert np.all(data.task_ids[rows] == task_ids), "offline data lacks some of the tasks"
    rng = np.random.default_rng(seed)
    w = data.sample_windows(rows, 1, None, rng)
    c_t = encoder(w["obs"], w["act"], w["ctx_rew"], w["next_obs"])[:, 0]
    c = encoder.aggregate(c_t, w["mask"][:, 0], 1)
    venv = fam.make_vector_env([int(i) for i in task_ids])
    traj = run_episodes(venv, lambda o, t, tr: ac.act(torch.cat([torch.as_tensor(o), c], -1), True).numpy(),
                        fam.horizon, seed=seed)
    venv.close()
    return {"task_ids": np.asarray(task_ids), "final_return": traj["rewards"].sum(1), "context": c.numpy()}


def random_policy_return(fam, task_ids, seed: int = 0) -> np.ndarray:
    """Return of uniform random actions in each task: the floor a learned policy must clear."""
    rng = np.random.default_rng(seed)
    venv = fam.make_vector_env([int(i) for i in task_ids])
    traj = run_episodes(venv, lambda o, t, tr: rng.uniform(-1, 1, (o.shape[0], fam.act_dim)), fam.horizon, seed)
    venv.close()
    return traj["rewards"].sum(1)


def offline_trajectory_contexts(encoder, data, n_per_task: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Contexts of ``n_per_task`` random offline trajectories of every task in ``data``: (n_tasks, n, z)."""
    rng = np.random.default_rng(seed)
    rows = np.arange(data.n_tasks)
    with torch.no_grad():
        w = data.sample_windows(rows, n_per_task, None, rng)
        c_t = encoder(w["obs"], w["act"], w["ctx_rew"], w["next_obs"])
        c = encoder.aggregate(c_t, w["mask"], 2)
    return data.task_ids, c.numpy()


def evaluate_run(run_dir: str, seed: int = 0, splits=("test", "train"), offline: bool = False,
                 n_offline_contexts: int = 10) -> dict:
    """``tcmrl evaluate``: meta-test a trained run on its test (OOD) and training (ID) tasks.

    Writes ``eval/results.json`` (returns, adaptation curves, random-policy floor, timings) and
    ``eval/contexts.npz`` (contexts of every rollout episode and of offline trajectories).
    """
    import json
    import os
    import time

    from tcmrl.config import load_config
    from tcmrl.data import TaskData
    from tcmrl.nets import matmul_precision
    from tcmrl.train import Trainer

    cfg = load_config(os.path.join(run_dir, "config.json"))
    tr = Trainer(cfg, run_dir, resume=True)
    fam = tr.family
    out_dir = os.path.join(run_dir, "eval")
    os.makedirs(out_dir, exist_ok=True)
    results = {"run": os.path.abspath(run_dir), "family": cfg.family, "method": cfg.method, "seed": cfg.seed,
               "step": tr.step, "adapt_episodes": cfg.adapt_episodes,
               "explore_steps": fam.horizon if cfg.explore_steps < 0 else cfg.explore_steps, "eval_seed": seed}
    arrays: dict[str, np.ndarray] = {}
    all_data = TaskData.from_dataset(tr.dataset, "all")
    with matmul_precision(cfg.matmul_precision):  # the precision the run was trained at
        for split in splits:
            ids = fam.test_tasks if split == "test" else fam.train_tasks
            tag = "ood" if split == "test" else "id"
            t0 = time.perf_counter()
            res = meta_test(tr.encoder, tr.ac, fam, ids, cfg.adapt_episodes, cfg.explore_steps, seed=seed)
            dt = time.perf_counter() - t0
            rnd = random_policy_return(fam, ids, seed=seed)
            results[tag] = {"return": float(res["final_return"].mean()),
                            "per_task_return": res["final_return"].tolist(), "task_ids": [int(i) for i in ids],
                            "adaptation_curve": res["episode_returns"].mean(0).tolist(),
                            "random_policy_return": float(rnd.mean()), "test_time_s": dt}
            arrays[f"{tag}_task_ids"] = res["task_ids"]
            arrays[f"{tag}_episode_contexts"] = res["episode_contexts"]
            arrays[f"{tag}_episode_returns"] = res["episode_returns"]
            if offline:
                off = offline_context_test(tr.encoder, tr.ac, fam, np.asarray(ids), all_data, seed=seed)
                results[tag]["offline_context_return"] = float(off["final_return"].mean())
        ids, ctx = offline_trajectory_contexts(tr.encoder, all_data, n_offline_contexts, seed=seed)
        arrays["offline_task_ids"], arrays["offline_contexts"] = ids, ctx
    arrays["offline_is_test"] = np.isin(ids, fam.test_tasks)
    if fam.spec.task_scalar is not None:  # 1-D task summary (goal angle, velocity, ...) for colouring plots
        arrays["offline_task_scalar"] = np.array([fam.spec.task_scalar(fam.task_params(int(i))) for i in ids])
    tmp = os.path.join(out_dir, f"contexts.tmp-{os.getpid()}.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, os.path.join(out_dir, "contexts.npz"))
    tmp = os.path.join(out_dir, f"results.json.tmp-{os.getpid()}")
    with open(tmp, "w") as fh:
        json.dump(results, fh, indent=1)
    os.replace(tmp, os.path.join(out_dir, "results.json"))
    return results
