"""D̂ of a run's dual critic on transitions it trained on and on transitions it never saw (read-only).

α follows D̂ (Eq. 13's constraint, SPEC §7: α ← clip(α + alpha_lr·(D̂ − target), 0, α_max)), and D̂ is read on the
batch the dual critic has just trained on: the training tasks' transitions, each seen hundreds of times in a
MuJoCo run. ``scripts/dual_bias_probe.py`` showed on a synthetic β that such a critic memorises the data set's
pairs (D̂ rises above 0 at KL 0 on them, stays at ~0 on fresh β actions). This reads the same on a real run:
D̂ with fresh policy samples, each task with its own offline context as in training, on meta-batches of

- the training tasks (what α follows), and
- the test tasks (the same family, never in D's batches: a critic that had learned a β-vs-π discriminant that
  generalises reads there what it reads on the training tasks, up to the tasks' shift).

    python scripts/dual_heldout.py runs/v2/hopper-rand-params/tcmrl-full/seed0 [--batches 8] [--seed 0]
        [--checkpoint RUN/checkpoints/step-0010000.pt] [--refit STEPS --holdout 0.2 --every 500]

``--refit STEPS``: the test tasks differ from the training tasks in dynamics as well, so the split above bounds
the memorised share without measuring it. The refit measures it on the training tasks alone: a dual critic of the
run's shape, freshly initialised, is trained as ``update_dual`` trains it (the run's ``dual_iters``, ``dual_lr``,
penalty, fresh policy samples) against the checkpoint's fixed policy and contexts, on a random ``1 - holdout`` of
each training task's trajectories; every ``--every`` steps it prints D̂ on those (seen) trajectories and on the
held-out rest of the same tasks. Seen above held-out is the critic learning the data set's pairs; held-out D̂ is the
bound's reading of KL(pi || beta) itself.

The run is opened read-only (no lock, nothing written): a run still training can be read as it goes.
"""

import copy
import os
import sys

import numpy as np
import torch
from diagnose_context_terms import trainer_at  # (scripts/: this file's directory is on sys.path)

from tcmrl.cli import POSITIVE, _Parser
from tcmrl.config import load_config
from tcmrl.data.sampler import TaskData
from tcmrl.errors import TcmrlError
from tcmrl.optim import Adam
from tcmrl.rl.brac_sac import ActorCritic, rl_inputs
from tcmrl.train import Trainer


@torch.no_grad()
def split_estimates(tr: Trainer, batches: int, seed: int = 0) -> dict[str, list[float]]:
    """D̂ on ``batches`` meta-batches of the training tasks and of the test tasks (``rl_batch`` transitions per
    task, ``min(meta_batch, tasks)`` tasks); the same draws for the same seed."""
    cfg, out = tr.cfg, {}
    splits = {"train": tr.data, "test": TaskData.from_dataset(tr.dataset, "test").to(tr.device)}
    for name, data in splits.items():
        est = []
        for b in range(batches):
            rng, gen = np.random.default_rng([seed, b]), torch.Generator(tr.device).manual_seed(seed * 1000 + b)
            rows = rng.choice(data.n_tasks, min(cfg.meta_batch, data.n_tasks), replace=False)
            rl, ctx = tr.sample_at(rows, data, rng)
            c_rl, _ = tr.method.rl_context(tr.context_batch(rl, ctx, rng, gen))
            sc, _, _, a, _, _ = rl_inputs(rl, c_rl)
            est.append(float(tr.ac.dual_estimate(sc, a, tr.ac.pi(sc, generator=gen)[0], cfg.divergence)))
        out[name] = est
    return out


@torch.no_grad()
def task_contexts(tr: Trainer, seed: int) -> torch.Tensor:
    """One offline context per training task (n_tasks, latent), from its own windows, as training infers it."""
    cfg, out = tr.cfg, []
    rng, gen = np.random.default_rng([seed, 3]), torch.Generator(tr.device).manual_seed(seed)
    all_rows = np.arange(tr.data.n_tasks)
    for rows in np.array_split(all_rows, int(np.ceil(len(all_rows) / cfg.meta_batch))):
        rl, ctx = tr.sample_at(rows, rng=rng)
        out.append(tr.method.rl_context(tr.context_batch(rl, ctx, rng, gen))[0])
    return torch.cat(out)


def refit(tr: Trainer, steps: int, holdout: float, every: int, seed: int = 0, batches: int = 4):
    """Train a fresh dual critic on the seen trajectories (module docstring); yields ``(step, D̂ seen, D̂ held
    out)`` at step 0 and every ``every`` steps, each over the same ``batches`` meta-batches of each side."""
    cfg, data = tr.cfg, tr.data
    try:  # (the split dual_holdout makes: TaskData.split_trajectories)
        seen, held = (d.to(tr.device) for d in data.split_trajectories(holdout, seed))
    except ValueError as e:
        raise TcmrlError(f"--holdout: {e}") from None
    c = task_contexts(tr, seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        fresh = ActorCritic(data.field_dims()["obs"], data.field_dims()["act"], cfg.latent, cfg.hidden,
                            cfg.n_hidden, cfg.alpha_init).dual.to(tr.device)
    ac = copy.deepcopy(tr.ac)  # the run's policy, a fresh critic: update_dual trains only ``ac.dual``
    ac.dual = fresh
    opt = Adam(fresh.parameters(), cfg.dual_lr)
    B = min(cfg.meta_batch, data.n_tasks)

    def inputs(rows, side, rng):
        rl = side.sample_transitions(rows, cfg.rl_batch, rng)
        sc = torch.cat([rl["obs"], c[torch.as_tensor(rows, device=c.device)][:, None].expand(
            -1, cfg.rl_batch, -1)], -1)
        return sc.reshape(len(rows) * cfg.rl_batch, -1), rl["act"].reshape(len(rows) * cfg.rl_batch, -1)

    def read(side, tag):
        est = []
        with torch.no_grad():
            for b in range(batches):
                rng, gen = np.random.default_rng([seed, tag, b]), torch.Generator(tr.device).manual_seed(b)
                sc, a = inputs(rng.choice(data.n_tasks, B, replace=False), side, rng)
                est.append(float(ac.dual_estimate(sc, a, ac.pi(sc, generator=gen)[0], cfg.divergence)))
        return float(np.mean(est))

    rng, gen = np.random.default_rng([seed, 11]), torch.Generator(tr.device).manual_seed(seed + 1)
    yield 0, read(seen, 1), read(held, 2)
    for step in range(1, steps + 1):
        sc, a = inputs(rng.choice(data.n_tasks, B, replace=False), seen, rng)
        with torch.no_grad():
            dist = tuple(x.detach() for x in ac.pi_dist(sc))
        ac.update_dual(sc, a, cfg, opt, gen, dist=dist)
        if step % every == 0 or step == steps:
            yield step, read(seen, 1), read(held, 2)


def main() -> None:
    p = _Parser(prog=os.path.basename(__file__))  # the CLI's: usage errors are one line, exit 2
    p.add_argument("run")
    p.add_argument("--batches", type=POSITIVE, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint", default="", help="a kept checkpoint of the run (default: its latest)")
    p.add_argument("--refit", type=int, default=0, help="train a fresh dual critic for this many steps (above)")
    p.add_argument("--holdout", type=float, default=0.2)
    p.add_argument("--every", type=POSITIVE, default=500)
    a = p.parse_args()
    if a.refit < 0 or not 0 < a.holdout < 1:
        p.error("--refit must be >= 0 and --holdout in (0, 1)")
    torch.set_num_threads(1)
    cfg = load_config(f"{a.run}/config.json")
    if not (cfg.brac or cfg.train_dual_without_brac) or cfg.backbone != "brac_sac":
        raise TcmrlError(f"{a.run}/config.json: this run trains no dual critic (backbone {cfg.backbone!r}, "
                         f"brac {cfg.brac})")
    tr = trainer_at(a.run, cfg, a.checkpoint) if a.checkpoint else Trainer(cfg, a.run, resume=True, read_only=True)
    est = split_estimates(tr, a.batches, a.seed)
    print(f"{a.run}: step {tr.step}, alpha {float(tr.ac.alpha_used(cfg)):.1f}, target {cfg.target_divergence}, "
          f"form {cfg.divergence!r}")
    for name, e in est.items():
        print(f"  {name}: D̂ {np.mean(e):.4f} ± {np.std(e) / np.sqrt(len(e)):.4f} over {len(e)} meta-batches")
    print(f"  train - test: {np.mean(est['train']) - np.mean(est['test']):.4f}")
    if a.refit:
        print(f"  refit: a fresh dual critic on {1 - a.holdout:.0%} of each training task's trajectories")
        for step, d_seen, d_held in refit(tr, a.refit, a.holdout, a.every, a.seed):
            print(f"    step {step}: D̂ seen {d_seen:.4f}, held out {d_held:.4f}", flush=True)


if __name__ == "__main__":
    try:
        main()
    except TcmrlError as e:  # bad input: one line, status 2, as the CLI
        sys.exit(print(f"dual_heldout.py: error: {e}", file=sys.stderr) or 2)
