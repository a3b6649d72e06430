"""Why CORRO's contrastive pretraining can stall: how close its CVAE negatives are to the real transition, and
how far InfoNCE falls with CVAE and with RR negatives (the same encoder, data and steps).

    python scripts/diagnose_corro_negatives.py datasets/point-robot-paper.h5 [--family point-robot]

Prints the CVAE's loss, |r~ - r| of CVAE and RR negatives, and L_CORRO every 500 steps for each kind
(chance: log(1 + n_neg) = 2.833 for 16 negatives)."""

import argparse
import math

import numpy as np
import torch

from tcmrl.config import make_train_config
from tcmrl.data import TaskData, load
from tcmrl.methods import get_method
from tcmrl.nets import ContextEncoder
from tcmrl.optim import Adam


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("data")
    p.add_argument("--family", default="point-robot")
    p.add_argument("--cvae-steps", type=int, default=4000)
    p.add_argument("--steps", type=int, default=2000)
    a = p.parse_args()
    torch.set_num_threads(1)
    ds = load(a.data, family=a.family)
    data = TaskData.from_dataset(ds, "train")
    split = lambda t: ({k: v[:, 0] for k, v in t.items()}, {k: v[:, 1] for k, v in t.items()})  # noqa: E731
    for variant in ("full", "rr"):
        cfg = make_train_config(a.family, "corro", variant=variant)
        m = get_method("corro")(cfg, ds.obs_dim, ds.act_dim)
        rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)
        if m.cvae is not None:
            opt = Adam(list(m.cvae.parameters()), cfg.m.pretrain_lr)
            for _ in range(a.cvae_steps):
                t = data.sample_transitions(rng.integers(data.n_tasks, size=cfg.m.cvae_batch), 1, rng)
                loss = m.cvae.loss({k: v[:, 0] for k, v in t.items()}, cfg.m.cvae_beta, gen)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            print(f"CVAE loss after {a.cvae_steps} steps: {loss.item():.4f}")
        q, _ = split(data.sample_transitions(rng.integers(data.n_tasks, size=512), 2, rng))
        gap = (m.negatives(q, 16, gen)["ctx_rew"] - q["ctx_rew"][:, None]).abs()
        print(f"{variant}: mean |r~ - r| of the negatives {gap.mean().item():.3f} (|r| itself: "
              f"{q['ctx_rew'].abs().mean().item():.3f})")
        enc = ContextEncoder.from_config(cfg, ds.obs_dim, ds.act_dim)
        opt = Adam(list(enc.parameters()), cfg.m.pretrain_lr)
        for i in range(a.steps + 1):
            qk = split(data.sample_transitions(rng.integers(data.n_tasks, size=cfg.m.contrast_batch), 2, rng))
            loss = m.contrastive_loss(enc, *qk, gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if i % 500 == 0:
                print(f"  {variant} step {i}: L_CORRO {loss.item():.3f} (chance {math.log(17):.3f})")


if __name__ == "__main__":
    main()
