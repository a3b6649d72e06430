"""Half-Cheetah-Vel: does the policy run, stand still or lie on its back, and does its data?

Two tables for a run's current checkpoint (it reads the checkpoint, which is written atomically, so a run in
training can be watched):

1. the run's data (its checkpoint range, ``data_first_checkpoint``), per behaviour checkpoint: average return,
   the share of trajectories that flip (|torso pitch| > pi/2 at some step), stall (mean |x velocity| < 0.1
   after step 50) or run on target (|mean x velocity - v*| < 0.3 after step 50);
2. per test task, ordered by goal velocity v*: deterministic episodes from ``--resets`` initial states on each
   of ``--offline`` contexts of the task's own offline trajectories, and on the context adapted online
   (Algorithm 2, evaluation seed 0): their mean return and how many stalled, flipped or ran on target (the
   same tests as for the data).

A policy that stands still (v = 0) or flips on tasks whose own offline contexts it is given has inherited a
mode of its data or of its training, not misread the task. Each cell also gives the policy's mean std and mean
|tanh(mean)| ("mu") over the visited states: a stall at small mu is a wide Gaussian centred near zero torque,
one at large mu a held posture (a fixed point of the deterministic closed loop). ``--stochastic`` samples the
offline-context episodes' actions instead (seeded), to see whether the samples of the same policy move.
``--critic`` runs no episodes: on the test tasks' own offline states it compares the critic's Q of the data's
action with that of the policy's, beside the BRAC divergence term that the actor loss adds (session 19: Q is flat
in the action, within ~2 for action changes of ~1, while clip(alpha) D̂ is 50-400, so the actor follows the dual
critic: it imitates, and its returns are those of its imitation).

    python scripts/diagnose_cheetah_modes.py runs/v2/cheetah-vel/tcmrl-full/seed1 [--data PATH] [--offline 3] \
        [--stochastic | --critic]

With ``--results F ...`` it only splits those meta-tests' OOD returns into the test tasks with v* < 2 and
v* >= 2 (the data's own average beside each), which is where checkpoints of one run differ.
"""

import os
import sys

import numpy as np
import torch

from tcmrl.agent import Agent, load_run_data, read_split
from tcmrl.cli import POSITIVE, _Parser
from tcmrl.data import TaskData
from tcmrl.envs import get_family
from tcmrl.errors import TcmrlError
from tcmrl.evaluation import _windows, meta_test
from tcmrl.nets import LOG_STD_MAX, LOG_STD_MIN

PITCH, X_VEL = 1, 8  # observation columns: qpos[2] (torso pitch), qvel[0] (forward velocity)
SETTLE = 50  # steps left out of the mean velocity (the start from rest)


def trajectory_modes(obs: np.ndarray, lengths: np.ndarray, goal: np.ndarray) -> dict[str, np.ndarray]:
    """Per trajectory (obs (N, H, 20), lengths (N,), goal velocity (N,)): flipped, stalled, on target."""
    t = np.arange(obs.shape[1])
    valid = t[None] < lengths[:, None]
    late = valid & (t[None] >= SETTLE)
    v = (obs[..., X_VEL] * late).sum(1) / np.maximum(late.sum(1), 1)
    return {"flipped": (np.abs(obs[..., PITCH]) * valid).max(1) > np.pi / 2, "stalled": np.abs(v) < 0.1,
            "on_target": np.abs(v - goal) < 0.3}


def data_table(ds) -> list[str]:
    tr = ds.trajectories
    goal = ds.task_params["velocity"].reshape(ds.n_tasks, -1)[tr["task_id"], 0]
    modes = trajectory_modes(tr["observations"], tr["lengths"], goal)
    ret = ds.returns()
    lines = ["behaviour checkpoint | trajectories | return | flipped | stalled | on target"]
    for c in np.unique(tr["checkpoint_id"]):
        s = tr["checkpoint_id"] == c
        lines.append(f"{int(c):>20d} | {int(s.sum()):>12d} | {ret[s].mean():6.1f} | "
                     + " | ".join(f"{modes[k][s].mean():7.2f}" for k in ("flipped", "stalled", "on_target")))
    lines.append(f"{'all':>20s} | {len(ret):>12d} | {ret.mean():6.1f} | "
                 + " | ".join(f"{modes[k].mean():7.2f}" for k in ("flipped", "stalled", "on_target")))
    return lines


def episode(agent, fam, task: int, ctx: torch.Tensor, seed: int, stochastic: bool = False) -> tuple:
    """One episode on context ``ctx`` (z,), deterministic (tanh of the Gaussian's mean) or, with ``stochastic``,
    sampled (noise seeded by ``seed``): return, mean x velocity after SETTLE, flipped, and the policy's mean
    pre-tanh std and mean |tanh(mean)| over the visited states (a wide Gaussian whose mean sits near 0 gives
    small deterministic torques: the cheetah stands still although its samples would move it)."""
    env = fam.make_env(task)
    obs, _ = env.reset(seed=seed)
    gen = torch.Generator(device=agent.device).manual_seed(seed) if stochastic else None
    ret, vs, stds, mags, flipped = 0.0, [], [], [], False
    for _ in range(fam.horizon):
        sc = torch.cat([agent.tensor(obs[None]), ctx[None]], -1)
        with torch.no_grad():
            mean, log_std = agent.ac.pi_dist(sc)
            a = agent.ac.act(sc, not stochastic, gen)[0].cpu().numpy()
        stds.append(float(log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp().mean()))
        mags.append(float(mean.tanh().abs().mean()))
        obs, r, term, trunc, info = env.step(a)
        ret, flipped = ret + float(r), flipped or abs(env.unwrapped.data.qpos[2]) > np.pi / 2
        vs.append(info["x_velocity"])
        if term or trunc:
            break
    env.close()
    return ret, float(np.mean(vs[SETTLE:] or vs)), flipped, float(np.mean(stds)), float(np.mean(mags))


def summary(cells: list, goal) -> str:
    """Mean return, then how many of the episodes stalled / flipped / ran on target (``goal``: v* of all the
    episodes, or one per episode), and the policy's mean std and mu."""
    r, v, f, std, mag = (np.array(x) for x in zip(*cells))
    goal = np.broadcast_to(np.asarray(goal, dtype=float), r.shape)
    return (f"{r.mean():7.1f}  {int((np.abs(v) < 0.1).sum()):2d} {int(f.sum()):2d} "
            f"{int((np.abs(v - goal) < 0.3).sum()):2d} / {len(r)}  std {std.mean():4.2f} mu {mag.mean():4.2f}")


@torch.no_grad()
def critic_table(agent, cfg, ids, goals, w: dict, m: torch.Tensor, ctx: torch.Tensor) -> list[str]:
    """Per test task, on the states of its own offline trajectories ``w`` (tasks, n, H, .) with each
    trajectory's context ``ctx`` (tasks, n, z): the critic's min-Q of the data's action, of the deterministic
    policy's action and of a policy sample; the "kl" divergence term of the deterministic action (its share of
    the actor loss: clip(alpha) * D̂(s, a_det), Eq. of rl/brac_sac.py); and the distance of a_det from the data.
    Q(a_det) below Q(a_data) means the actor has not climbed its own critic (the divergence holds it back);
    above, that the critic itself ranks the policy's (non-running) action over the data's. The last columns are
    the two pulls on the actor at a_det: |d min-Q / da| and clip(alpha) |d D̂ / da| (the actor descends
    -Q + clip(alpha) D̂), and the cosine of dQ/da with -dD̂/da (1: both pull the same way; session 20)."""
    import torch.nn.functional as F

    ac = agent.ac
    sc = torch.cat([w["obs"], ctx[:, :, None].expand(*w["obs"].shape[:3], ctx.shape[-1])], -1)
    mean, log_std = ac.pi_dist(sc)
    a_det = torch.tanh(mean)
    a_smp = ac.pi(sc, generator=torch.Generator(device=sc.device).manual_seed(0), dist=(mean, log_std))[0]
    q = {k: ac.q(sc.reshape(-1, sc.shape[-1]), a.reshape(-1, a.shape[-1])).min(0).values.view(sc.shape[:3])
         for k, a in (("data", w["act"]), ("det", a_det), ("sample", a_smp))}
    dual = lambda a: ac.dual(torch.cat([sc, a], -1)).squeeze(-1)  # noqa: E731
    div = -F.softplus(dual(w["act"])) + torch.log(F.softplus(dual(a_det)) + 1e-8) + 1.0
    alpha = float(ac.alpha_used(cfg))
    dist = (a_det - w["act"]).norm(dim=-1)
    with torch.enable_grad():  # per-state gradients: each state's terms depend on its own action only
        a = a_det.detach().requires_grad_(True)
        g_q = torch.autograd.grad(ac.q(sc.reshape(-1, sc.shape[-1]), a.reshape(-1, a.shape[-1])).min(0).values.sum(),
                                  a)[0]
        g_d = torch.autograd.grad(torch.log(F.softplus(dual(a)) + 1e-8).sum(), a)[0]
    cos = F.cosine_similarity(g_q, -g_d, dim=-1)
    mean_of = lambda x: ((x * m).sum((1, 2)) / m.sum((1, 2))).cpu().numpy()  # noqa: E731
    rows = {k: mean_of(v) for k, v in (*q.items(), ("div", div), ("dist", dist), ("gq", g_q.norm(dim=-1)),
                                        ("gd", alpha * g_d.norm(dim=-1)), ("cos", cos))}
    lines = [f"critic on the tasks' own offline states (alpha {alpha:.0f}): task, v*, Q(s, a_data), Q(s, a_det), "
             "Q(s, a_sample), Q(a_det) - Q(a_data), alpha * D̂(s, a_det), |a_det - a_data|, |dQ/da|, "
             "alpha |dD̂/da|, cos(dQ/da, -dD̂/da) at a_det"]
    for k, (t, g) in enumerate(zip(ids, goals)):
        lines.append(f"  task {int(t):3d} v*={g:4.2f} | {rows['data'][k]:8.1f} {rows['det'][k]:8.1f} "
                     f"{rows['sample'][k]:8.1f} | {rows['det'][k] - rows['data'][k]:+7.1f} | "
                     f"{alpha * rows['div'][k]:7.1f} | {rows['dist'][k]:5.2f} | {rows['gq'][k]:8.2f} "
                     f"{rows['gd'][k]:8.2f} {rows['cos'][k]:+5.2f}")
    return lines


def split_by_velocity(results: str, fam, dataset_means: np.ndarray, at: float = 2.0) -> str:
    """The OOD return of an ``eval/results.json`` on the test tasks with v* < ``at`` and v* >= ``at``, beside
    the data's own average return on those tasks."""
    import json

    with open(results) as fh:
        r = json.load(fh)
    ids, x = np.array(r["ood"]["task_ids"]), np.array(r["ood"]["per_task_return"])
    fast = np.array([fam.task_params(int(k))["velocity"][0] >= at for k in ids])
    cells = [f"v* {op} {at:g}: {x[sel].mean():7.1f} (data {dataset_means[ids[sel]].mean():7.1f}, "
             f"{int(sel.sum())} tasks)" for op, sel in (("<", ~fast), (">=", fast))]
    return f"{r['method']} seed {r['seed']} step {r['step']}: OOD {x.mean():7.1f}; " + "; ".join(cells)


def main() -> None:
    p = _Parser(prog=os.path.basename(__file__))  # the CLI's: usage errors are one line, exit 2
    p.add_argument("run")
    p.add_argument("--results", nargs="+", metavar="RESULTS_JSON",
                   help="instead: split these meta-tests' OOD returns (eval/results.json of runs on RUN's data "
                        "and split, e.g. evidence/midrun/...) by goal velocity, and stop")
    p.add_argument("--data", help="the run's dataset at another path (checked against run.json)")
    p.add_argument("--offline", type=POSITIVE, default=3, help="offline contexts per test task (default 3)")
    p.add_argument("--resets", type=POSITIVE, default=3, help="initial states (reset seeds) per context (default 3)")
    p.add_argument("--critic", action="store_true",
                   help="instead of episodes: the critic's Q of the data's and the policy's actions on the test "
                        "tasks' own offline states (fast: no simulation)")
    p.add_argument("--stochastic", action="store_true",
                   help="the offline-context episodes sample their actions (seeded) instead of acting on the mean")
    a = p.parse_args()
    torch.set_num_threads(1)
    agent = Agent.load(a.run)
    cfg = agent.cfg
    if cfg.family != "cheetah-vel":
        raise TcmrlError(f"{a.run}: a run of family '{cfg.family}'; this diagnostic reads Half-Cheetah-Vel runs")
    fam = get_family(cfg.family, **read_split(a.run, cfg))
    ds = load_run_data(a.run, cfg, a.data)
    if a.results:
        tid, ret = ds.trajectories["task_id"], ds.returns()
        means = np.array([ret[tid == k].mean() for k in range(ds.n_tasks)])
        print("\n".join(split_by_velocity(f, fam, means) for f in a.results))
        return
    print(f"{a.run}: {cfg.method}, seed {cfg.seed}, step {agent.step}; its data ({os.path.basename(cfg.data)}):")
    print("\n".join("  " + ln for ln in data_table(ds)))
    ids = np.array(sorted(fam.test_tasks, key=lambda k: fam.task_params(k)["velocity"][0]))
    data = TaskData.from_dataset(ds, "all")
    w, m = _windows(data, np.searchsorted(data.task_ids, ids), a.offline, np.random.default_rng(0))
    with torch.no_grad():
        offline = agent.context(w, m, 2)  # (tasks, offline, z)
    goals = [float(fam.task_params(int(t))["velocity"][0]) for t in ids]
    if a.critic:
        print("\n".join(critic_table(agent, cfg, ids, goals, w, m, offline)))
        return
    with torch.no_grad():
        online = torch.as_tensor(meta_test(agent, fam, ids, cfg.adapt_episodes, cfg.explore_steps, seed=0)
                                 ["adapted_context"])
    kind = "sampled" if a.stochastic else "deterministic"
    print(f"test tasks by goal velocity, episodes from {a.resets} initial states each: mean return, then stalled, "
          f"flipped, on target of them, the policy's mean std and mean abs(tanh(mean)) (mu) | on {a.offline} "
          f"offline contexts ({kind}) | on the online-adapted one (deterministic)")
    groups = {"v* < 2": ([], [], []), "v* >= 2": ([], [], [])}  # offline cells, online cells, their goals
    for k, (t, goal) in enumerate(zip(ids, goals)):
        off = [episode(agent, fam, int(t), c, s, a.stochastic) for c in offline[k] for s in range(a.resets)]
        on = [episode(agent, fam, int(t), online[k], s) for s in range(a.resets)]
        print(f"  task {int(t):3d} v*={goal:4.2f} | {summary(off, goal)} | {summary(on, goal)}")
        g_off, g_on, goals = groups["v* < 2" if goal < 2 else "v* >= 2"]
        g_off += off
        g_on += on
        goals.append(goal)
    for name, (g_off, g_on, goals) in groups.items():  # the episodes of all the tasks of a group
        if goals:
            per = len(g_off) // len(goals)
            print(f"  all {len(goals):2d} tasks {name:>7s} | {summary(g_off, np.repeat(goals, per))}"
                  f" | {summary(g_on, np.repeat(goals, a.resets))}")

if __name__ == "__main__":
    try:
        main()
    except TcmrlError as e:  # bad input: one line, status 2, as the CLI
        sys.exit(print(f"diagnose_cheetah_modes.py: error: {e}", file=sys.stderr) or 2)
