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
        [--checkpoint RUN/checkpoints/step-0010000.pt]

The run is opened read-only (no lock, nothing written): a run still training can be read as it goes.
"""

import os
import sys

import numpy as np
import torch
from diagnose_context_terms import trainer_at  # (scripts/: this file's directory is on sys.path)

from tcmrl.cli import POSITIVE, _Parser
from tcmrl.config import load_config
from tcmrl.data.sampler import TaskData
from tcmrl.errors import TcmrlError
from tcmrl.rl.brac_sac import rl_inputs
from tcmrl.train import Trainer


@torch.no_grad()
def split_estimates(tr: Trainer, batches: int, seed: int = 0) -> dict[str, list[float]]:
    """D̂ on ``batches`` meta-batches of the training tasks and of the test tasks (``rl_batch`` transitions per
    task, ``min(meta_batch, tasks)`` tasks); the same draws for the same seed."""
    cfg, out = tr.cfg, {}
    splits = {"train": tr.data, "test": TaskData.from_dataset(tr.dataset, "test").to(tr.device)}
    own = tr.data
    try:
        for name, data in splits.items():
            tr.data, est = data, []  # context_batch encodes whatever sample() would have drawn from tr.data
            for b in range(batches):
                rng, gen = np.random.default_rng([seed, b]), torch.Generator(tr.device).manual_seed(seed * 1000 + b)
                B = min(cfg.meta_batch, data.n_tasks)
                rows = rng.choice(data.n_tasks, B, replace=False)
                rl = data.sample_transitions(rows, cfg.rl_batch, rng)
                w = data.sample_windows(rows, cfg.n_ctx_traj * tr.concat, cfg.ctx_len or None, rng)
                T = tr.seq_len * tr.concat
                ctx = {k: v.reshape(B, cfg.n_ctx_traj, T, *v.shape[3:]) for k, v in w.items()}
                ctx = tr.method.prepare_context(ctx, rows, rng)
                ctx["rows"] = rows
                batch = tr.context_batch(rl, ctx, rng, gen)
                c_rl, _ = tr.method.rl_context(batch)
                sc, _, _, a, _, _ = rl_inputs(rl, c_rl)
                a_pi = tr.ac.pi(sc, generator=gen)[0]
                est.append(float(tr.ac.dual_estimate(sc, a, a_pi, cfg.divergence)))
            out[name] = est
    finally:
        tr.data = own
    return out


def main() -> None:
    p = _Parser(prog=os.path.basename(__file__))  # the CLI's: usage errors are one line, exit 2
    p.add_argument("run")
    p.add_argument("--batches", type=POSITIVE, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint", default="", help="a kept checkpoint of the run (default: its latest)")
    a = p.parse_args()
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


if __name__ == "__main__":
    try:
        main()
    except TcmrlError as e:  # bad input: one line, status 2, as the CLI
        sys.exit(print(f"dual_heldout.py: error: {e}", file=sys.stderr) or 2)
