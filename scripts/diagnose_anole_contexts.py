"""How much of ANOLE's return is lost to its search, and how much to its embeddings: meta-test a trained ANOLE
run's training tasks acting on (a) each task's own table mean mu_k (an oracle), (b) another training task's
mu, (c) ANOLE's own preference search (the method's test strategy).

    python scripts/diagnose_anole_contexts.py runs/v2/point-robot/anole-full/seed0 [--tasks 40]
"""

import argparse

import torch

from tcmrl.agent import Agent, read_split
from tcmrl.envs import get_family
from tcmrl.evaluation import TestStrategy, meta_test
from tcmrl.nets import matmul_precision


class Fixed(TestStrategy):
    random_explore = False

    def __init__(self, z):
        self.z = z

    def acting_context(self, e):
        return self.z

    def final_context(self, running):
        return self.z


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("run")
    p.add_argument("--tasks", type=int, default=40)
    a = p.parse_args()
    torch.set_num_threads(1)
    agent = Agent.load(a.run)
    cfg = agent.cfg
    fam = get_family(cfg.family, **read_split(a.run, cfg))
    ids = list(fam.train_tasks)[:a.tasks]  # training task k is row k of the table
    mu = agent.method.mu.detach()
    own_strategy = agent.method.test_strategy
    other = mu[torch.randperm(mu.shape[0], generator=torch.Generator().manual_seed(0))[:a.tasks]]
    with matmul_precision(cfg.matmul_precision):
        for name, strategy in (("own mu_k (oracle)", lambda: Fixed(mu[:a.tasks])),
                               ("another task's mu", lambda: Fixed(other)), ("ANOLE's search", own_strategy)):
            agent.method.test_strategy = strategy
            r = meta_test(agent, fam, ids, cfg.adapt_episodes, cfg.explore_steps, seed=0)["final_return"].mean()
            print(f"step {agent.step}, {a.tasks} training tasks, {name}: {r:.2f}")
    print(f"table: std of mu over tasks {mu.std(0).mean().item():.3f}, mean sigma "
          f"{agent.method.log_sigma.exp().mean().item():.3f}")


if __name__ == "__main__":
    main()
