"""``tcmrl sweep GRID.json``: run a grid of families x methods x variants x seeds, then ``report``.

Grid file (JSON)::

    {"out": "runs/grid", "families": ["point-robot"], "methods": ["tcmrl", "focal"],
     "variants": ["full"], "seeds": [0, 1, 2], "steps": 10000,
     "data": {"point-robot": "datasets/point-robot-paper.h5"},   # or collect on demand:
     "collect_profile": "quick", "overrides": {"meta_batch": 16}}

Each trial is ``OUT/<family>/<method>-<variant>/seed<k>``: finished trials (evaluated) are
skipped, interrupted ones resume from their checkpoint. Backends: ``local`` (a process pool sized
to the cores, one torch thread per worker) and ``ray`` (Ray tasks, one CPU per trial; the same
directory layout, so ``report`` reads both).
"""

from __future__ import annotations

import itertools
import os
from concurrent.futures import ProcessPoolExecutor

from tcmrl.errors import ConfigError

GRID_KEYS = {"out", "families", "methods", "variants", "seeds", "steps", "data", "collect_profile", "overrides",
             "workers"}


def load_grid(path: str) -> dict:
    from tcmrl.config import read_json_fields

    grid = read_json_fields(path, GRID_KEYS, "grid")
    for k in ("out", "families", "methods", "seeds"):
        if k not in grid:
            raise ConfigError(f"{path}: missing grid field '{k}'")
    grid.setdefault("variants", ["full"])
    grid.setdefault("overrides", {})
    from tcmrl.config import reject_reserved

    if not isinstance(grid["overrides"], dict):
        raise ConfigError(f"{path}: grid field 'overrides' must be an object")
    reject_reserved(grid["overrides"], ("family", "method", "variant", "seed", "data", "steps", "preset"),
                    f"{path}: grid field 'overrides'")
    grid.setdefault("data", {})
    from tcmrl.methods import get_method

    for m in grid["methods"]:
        get_method(m)  # an unknown method is refused before anything runs
    return grid


def trials(grid: dict) -> list[dict]:
    from tcmrl.methods import get_method

    out = []
    for family, method, variant, seed in itertools.product(grid["families"], grid["methods"], grid["variants"],
                                                           grid["seeds"]):
        if variant not in get_method(method).variants:
            continue  # a variant is one method's (TCMRL's ablations)
        run = os.path.join(grid["out"], family, f"{method}-{variant}", f"seed{seed}")
        out.append({"family": family, "method": method, "variant": variant, "seed": seed, "run": run,
                    "steps": grid.get("steps"), "data": grid["data"].get(family),
                    "collect_profile": grid.get("collect_profile", "quick"), "overrides": grid["overrides"],
                    "data_dir": os.path.join(grid["out"], "datasets")})
    return out


def run_trial(t: dict, threads: int = 1) -> str:
    """Train (or resume) and evaluate one trial; return its run directory. Safe to call again."""
    import torch

    torch.set_num_threads(threads)
    from tcmrl.config import make_train_config
    from tcmrl.data import collect
    from tcmrl.train import train_and_evaluate

    data = t["data"] or collect(t["family"], t["collect_profile"], out_dir=t["data_dir"], progress=False)
    over = dict(t["overrides"])
    if t["steps"]:
        over["steps"] = t["steps"]
    cfg = make_train_config(t["family"], t["method"], variant=t["variant"], data=data, seed=t["seed"], **over)
    train_and_evaluate(cfg, t["run"], offline=True)  # the offline-context protocol too: one more rollout per task
    return t["run"]


def _collect_first(grid: dict) -> None:
    """Datasets are made once, before the trials fan out (parallel trials must not race on them)."""
    from tcmrl.data import collect

    for fam in grid["families"]:
        if not grid["data"].get(fam):
            grid["data"][fam] = collect(fam, grid.get("collect_profile", "quick"),
                                        out_dir=os.path.join(grid["out"], "datasets"), progress=False)


def sweep(grid: dict, backend: str = "local", workers: int = 0, report_dir: str | None = None) -> list[str]:
    _collect_first(grid)
    ts = trials(grid)
    if backend == "local":
        n = workers or grid.get("workers") or os.cpu_count() or 1
        if n == 1:
            runs = [run_trial(t) for t in ts]
        else:
            with ProcessPoolExecutor(max_workers=n) as ex:
                runs = list(ex.map(run_trial, ts))
    elif backend == "ray":
        from tcmrl.parallel import init_ray

        ray = init_ray(workers)
        remote = ray.remote(num_cpus=1)(run_trial)
        runs = ray.get([remote.remote(t) for t in ts])
    else:
        raise ConfigError(f"unknown backend '{backend}' (local | ray)")
    from tcmrl.analysis.report import report

    report(runs, report_dir or os.path.join(grid["out"], "report"))
    return runs
