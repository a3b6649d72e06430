"""Benchmarks of the data layer, each printing figures measured in one run.

    python benchmarks/bench_data.py [--tasks 16] [--json]

1. Meta-batch sampling: ``TaskData`` (one gather for all tasks) versus a per-task Python loop that
   indexes each task's trajectories separately (what rlkit-style samplers do). Target: >= 10x.
2. Behaviour SAC: one batched ensemble of E per-task agents (``baddbmm``) versus E separate agents
   updated one after another, same shapes.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from tcmrl.data import TaskData, collect, load
from tcmrl.data.behaviour import BehaviourSAC


def timeit(fn, reps: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t) / reps


def bench_sampling(ds, n_tasks: int, reps: int) -> dict:
    data = TaskData.from_dataset(ds, "train")
    g = np.random.default_rng(1)
    rows = g.permutation(data.n_tasks)[:n_tasks]
    tr = ds.trajectories
    per_task = {int(i): np.flatnonzero(tr["task_id"] == i) for i in data.task_ids}
    rng = np.random.default_rng(0)
    keys = {"obs": "observations", "act": "actions", "rew": "rewards", "next_obs": "next_observations"}

    def loop_transitions():
        out = {k: [] for k in keys}
        for r in rows.tolist():
            ids = per_task[int(data.task_ids[r])]
            traj = rng.choice(ids, 256)
            t = (rng.random(256) * tr["lengths"][traj]).astype(int)
            for k, src in keys.items():
                out[k].append(torch.as_tensor(tr[src][traj, t]))
        return {k: torch.stack(v) for k, v in out.items()}

    def loop_windows():
        out = {k: [] for k in keys}
        for r in rows.tolist():
            ids = per_task[int(data.task_ids[r])]
            seqs = {k: [] for k in keys}
            for traj in rng.choice(ids, 2):
                for k, src in keys.items():
                    seqs[k].append(torch.as_tensor(tr[src][traj]))
            for k in keys:
                out[k].append(torch.stack(seqs[k]))
        return {k: torch.stack(v) for k, v in out.items()}

    res = {}
    for name, fast, slow in [("transitions B x 256", lambda: data.sample_transitions(rows, 256, g), loop_transitions),
                             ("trajectories B x 2 x H", lambda: data.sample_windows(rows, 2, None, g), loop_windows)]:
        tf, ts = timeit(fast, reps), timeit(slow, reps)
        res[name] = {"batched_ms": tf * 1e3, "loop_ms": ts * 1e3, "speedup": ts / tf}
    return res


def bench_ensemble(n_members: int, hidden: int, reps: int) -> dict:
    obs_dim, act_dim, b = 2, 2, 256
    g = torch.Generator().manual_seed(0)

    def batch(e):
        return (torch.randn(e, b, obs_dim), torch.rand(e, b, act_dim) * 2 - 1, torch.randn(e, b),
                torch.randn(e, b, obs_dim), torch.zeros(e, b))

    ens = BehaviourSAC(n_members, obs_dim, act_dim, hidden, 2, generator=g)
    singles = [BehaviourSAC(1, obs_dim, act_dim, hidden, 2, generator=g) for _ in range(n_members)]
    be, b1 = batch(n_members), batch(1)
    t_ens = timeit(lambda: ens.update(*be), reps)
    t_seq = timeit(lambda: [s.update(*b1) for s in singles], max(1, reps // 4))
    return {"members": n_members, "hidden": hidden, "ensemble_ms": t_ens * 1e3, "sequential_ms": t_seq * 1e3,
            "speedup": t_seq / t_ens}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", type=int, default=16)
    p.add_argument("--reps", type=int, default=50)
    p.add_argument("--json", action="store_true")
    p.add_argument("--data-dir", default="/tmp/tcmrl-bench-data")
    args = p.parse_args()
    path = collect("point-robot", "quick", out_dir=args.data_dir, progress=False)
    ds = load(path)
    res = {"threads": torch.get_num_threads(), "sampling": bench_sampling(ds, args.tasks, args.reps),
           "behaviour_sac": [bench_ensemble(e, 64, 20) for e in (25, 100)]}
    if args.json:
        print(json.dumps(res, indent=1))
        return
    print(f"torch threads: {res['threads']}")
    for k, v in res["sampling"].items():
        print(f"sampling {k:24s} (B={args.tasks}): batched {v['batched_ms']:.3f} ms, per-task loop "
              f"{v['loop_ms']:.3f} ms -> {v['speedup']:.1f}x")
    for v in res["behaviour_sac"]:
        print(f"behaviour SAC update, {v['members']} agents 2x{v['hidden']}: ensemble {v['ensemble_ms']:.2f} ms, "
              f"sequential {v['sequential_ms']:.2f} ms -> {v['speedup']:.1f}x")


if __name__ == "__main__":
    main()
