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

from dataclasses import dataclass

import numpy as np
import torch

from tcmrl.context import encode, rollout_fields
from tcmrl.rollout import run_episodes


@dataclass
class TestView:
    """What a test strategy may use (BASELINES.md E8)."""

    agent: object
    n: int  # tasks tested at once
    rng: np.random.Generator
    train_contexts: torch.Tensor | None  # (n_train, z): each training task's context from its offline data
    adapt_episodes: int = 2  # adaptation episodes before the final one
    horizon: int = 0  # the family's episode length H


class TestStrategy:
    """How the adaptation episodes choose their contexts (BASELINES.md E8). This default is Algorithm 2:
    act on the running context of everything collected in the task (``acting_context`` None), the first
    t_r steps random, then one deterministic episode on the context of all adaptation transitions."""

    random_explore = True  # t_r uniform random steps at the start
    deterministic_adaptation = False  # adaptation episodes act deterministically
    needs_train_contexts = False  # begin() needs the training tasks' offline contexts

    def begin(self, view: TestView) -> None:
        self.view = view

    def acting_context(self, e: int) -> torch.Tensor | None:
        """(n, z) context held fixed through adaptation episode ``e``, or None for the running context."""
        return None

    def end_episode(self, e: int, returns: np.ndarray, episode_context: torch.Tensor,
                    used: torch.Tensor | None, traj: dict | None = None) -> None:
        """After episode ``e``: its returns (n,), the aggregate of its transitions (n, z), the context it used,
        and the episode itself (``rollout.run_episodes``' dict: observations, actions, rewards, next_observations,
        mask, each (n, H, ...))."""

    def final_context(self, running: torch.Tensor) -> torch.Tensor:
        """(n, z) context of the deterministic evaluation episode, given the running one."""
        return running


@torch.no_grad()
def meta_test(agent, fam, task_ids, adapt_episodes: int = 2, explore_steps: int = -1, seed: int = 0,
              train_contexts: torch.Tensor | None = None) -> dict:
    """Online adaptation on ``task_ids`` (one batch), with the agent's ``MetaPolicy`` and its method's test
    strategy (default: Algorithm 2). Returns per-task arrays (see module doc)."""
    from tcmrl.agent import MetaPolicy
    from tcmrl.errors import ConfigError

    task_ids = [int(i) for i in task_ids]
    n, H = len(task_ids), fam.horizon
    t_r = H if explore_steps < 0 else explore_steps
    rng = np.random.default_rng(seed)
    strategy = agent.method.test_strategy()
    if strategy.needs_train_contexts and train_contexts is None:
        raise ConfigError(f"method '{agent.cfg.method}' meta-tests with its training tasks' offline contexts: "
                          "give the run's dataset (tcmrl evaluate)")
    strategy.begin(TestView(agent, n, rng, train_contexts, adapt_episodes, H))
    policy = MetaPolicy(agent, seed)
    policy.reset(n, adapt_episodes * H + 1)
    running = policy.running
    venv = fam.make_vector_env(task_ids)
    ep_returns, ep_contexts, ep_lengths = [], [], []
    for e in range(adapt_episodes + 1):
        final = e == adapt_episodes
        # the final episode acts on a context fixed at its start (default: every adaptation transition)
        fixed = strategy.final_context(policy.context()) if final else strategy.acting_context(e)
        deterministic = final or strategy.deterministic_adaptation

        def act(obs, t, traj):
            if not final and t > 0:  # add the previous step's transition to the running context
                policy.observe(*(traj[k][:, t - 1] for k in ("observations", "actions", "rewards",
                                                              "next_observations")), valid=traj["mask"][:, t - 1])
            a = policy.act(obs, deterministic=deterministic, context=fixed)
            if not final and strategy.random_explore:
                explore = policy.count().cpu().numpy() < t_r
                a[explore] = rng.uniform(-1, 1, (int(explore.sum()), a.shape[1]))
            return a

        traj = run_episodes(venv, act, H, seed=int(rng.integers(2**31)))
        c_ep = encode(agent.encoder, rollout_fields(traj, device=agent.device))  # (n, H, z): the whole episode
        m = torch.as_tensor(traj["mask"], device=agent.device)
        ep_context = agent.method.aggregate(c_ep, m, 1)
        ep_contexts.append(ep_context.cpu().numpy())
        ep_returns.append(traj["rewards"].sum(1))
        ep_lengths.append(traj["lengths"])
        if not final:  # the step-wise contexts of this episode give way to the whole episode, last step included
            running.rollback()
            running.extend(c_ep, m)
            running.commit()
            strategy.end_episode(e, ep_returns[-1], ep_context, fixed, traj=traj)
    venv.close()
    return {"task_ids": np.array(task_ids), "episode_returns": np.stack(ep_returns, 1),
            "final_return": ep_returns[-1], "episode_contexts": np.stack(ep_contexts, 1),
            "adapted_context": running.value().cpu().numpy(), "episode_lengths": np.stack(ep_lengths, 1)}


def _windows(data, rows, n_per_task: int, rng):
    w = data.sample_windows(rows, n_per_task, None, rng)
    return w, w.pop("mask")


@torch.no_grad()
def offline_context_test(agent, fam, task_ids, data, seed: int = 0) -> dict:
    """Context from one offline trajectory of each task (``data``: TaskData holding those tasks)."""
    rows = np.searchsorted(data.task_ids, task_ids)
    assert np.all(data.task_ids[rows] == task_ids), "offline data lacks some of the tasks"
    rng = np.random.default_rng(seed)
    w, mask = _windows(data.to(agent.device), rows, 1, rng)
    c = agent.context(w, mask, 2)[:, 0]
    venv = fam.make_vector_env([int(i) for i in task_ids])
    traj = run_episodes(venv, lambda o, t, tr: agent.act_numpy(o, c, True), fam.horizon, seed=seed)
    venv.close()
    return {"task_ids": np.asarray(task_ids), "final_return": traj["rewards"].sum(1), "context": c.cpu().numpy()}


def random_policy_return(fam, task_ids, seed: int = 0) -> np.ndarray:
    """Return of uniform random actions in each task: the floor a learned policy must clear."""
    rng = np.random.default_rng(seed)
    venv = fam.make_vector_env([int(i) for i in task_ids])
    traj = run_episodes(venv, lambda o, t, tr: rng.uniform(-1, 1, (o.shape[0], fam.act_dim)), fam.horizon, seed)
    venv.close()
    return traj["rewards"].sum(1)


def offline_trajectory_contexts(agent, data, n_per_task: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Contexts of ``n_per_task`` random offline trajectories of every task in ``data``: (n_tasks, n, z)."""
    w, mask = _windows(data.to(agent.device), np.arange(data.n_tasks), n_per_task, np.random.default_rng(seed))
    return data.task_ids, agent.context(w, mask, 2).cpu().numpy()


def train_task_contexts(agent, data, n_per_task: int = 10, seed: int = 0) -> torch.Tensor:
    """(n_tasks, z): each task of ``data`` (TaskData) summarised by the mean context of ``n_per_task`` of its
    offline trajectories (the training-task contexts a test strategy such as IDAQ's draws from)."""
    _, c = offline_trajectory_contexts(agent, data, n_per_task, seed)
    return agent.tensor(c).mean(1)


def strategy_train_contexts(agent, ds, seed: int = 0) -> torch.Tensor | None:
    """The training tasks' contexts from dataset ``ds`` where the method's test strategy needs them (IDAQ),
    else None: the ``train_contexts`` argument of ``meta_test``."""
    from tcmrl.data import TaskData

    if not agent.method.test_strategy().needs_train_contexts:
        return None
    return train_task_contexts(agent, TaskData.from_dataset(ds, "train"), seed=seed)


def eval_dir_name(test_variant: str | None = None) -> str:
    """Where a run's meta-test results live: ``eval/``, or ``eval-<variant>/`` for a test-time variant."""
    return "eval" if test_variant is None else f"eval-{test_variant}"


def evaluate_run(run_dir: str, seed: int = 0, splits=("test", "train"), offline: bool = False,
                 n_offline_contexts: int = 10, data: str | None = None, device=None,
                 eval_seeds: int | None = None, threads: int | None = None, variant: str | None = None) -> dict:
    """``tcmrl evaluate``: meta-test a trained run on its test (OOD) and training (ID) tasks.

    ``threads``: torch's CPU threads for it (default: the config's ``torch_threads`` when set, else the
    process's); the count is recorded beside the timings, which depend on it: beside two busy training lanes
    a 2-thread meta-test of a point robot took 5-10x the wall time of a 1-thread one. ``variant``: meta-test
    the (``full``) run as its method's test-time variant (IDAQ's ``native`` budget), into ``eval-<variant>/``.

    With ``eval_seeds`` k (default: the config's) every protocol runs with the seeds seed, ..., seed+k-1 and
    the returns, per-task returns and adaptation curves are their means (``return_per_eval_seed`` lists each
    seed's); the rollout contexts in ``contexts.npz`` are the first seed's. Writes ``eval/results.json``
    (returns, adaptation curves, random-policy floor, timings per seed, the matmul precision the meta-test ran at:
    the run's, unless this CPU lacks bf16 units) and ``eval/contexts.npz`` (contexts of every rollout episode and
    of offline trajectories).
    """
    import os
    import time

    from tcmrl.agent import Agent, load_run_data, read_split
    from tcmrl.data import TaskData
    from tcmrl.envs import get_family
    from tcmrl.errors import ConfigError
    from tcmrl.files import atomic_path, ensure_dir, write_json
    from tcmrl.nets import effective_matmul_precision, matmul_precision

    agent = Agent.load(run_dir, device, test_variant=variant)
    cfg = agent.cfg
    if cfg.backbone == "context_only":
        raise ConfigError(f"{run_dir}: trained its contexts only (backbone 'context_only'): no policy to meta-test "
                          "(its contexts: scripts/diagnose_context_terms.py, metrics.jsonl)")
    precision = effective_matmul_precision(cfg.matmul_precision, agent.device)  # the run's, as this machine runs it
    if threads or cfg.torch_threads:
        torch.set_num_threads(threads or cfg.torch_threads)
    n_seeds = cfg.eval_seeds if eval_seeds is None else eval_seeds
    if n_seeds < 1:
        raise ConfigError(f"eval_seeds must be >= 1, got {n_seeds}")
    seeds = [seed + k for k in range(n_seeds)]
    fam = get_family(cfg.family, **read_split(run_dir, cfg))
    out_dir = os.path.join(run_dir, eval_dir_name(variant))
    ensure_dir(out_dir, "the run's eval directory")
    results = {"run": os.path.realpath(run_dir), "family": cfg.family, "method": cfg.method, "seed": cfg.seed,
               "variant": cfg.variant, "step": agent.step, "adapt_episodes": cfg.adapt_episodes,
               "explore_steps": fam.horizon if cfg.explore_steps < 0 else cfg.explore_steps, "eval_seed": seed,
               "eval_seeds": seeds, "device": str(agent.device),
               "torch_threads": torch.get_num_threads(), "matmul_precision": precision}
    if variant is not None:  # a 'full' run meta-tested as a test-time variant: results in eval-<variant>/
        results["test_time_variant"] = variant
    arrays: dict[str, np.ndarray] = {}
    ds = load_run_data(run_dir, cfg, data)
    all_data = TaskData.from_dataset(ds, "all")
    with matmul_precision(precision):
        train_ctx = strategy_train_contexts(agent, ds, seed)
        for split in splits:
            ids = fam.test_tasks if split == "test" else fam.train_tasks
            tag = "ood" if split == "test" else "id"
            t0 = time.perf_counter()
            runs = [meta_test(agent, fam, ids, cfg.adapt_episodes, cfg.explore_steps, seed=s,
                              train_contexts=train_ctx) for s in seeds]
            dt = (time.perf_counter() - t0) / len(seeds)
            final = np.stack([r["final_return"] for r in runs])  # (eval seeds, tasks)
            rnd = random_policy_return(fam, ids, seed=seed)
            results[tag] = {"return": float(final.mean()),
                            "per_task_return": final.mean(0).tolist(), "task_ids": [int(i) for i in ids],
                            "adaptation_curve": np.mean([r["episode_returns"].mean(0) for r in runs], 0).tolist(),
                            "random_policy_return": float(rnd.mean()), "test_time_s": dt}
            if len(seeds) > 1:
                results[tag]["return_per_eval_seed"] = final.mean(1).tolist()
            arrays[f"{tag}_task_ids"] = runs[0]["task_ids"]
            arrays[f"{tag}_episode_contexts"] = runs[0]["episode_contexts"]
            arrays[f"{tag}_episode_returns"] = runs[0]["episode_returns"]
            if offline and agent.method.offline_contexts:
                off = [offline_context_test(agent, fam, np.asarray(ids), all_data, seed=s)["final_return"].mean()
                       for s in seeds]
                results[tag]["offline_context_return"] = float(np.mean(off))
                if len(seeds) > 1:
                    results[tag]["offline_context_return_per_eval_seed"] = [float(x) for x in off]
        ids, ctx = offline_trajectory_contexts(agent, all_data, n_offline_contexts, seed=seed)
        arrays["offline_task_ids"], arrays["offline_contexts"] = ids, ctx
    arrays["offline_is_test"] = np.isin(ids, fam.test_tasks)
    if fam.spec.task_scalar is not None:  # 1-D task summary (goal angle, velocity, ...) for colouring plots
        arrays["offline_task_scalar"] = np.array([fam.spec.task_scalar(fam.task_params(int(i))) for i in ids])
    with atomic_path(os.path.join(out_dir, "contexts.npz")) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # a file object: np.savez would append ".npz" to a name
    write_json(os.path.join(out_dir, "results.json"), results)
    from tcmrl.loggers import log_final

    log_final(run_dir, results, cfg.wandb_project)
    return results


def require_renderer(fam) -> None:
    """A ConfigError unless the family's env draws frames off-screen (the MuJoCo families). Asked of an env made
    without ``render_mode``: one made with a mode it lacks warns, then fails."""
    from tcmrl.errors import ConfigError

    probe = fam.make_env(int(fam.test_tasks[0]))
    can = "rgb_array" in probe.metadata.get("render_modes", [])
    probe.close()
    if not can:
        raise ConfigError(f"--gif: family '{fam.name}' has no renderer (MuJoCo families only)")


def record_gif(agent, fam, task_id: int, context: torch.Tensor, path: str, seed: int = 0, every: int = 2) -> int:
    """One deterministic episode of ``task_id`` acting on ``context`` (1, z), rendered off-screen and written
    as an animated GIF (Pillow); returns the number of frames. MuJoCo families only; off-screen GL comes
    from ``MUJOCO_GL`` (default here: egl)."""
    import os

    from tcmrl.errors import ConfigError
    from tcmrl.files import atomic_path

    os.environ.setdefault("MUJOCO_GL", "egl")
    require_renderer(fam)
    env = fam.make_env(int(task_id), render_mode="rgb_array")
    try:
        obs, _ = env.reset(seed=seed)
        frames = [env.render()]
        for t in range(fam.horizon):
            a = agent.act_numpy(obs[None].astype(np.float32), context, deterministic=True)[0]
            obs, _, term, trunc, _ = env.step(a)
            if t % every == 0:
                frames.append(env.render())
            if term or trunc:
                break
    except Exception as e:  # no GL platform: one line that says which variable to set
        raise ConfigError(f"--gif: off-screen rendering failed ({type(e).__name__}: {e}); set MUJOCO_GL to "
                          "egl or osmesa (and install its library)") from None
    finally:
        env.close()
    from PIL import Image

    imgs = [Image.fromarray(f) for f in frames]
    with atomic_path(path) as tmp:
        imgs[0].save(tmp, format="GIF", save_all=True, append_images=imgs[1:], duration=40 * every, loop=0)
    return len(imgs)
