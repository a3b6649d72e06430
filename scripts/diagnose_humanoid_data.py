"""Humanoid-Dir: how much of a dataset's return depends on the task (the walking direction)?

Humanoid-Dir's reward (``tcmrl.envs.mujoco_tasks.HumanoidDirEnv._reward``) is
``0.25 d·v_com - 0.1 |a|^2 - min(5e-7 |cfrc_ext|^2, 10) + 5``: only the progress term ``0.25 d·v_com`` names
the task ``d`` (``humanoid-dir-pearl``: ``1.25 d·v_com``, the reference's weight; both families are read), the
alive bonus 5 does not. Per behaviour checkpoint of the file, this prints the trajectories'
mean length and return split into its terms (alive, control, impact from the next observation's ``cfrc_ext``,
and progress by subtraction, exact), and the progress the same trajectories would earn under the *other* tasks'
directions (from the torso's x-y velocity in the observation, ``qvel[0:2]``, as a proxy for the centre of mass;
its own-direction value is printed beside the exact one to show the proxy's error). A dataset whose progress
along its own direction is no larger than along the others' holds behaviour that does not depend on the task:
offline, a context can then only help a policy survive, not walk its task's way.

It then asks whether the file names the direction at all, to a reader who knows the reward's form: per
trajectory, and per window of ``--window`` consecutive steps (random windows, seeded), the least-squares
direction ``d`` that explains the exact progress term by the torso velocity (``w d·v``), and its angle's error
from the task's direction (uniform guessing: a median of 90°). An encoder sees far less than this: it must learn
the reward's form from the data.

With ``--runs DIR ...`` it adds each run's last logged context distances (``ctx_dist_intra`` / ``ctx_dist_inter``,
metrics.jsonl): a ratio near 1 says the contexts do not separate the tasks.

    python scripts/diagnose_humanoid_data.py datasets/humanoid-dir-fast.h5 [--runs runs/v2/humanoid-dir/*/seed1]

Exit status 2 with one line for a missing file or a dataset of another family.
"""
from __future__ import annotations

import os
import sys

import numpy as np

ALIVE, CTRL, IMPACT, IMPACT_MAX = 5.0, 0.1, 5e-7, 10.0  # HumanoidDirEnv._reward's constants
FAMILIES = ("humanoid-dir", "humanoid-dir-pearl")  # the progress weight per m/s is read from the family's env


def decompose(ds) -> dict:
    """Per trajectory: length, return, and its alive / control / impact / progress parts (summed over valid
    steps); progress along its own direction (exact, from the reward) and along the other tasks' (torso proxy)."""
    mask = np.arange(ds.rewards.shape[1])[None, :] < ds.lengths[:, None]
    lo, hi = ds.ctrl_range
    ctrl = CTRL * np.square(lo + 0.5 * (ds.actions + 1.0) * (hi - lo)).sum(-1)  # the env's scale_action
    impact = np.minimum(IMPACT * np.square(ds.cfrc_next).sum(-1), IMPACT_MAX)
    progress = ds.rewards - ALIVE + ctrl + impact
    dirs = np.stack([np.cos(ds.directions), np.sin(ds.directions)], 1)  # (tasks, 2)
    w = ds.progress_weight
    proxy = w * np.einsum("ntk,mk->nm", ds.velocity * mask[..., None], dirs)  # (trajectories, tasks)
    own = proxy[np.arange(len(ds.task_id)), ds.task_id]
    own_step = w * np.einsum("ntk,nk->nt", ds.velocity, dirs[ds.task_id])
    corr = float(np.corrcoef(progress[mask], own_step[mask])[0, 1])  # how well the torso stands in for the COM
    # per step, how far the task-naming term moves between directions, against the reward's own spread
    spread = float(np.std(w * ds.velocity[mask] @ dirs.T, axis=1).mean())
    m = lambda x: (x * mask).sum(1)  # noqa: E731
    return {"length": ds.lengths.astype(float), "return": m(ds.rewards), "alive": ALIVE * mask.sum(1),
            "ctrl": -m(ctrl), "impact": -m(impact), "progress": m(progress), "proxy_own": own,
            "proxy_other": (proxy.sum(1) - own) / (dirs.shape[0] - 1), "checkpoint": ds.checkpoint_id,
            "proxy_corr": corr, "progress_step": progress, "direction_spread": spread,
            "reward_std": float(ds.rewards[mask].std()), "step_std": {k: float(x[mask].std()) for k, x in
                                                                   (("ctrl", ctrl), ("impact", impact),
                                                                    ("progress", progress))}}


def direction_errors(velocity: np.ndarray, progress_v: np.ndarray, mask: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """|angle error| (degrees) of the least-squares ``d`` with ``progress_v[n, t] = d · velocity[n, t]`` over the
    ``mask``ed steps of each row n, against the true direction ``theta[n]``: the 2x2 normal equations per row."""
    vm = velocity * mask[..., None]
    ata = np.einsum("ntk,ntl->nkl", vm, vm)
    atb = np.einsum("ntk,nt->nk", vm, progress_v * mask)
    d = np.linalg.solve(ata + 1e-9 * np.eye(2), atb[..., None])[..., 0]
    return np.degrees(np.abs(np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - theta)))))


def identifiability(ds, parts: dict, window: int, seed: int = 0) -> list[str]:
    """The direction read back from whole trajectories and from ``window``-step windows (one random window per
    trajectory long enough), as markdown rows."""
    mask = np.arange(ds.rewards.shape[1])[None, :] < ds.lengths[:, None]
    pv = parts["progress_step"] / ds.progress_weight
    theta = ds.directions[ds.task_id]
    rows = [("whole trajectories", direction_errors(ds.velocity, pv, mask, theta))]
    ok = np.flatnonzero(ds.lengths >= window)
    start = np.random.default_rng(seed).integers(0, ds.lengths[ok] - window + 1)
    idx = start[:, None] + np.arange(window)
    take = lambda x: np.take_along_axis(x[ok], idx.reshape(idx.shape + (1,) * (x.ndim - 2)), 1)  # noqa: E731
    rows.append((f"{window}-step windows", direction_errors(take(ds.velocity), take(pv),
                                                            np.ones(idx.shape, bool), theta[ok])))
    out = ["| read from | rows | median error (deg) | share within 30 deg |", "|---|---|---|---|"]
    out += [f"| {name} | {len(e)} | {np.median(e):.1f} | {(e < 30).mean():.2f} |" for name, e in rows]
    return out


class _Data:
    """The parts of one Humanoid-Dir file that ``decompose`` reads: the torso's x-y velocity (``qvel[0:2]``, after
    ``qpos[2:]`` in the Gymnasium v5 observation), the next observation's ``cfrc_ext[1:]`` (its last block), the
    actions and rewards; the actuators' control range from the env's model."""

    def __init__(self, path: str):
        import h5py

        from tcmrl.envs import get_family
        from tcmrl.errors import TcmrlError

        if not os.path.isfile(path):
            raise TcmrlError(f"{path}: no such dataset file")
        with h5py.File(path, "r") as f:
            self.family = str(f.attrs.get("family", ""))
            if self.family not in FAMILIES:
                raise TcmrlError(f"{path}: field 'family' is {self.family!r}, this script reads "
                                 f"{' or '.join(FAMILIES)} files")
            env = get_family(self.family).make_env(0)
            model = env.unwrapped.model
            # 0.25 per m/s over the step (humanoid-dir), 1.25 over the model timestep (humanoid-dir-pearl)
            self.progress_weight = 0.25 * env.unwrapped.dt / env.unwrapped._progress_seconds()
            nq, nbody, self.ctrl_range = model.nq, model.nbody, model.actuator_ctrlrange.T.copy()
            env.close()
            t = f["trajectories"]
            self.lengths, self.task_id, self.checkpoint_id = t["lengths"][:], t["task_id"][:], t["checkpoint_id"][:]
            self.velocity = t["observations"][:, :, nq - 2:nq]
            self.cfrc_next = t["next_observations"][:, :, -6 * (nbody - 1):]
            self.actions, self.rewards = t["actions"][:], t["rewards"][:]
            self.directions = f["tasks/params/direction"][:, 0]


def table(parts: dict) -> list[str]:
    cols = ("length", "return", "alive", "ctrl", "impact", "progress", "proxy_own", "proxy_other")
    out = ["| behaviour checkpoint | trajectories | " + " | ".join(cols) + " |", "|---" * (len(cols) + 2) + "|"]
    ck = parts["checkpoint"]
    for c in [*np.unique(ck), None]:
        sel = np.ones_like(ck, bool) if c is None else ck == c
        cells = " | ".join(f"{parts[k][sel].mean():.2f}" for k in cols)
        out.append(f"| {'all' if c is None else int(c)} | {int(sel.sum())} | {cells} |")
    return out


def run_rows(runs: list[str]) -> list[str]:
    from tcmrl.analysis.curves import read_curve
    from tcmrl.errors import TcmrlError

    out = ["| run | step | ctx_dist_intra | ctx_dist_inter | intra / inter |", "|---|---|---|---|---|"]
    for r in runs:
        try:
            (steps, intra), (_, inter) = read_curve(r, "ctx_dist_intra"), read_curve(r, "ctx_dist_inter")
        except TcmrlError:
            steps = []
        if len(steps):
            out.append(f"| {r} | {steps[-1]} | {intra[-1]:.3f} | {inter[-1]:.3f} | {intra[-1] / inter[-1]:.3f} |")
        else:
            out.append(f"| {r} | no context distances logged | | | |")
    return out


def main(argv: list[str] | None = None) -> int:
    from tcmrl.cli import _int_in, _Parser
    from tcmrl.errors import TcmrlError

    ap = _Parser(description=__doc__.split("\n\n")[0])  # usage errors in one line, exit 2, as the CLI's
    ap.add_argument("data", help="a humanoid-dir dataset file")
    ap.add_argument("--runs", nargs="*", default=[], help="runs whose last context distances to show")
    ap.add_argument("--window", type=_int_in(2), default=8, help="steps per window of the identifiability table "
                    "(at least 2: two unknowns per window)")
    args = ap.parse_args(argv)
    try:
        ds = _Data(args.data)
    except (TcmrlError, OSError) as e:
        print(f"diagnose_humanoid_data: {e}", file=sys.stderr)
        return 2
    parts = decompose(ds)
    print("\n".join(table(parts)))
    print(f"\nper step, the exact progress term against its torso proxy: correlation {parts['proxy_corr']:.3f}; "
          f"the proxy's spread across the tasks' directions (std) {parts['direction_spread']:.3f}, the reward's "
          f"{parts['reward_std']:.3f}; the terms' own stds: "
          + ", ".join(f"{k} {v:.3f}" for k, v in parts["step_std"].items()))
    print()
    print("\n".join(identifiability(ds, parts, args.window)))
    if args.runs:
        print()
        print("\n".join(run_rows(args.runs)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
