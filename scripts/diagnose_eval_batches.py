"""Is a gap between a run's ID and OOD returns the tasks, the batch they roll out in, or the evaluation seed?

    python scripts/diagnose_eval_batches.py RUN [--seeds 5]

Meta-tests (Algorithm 2, the run's config) four task sets: the test tasks alone (as `tcmrl evaluate` does),
the test tasks batched with 60 training tasks, the first 20 training tasks alone, and all training tasks,
each with the evaluation seeds 0..seeds-1. Prints, per set, the mean return of the test tasks (or of the
first 20 training tasks) for each seed. If the batch mattered, the first two rows would differ beyond the
spread over seeds; if one seed's exploration episode favours a split, its column stands out.
(Session 9: the gap of ER-TRL and UNICORN on Point-Robot was the seed, docs/results.md.)"""

import argparse

import numpy as np

from tcmrl.agent import Agent, read_split
from tcmrl.envs import get_family
from tcmrl.evaluation import meta_test
from tcmrl.nets import matmul_precision


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    agent = Agent.load(args.run)
    cfg = agent.cfg
    fam = get_family(cfg.family, **read_split(args.run, cfg))
    test, train = [int(i) for i in fam.test_tasks], [int(i) for i in fam.train_tasks]
    sets = [("test tasks alone", test, test), ("test + train[20:]", train[20:] + test, test),
            ("train[:20] alone", train[:20], train[:20]), ("all train", train, train[:20])]
    with matmul_precision(cfg.matmul_precision):
        for name, ids, shown in sets:
            means = []
            for s in range(args.seeds):
                ret = dict(zip(ids, meta_test(agent, fam, ids, cfg.adapt_episodes, cfg.explore_steps,
                                              seed=s)["final_return"]))
                means.append(np.mean([ret[i] for i in shown]))
            print(f"{name:18s} ({len(ids):3d} tasks rolled out, {len(shown)} shown): per seed "
                  + " ".join(f"{m:7.2f}" for m in means) + f"  mean {np.mean(means):7.2f}")


if __name__ == "__main__":
    main()
