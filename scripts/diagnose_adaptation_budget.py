"""How does a run's OOD return grow with the number of adaptation episodes (Algorithm 2, its own strategy)?

    python scripts/diagnose_adaptation_budget.py RUN [RUN ...] [--episodes 2 10] [--seeds 5]

Meta-tests the test tasks of each run with every budget of ``--episodes`` (adaptation episodes before the
final deterministic one; the run's config gives 2), each over the evaluation seeds 0..seeds-1, and prints the
mean return per budget. Made to put IDAQ's native budget (10 exploration episodes, `tcmrl evaluate --variant
native`) beside the other methods at the same budget (docs/results.md, session 11). Reads the run only.
"""

import argparse

import numpy as np
import torch

from tcmrl.agent import Agent, load_run_data, read_split
from tcmrl.envs import get_family
from tcmrl.evaluation import meta_test, strategy_train_contexts
from tcmrl.nets import matmul_precision


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--episodes", type=int, nargs="+", default=[2, 10])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    for run in args.runs:
        agent = Agent.load(run)
        cfg = agent.cfg
        fam = get_family(cfg.family, **read_split(run, cfg))
        cells = []
        with matmul_precision(cfg.matmul_precision):
            tc = strategy_train_contexts(agent, load_run_data(run, cfg))
            for e in args.episodes:
                r = [meta_test(agent, fam, fam.test_tasks, e, cfg.explore_steps, seed=s, train_contexts=tc)
                     ["final_return"].mean() for s in range(args.seeds)]
                cells.append(f"{e} episodes {np.mean(r):.2f}")
        print(f"{run} ({cfg.method}, {cfg.variant}): " + "; ".join(cells), flush=True)


if __name__ == "__main__":
    main()
