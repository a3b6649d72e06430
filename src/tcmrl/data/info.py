"""Summaries of a dataset file (``tcmrl data info``) and its export to Minari."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from tcmrl.data.storage import Dataset
from tcmrl.envs import paper_family
from tcmrl.errors import DataError
from tcmrl.paper import table9_dataset_returns


def summary(ds: Dataset) -> dict:
    tr = ds.trajectories
    ret = ds.returns()
    is_test_traj = ds.is_test[tr["task_id"]]
    per_ckpt = {int(c): float(ret[tr["checkpoint_id"] == c].mean()) for c in np.unique(tr["checkpoint_id"])}
    out = {
        "file": ds.path, "family": ds.family, "profile": ds.profile, "schema_version": 1,
        "tasks": {"train": int((~ds.is_test).sum()), "test": int(ds.is_test.sum())},
        "trajectories": ds.n_trajectories, "transitions": int(tr["lengths"].sum()),
        "horizon": ds.horizon, "obs_dim": ds.obs_dim, "act_dim": ds.act_dim,
        "terminated_trajectories": int(tr["terminated"].any(1).sum()),
        "avg_return": {"all": float(ret.mean()), "train": float(ret[~is_test_traj].mean()),
                       "test": float(ret[is_test_traj].mean())},
        "avg_return_per_checkpoint": per_ckpt,
        "paper_table9_avg_return": table9_dataset_returns().get(paper_family(ds.family)),
        "behaviour": {k: ds.config.get(k) for k in ("mode", "total_steps", "hidden", "n_hidden", "n_traj")},
        "profile_note": ds.config.get("note", ""),
        "overridden": _overridden(ds),
        "package_version": ds.meta.get("package_version"), "created": ds.meta.get("created"),
        "wall_time_s": ds.meta.get("wall_time_s_last_session"),
        "written_on": ds.meta.get("cpu"),  # its kind decides the bits of a float32 collection (docs/data.md)
    }
    if ds.has_dense_rewards:
        out["avg_dense_return"] = float(tr["dense_rewards"].sum(1).mean())
    return out


def _overridden(ds: Dataset) -> dict:
    """The config fields of the file that differ from its profile's (``--set``): the profile's note, which
    ``tcmrl data info`` prints, describes the profile, not these."""
    from tcmrl.data.collect import PROFILES, make_config

    if ds.profile not in PROFILES.get(ds.family, {}):
        return {}
    ref = dataclasses.asdict(make_config(ds.family, ds.profile))
    return {k: v for k, v in ds.config.items() if k in ref and k != "note" and ref[k] != v}


def format_summary(s: dict) -> str:
    lines = [f"{s['file']}: {s['family']} / profile '{s['profile']}' (schema {s['schema_version']}, "
             f"tcmrl {s['package_version']}, created {s['created']})",
             f"  tasks {s['tasks']['train']} train / {s['tasks']['test']} test; {s['trajectories']} trajectories, "
             f"{s['transitions']} transitions (H = {s['horizon']}, obs {s['obs_dim']}, act {s['act_dim']}); "
             f"{s['terminated_trajectories']} end by termination",
             f"  behaviour: {s['behaviour']}  (profile '{s['profile']}': {s['profile_note']})"
             + (f"; fields unlike the profile's: {s['overridden']}" if s.get("overridden") else ""),
             f"  average return: all {s['avg_return']['all']:.2f} | train tasks {s['avg_return']['train']:.2f} | "
             f"test tasks {s['avg_return']['test']:.2f} | paper Table 9: {s['paper_table9_avg_return']}"]
    if "avg_dense_return" in s:
        lines.append(f"  average dense return (critic's reward): {s['avg_dense_return']:.2f}")
    lines.append("  per behaviour checkpoint (env steps: avg return): " + ", ".join(
        f"{k}: {v:.2f}" for k, v in s["avg_return_per_checkpoint"].items()))
    if s.get("wall_time_s") is not None:
        lines.append(f"  generation wall time (last session): {s['wall_time_s']} s")
    if s.get("written_on"):
        cpu = s["written_on"]
        lines.append(f"  written on: {cpu['model']} ({cpu['capability']} kernels)")
    return "\n".join(lines)


def export_minari(ds: Dataset, out_dir: str, tasks=None) -> list[str]:
    """One Minari dataset per task (``tcmrl/<family>-<profile>/task-NNN-v0``) under ``out_dir``.

    Each carries its task's parameters (``task_params``, a JSON object), split, the behaviour checkpoint of
    every episode (``episode_checkpoint_ids``), ``ref_min_score`` (uniform random actions in that task, 100
    episodes) and ``ref_max_score`` (the mean return of the data's best behaviour checkpoint), and the
    requirements to rebuild the env (``recover_environment``); the namespace holds the family, split and
    task table. Sparse families keep their dense reward per step in ``infos["dense_reward"]``.
    ``MINARI_DATASETS_PATH`` is set to ``out_dir`` only while writing.
    """
    try:
        import minari
        from minari.data_collector import EpisodeBuffer
        from minari.namespace import create_namespace, list_local_namespaces, update_namespace_metadata
    except ImportError:
        raise DataError("Minari export needs the 'minari' package: pip install 'tcmrl[minari]'") from None
    import re

    import gymnasium as gym

    from tcmrl import __version__
    from tcmrl.envs import get_family
    from tcmrl.evaluation import random_policy_return

    for name, value in (("family", ds.family), ("profile", ds.profile)):  # they become path components
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", str(value)) or ".." in str(value):
            raise DataError(f"{ds.path}: attribute '{name}' = {value!r} is not a plain name")
    for task in tasks or []:
        if not 0 <= int(task) < ds.n_tasks:
            raise DataError(f"--task {task}: the dataset has tasks 0..{ds.n_tasks - 1}")
    os.makedirs(out_dir, exist_ok=True)
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(out_dir)
    try:
        fam = get_family(ds.family, seed=ds.split.get("seed", 0), split=ds.split.get("split", "random"))
        tr = ds.trajectories
        namespace = f"tcmrl/{ds.family}-{ds.profile}"
        table = {str(k): {"split": "test" if ds.is_test[k] else "train",
                          **{p: v[k].tolist() for p, v in ds.task_params.items()}} for k in range(ds.n_tasks)}
        ns_meta = {"description": f"tcmrl {ds.family} ({ds.profile} profile): one dataset per task",
                   "family": ds.family, "profile": ds.profile, "split": ds.split, "tasks": table}
        if namespace in list_local_namespaces():
            update_namespace_metadata(namespace, **ns_meta)
        else:
            create_namespace(namespace, **ns_meta)
        requirements = [f"tcmrl=={__version__}", "gymnasium[mujoco]>=1.0"]
        ids = []
        for task in (tasks if tasks is not None else range(ds.n_tasks)):
            task = int(task)
            rows = np.flatnonzero(tr["task_id"] == task)
            buffers = []
            for k, n in enumerate(rows):
                L = int(tr["lengths"][n])
                obs = np.concatenate([tr["observations"][n, :L], tr["next_observations"][n, L - 1:L]])
                infos = {}
                if "dense_rewards" in tr:  # per step, aligned with observations (the reset step: 0)
                    infos["dense_reward"] = np.concatenate([[0.0], tr["dense_rewards"][n, :L]]).astype(np.float32)
                buffers.append(EpisodeBuffer(id=k, observations=obs, actions=tr["actions"][n, :L],
                                             rewards=tr["rewards"][n, :L], terminations=tr["terminated"][n, :L],
                                             truncations=tr["truncated"][n, :L], infos=infos))
            dataset_id = f"{namespace}/task-{task:03d}-v0"
            task_params = {k: v[task].tolist() for k, v in ds.task_params.items()}  # JSON-able env spec
            env = gym.make(fam.env_id, task=task_params)
            returns = tr["rewards"][rows].sum(1)
            ckpts = tr["checkpoint_id"][rows]
            best = max(float(returns[ckpts == c].mean()) for c in np.unique(ckpts))
            rnd = float(random_policy_return(fam, [task] * 100, seed=task).mean())
            md = minari.create_dataset_from_buffers(
                dataset_id, buffers, env=env, eval_env=env, algorithm_name=f"tcmrl behaviour SAC ({ds.profile})",
                author="tcmrl", author_email="n/a", code_permalink="https://pypi.org/project/tcmrl/",
                ref_min_score=rnd, ref_max_score=best, requirements=requirements,
                description=f"tcmrl {ds.family} task {task} ({'test' if ds.is_test[task] else 'train'}) "
                            f"from {os.path.basename(ds.path or '')}; task parameters in metadata 'task_params'")
            md.storage.update_metadata({"task_params": task_params,
                                        "task_split": "test" if ds.is_test[task] else "train",
                                        "episode_checkpoint_ids": ckpts.tolist()})
            ids.append(dataset_id)
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before
    return ids
