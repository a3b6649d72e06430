"""``tcmrl quickstart``: the whole pipeline on Point-Robot in a few minutes on 2 CPU cores.

1. collect the ``quick`` Point-Robot dataset (per-task behaviour SAC, ~15 s);
2. train TCMRL and FOCAL with the reduced ``quick`` preset (4,000 steps each, side by side);
3. meta-test both on the 20 unseen test tasks and the 80 training tasks (Algorithm 2);
4. write a report folder: returns table, context metrics, t-SNE picture, adaptation curves.

The ``quick`` preset is NOT the paper's configuration (small nets, faster target updates); it shows
the pipeline working, not the paper's numbers. See docs/results.md for those runs.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ProcessPoolExecutor

from tcmrl.files import die_with_parent


def _train_eval(args):
    cfg, run = args
    import torch

    torch.set_num_threads(1)
    from tcmrl.train import train_and_evaluate

    os.environ["TCMRL_PLAIN_PROGRESS"] = "1"  # two workers, one terminal: a line every 30 s each, no bars
    return train_and_evaluate(cfg, run, progress=True)


def quickstart(out: str = "quickstart", seed: int = 0, say=print, train_overrides: dict | None = None,
               collect_overrides: dict | None = None) -> str:
    """Run the four stages into ``out``; return the report's path (``out/report/report.md``).

    ``train_overrides`` / ``collect_overrides``: fields on top of the ``quick`` train preset and collection
    profile (the test suite runs the whole quickstart this way in seconds; the command line never sets them).
    """
    from tcmrl.analysis.report import report
    from tcmrl.config import make_train_config
    from tcmrl.data import collect, load
    from tcmrl.data.info import format_summary, summary
    from tcmrl.methods import FLAGSHIP, METHODS

    methods = sorted((m for m, cls in METHODS.items() if cls.in_quickstart), key=lambda m: (m != FLAGSHIP, m))
    names = " and ".join(METHODS[m].paper_name for m in methods)

    t0 = time.time()
    say(f"[1/4] collecting the quick Point-Robot dataset into {out}/data (behaviour SAC per task) ...")
    data = collect("point-robot", "quick", out_dir=os.path.join(out, "data"), progress=True,
                   **(collect_overrides or {}))
    say(format_summary(summary(load(data))))
    runs = {m: os.path.join(out, "runs", m) for m in methods}
    cfgs = {m: make_train_config("point-robot", m, preset="quick", data=data, seed=seed, **(train_overrides or {}))
            for m in methods}
    say(f"[2/4] training {names} side by side ({cfgs[FLAGSHIP].steps:,} gradient steps each, 'quick' preset) ... "
        f"[{time.time() - t0:.0f} s]")
    with ProcessPoolExecutor(max_workers=min(2, len(runs)), initializer=die_with_parent) as ex:
        results = dict(zip(runs, ex.map(_train_eval, [(cfgs[m], r) for m, r in runs.items()])))
    say(f"[3/4] meta-tested on 20 unseen test tasks and 80 training tasks [{time.time() - t0:.0f} s]")
    for m, r in results.items():
        say(f"  {m:6s} test tasks: return {r['ood']['return']:7.2f} (offline-context protocol "
            f"{r['ood']['offline_context_return']:.2f}; random policy {r['ood']['random_policy_return']:.2f}; "
            f"training tasks {r['id']['return']:.2f})")
    say("  (returns are minus the summed distance to the goal over 20 steps: 0 is perfect, about -20 is "
        "standing still; the paper reaches -4.7 with its full 50k-step configuration)")
    path = report(list(runs.values()), os.path.join(out, "report"))
    say(f"[4/4] report: {path} (tables, context metrics, t-SNE and adaptation plots) [{time.time() - t0:.0f} s]")
    return path
