"""``tcmrl plot RUN... --out FILE.png``: training curves of runs, seeds pooled.

For each (family, method, variant): the mean over seeds of a logged metric against gradient steps
(default ``eval/return_ood``, the meta-test return on the test tasks logged every ``eval_every`` steps),
with a 95% Student-t band where two or more seeds have the step; one panel per family.

``tcmrl plot --midrun DIR... --out FILE.png``: the full meta-tests of one run's checkpoints, as
``scripts/midrun_eval.sh`` keeps them (``DIR/step-N/eval/results.json``, several evaluation seeds each,
both protocols): a table per run and one panel per run, beside its dataset's mean, the random policy and
the paper's Table 2 cell. The training log's ``eval/return_ood`` is one evaluation seed; these are the
numbers docs/results.md quotes for runs still in training.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict

import numpy as np

from tcmrl.errors import ConfigError


def read_curve(run_dir: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of ``metric`` in ``run_dir``'s metrics.jsonl. A last line without its newline is a write
    in progress or torn by a kill (the resume drops it, ``JsonlLogger``) and is skipped; any other line that is
    not JSON is an error naming the file and line."""
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        raise ConfigError(f"{run_dir}: not a run directory (no metrics.jsonl)")
    steps, values = [], []
    with open(path) as fh:
        for i, line in enumerate(fh):
            try:
                row = json.loads(line)
            except ValueError:
                if not line.endswith("\n"):
                    break
                raise ConfigError(f"{path}: line {i + 1} is not JSON") from None
            if isinstance(row, dict) and metric in row:
                steps.append(int(row["step"]))
                values.append(float(row[metric]))
    return np.asarray(steps), np.asarray(values)


def plot_curves(paths: list[str], out: str, metric: str = "eval/return_ood") -> dict:
    """Write the figure to ``out``; returns {(family, method, variant): (steps, mean, half, n_seeds)}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import t

    from tcmrl.config import load_config
    from tcmrl.files import save_figure
    from tcmrl.methods import get_method

    groups = defaultdict(list)
    for p in paths:
        cfg = load_config(os.path.join(p, "config.json"))
        steps, values = read_curve(p, metric)
        if len(steps):
            groups[(cfg.family, cfg.method, cfg.variant)].append(dict(zip(steps.tolist(), values.tolist())))
    if not groups:
        raise ConfigError(f"plot: none of the runs logged '{metric}' (is eval_every > 0?)")
    families = sorted({k[0] for k in groups})
    fig, axes = plt.subplots(1, len(families), figsize=(6 * len(families), 4), squeeze=False)
    summary = {}
    for ax, family in zip(axes[0], families):
        for (fam, method, variant), curves in sorted(groups.items()):
            if fam != family:
                continue
            steps = sorted(set().union(*curves))
            vals = [[c[s] for c in curves if s in c] for s in steps]
            mean = np.array([np.mean(v) for v in vals])
            half = np.array([t.ppf(0.975, len(v) - 1) * np.std(v, ddof=1) / np.sqrt(len(v)) if len(v) > 1
                             else np.nan for v in vals])
            label = get_method(method).paper_name + ("" if variant == "full" else f" ({variant})")
            ax.plot(steps, mean, marker=".", label=f"{label}, {len(curves)} seed{'s' * (len(curves) > 1)}")
            ok = ~np.isnan(half)
            if ok.any():
                ax.fill_between(np.asarray(steps)[ok], (mean - half)[ok], (mean + half)[ok], alpha=0.2)
            summary[(fam, method, variant)] = (steps, mean.tolist(), half.tolist(), len(curves))
        ax.set_title(family)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{metric}: mean over seeds, band = 95% t-interval where 2+ seeds")
    fig.tight_layout()
    save_figure(fig, out)
    return summary


def read_midrun(d: str) -> list[dict]:
    """One row per ``step-N/`` of a midrun folder, by step: the OOD and ID returns of both protocols (means over
    the evaluation seeds, and OOD's per seed), the random policy's OOD return, the dataset's mean return (the
    run's ``run.json``) and the run's identity."""
    rows = []
    names = sorted(os.listdir(d)) if os.path.isdir(d) else []
    for name in names:
        res_path = os.path.join(d, name, "eval", "results.json")
        if not (name.startswith("step-") and name[5:].isdigit() and os.path.exists(res_path)):
            continue
        try:
            with open(res_path) as fh:
                r = json.load(fh)
            ood, iid = r["ood"], r.get("id", {})
            row = {"step": int(r["step"]), "family": r["family"], "method": r["method"], "variant": r["variant"],
                   "seed": int(r["seed"]), "ood": float(ood["return"]),
                   "ood_per_seed": [float(v) for v in ood.get("return_per_eval_seed", [ood["return"]])],
                   "ood_offline": ood.get("offline_context_return"), "id": iid.get("return"),
                   "id_offline": iid.get("offline_context_return"), "random": ood.get("random_policy_return"),
                   "data": None}
        except (ValueError, KeyError, TypeError) as e:
            raise ConfigError(f"{res_path}: not a meta-test's results ({type(e).__name__}: {e})") from None
        try:
            with open(os.path.join(d, name, "run.json")) as fh:
                row["data"] = json.load(fh)["data"]["summary"]["avg_return"]
        except (OSError, ValueError, KeyError, TypeError):
            pass  # a run saved before run.json recorded its dataset's mean
        rows.append(row)
    if not rows:
        raise ConfigError(f"{d}: no step-N/eval/results.json (a folder written by scripts/midrun_eval.sh)")
    if len({(r["family"], r["method"], r["variant"], r["seed"]) for r in rows}) > 1:
        raise ConfigError(f"{d}: its step-N/ folders are meta-tests of different runs")
    return sorted(rows, key=lambda r: r["step"])


def paper_cell(family: str, method: str, split: str = "ood") -> tuple[float, float] | None:
    """(mean, ci95) of the paper's Table 2 for a family and method, or None where the paper has no cell."""
    from tcmrl.analysis.report import paper_name
    from tcmrl.envs import paper_family
    from tcmrl.paper import table2_returns

    fam, label = paper_family(family), paper_name(method)
    cells = [(r["mean"], r["ci95"]) for r in table2_returns()
             if r["family"] == fam and r["method"] == label and r["split"] == split]
    return cells[0] if cells else None


def _latest(rows: list[dict], key: str):
    """The last step's value of a per-run quantity that older meta-tests may lack (None if none has it)."""
    return next((r[key] for r in reversed(rows) if r[key] is not None), None)


def midrun_window(d: str, rows: list[dict], since: int = 0) -> list[dict]:
    """The rows of a midrun folder from step ``since`` on, or a ConfigError naming the folder if there are none."""
    window = [r for r in rows if r["step"] >= since]
    if not window:
        raise ConfigError(f"--since {since}: {d} has no checkpoint meta-test at step >= {since} "
                          f"(its last is step {rows[-1]['step']})")
    return window


def summarise_midrun(rows: list[dict], paper: tuple[float, float] | None) -> str:
    """One line on the OOD online returns of a window of checkpoints: their mean and sample s.d. over
    checkpoints, the lowest and highest with their steps, and how many lie inside the paper's interval.

    The checkpoints of a run swing (Half-Cheetah-Vel: by up to ~150 between checkpoints 2,500 steps apart), so
    the mean over the last checkpoints says more about a run than its final meta-test alone."""
    ood = np.array([r["ood"] for r in rows])
    lo, hi = int(ood.argmin()), int(ood.argmax())
    sd = f", s.d. {ood.std(ddof=1):.2f}" if len(ood) > 1 else ""
    line = (f"checkpoints at steps {rows[0]['step']}-{rows[-1]['step']} ({len(ood)}): OOD online mean {ood.mean():.2f}"
            f"{sd} over checkpoints; lowest {ood[lo]:.2f} (step {rows[lo]['step']}), highest {ood[hi]:.2f} "
            f"(step {rows[hi]['step']})")
    if paper:
        inside = int((np.abs(ood - paper[0]) <= paper[1]).sum())
        line += f"; inside the paper's {paper[0]:.2f} ± {paper[1]:.2f}: {inside} of {len(ood)}"
    return line


def format_midrun(d: str, rows: list[dict], since: int = 0) -> list[str]:
    """The rows of one midrun folder as a markdown table (n evaluation seeds; the paper's cell in the title),
    then the summary of its checkpoints from step ``since`` on (``summarise_midrun``)."""
    f = lambda v: "" if v is None else f"{v:.2f}"  # noqa: E731
    r0, data, random = rows[0], _latest(rows, "data"), _latest(rows, "random")
    paper = paper_cell(r0["family"], r0["method"])
    head = (f"{d}: {r0['family']} {r0['method']} ({r0['variant']}) seed {r0['seed']}; dataset mean {f(data)}; "
            f"random policy (OOD) {f(random)}; paper Table 2 (OOD) "
            + (f"{paper[0]:.2f} ± {paper[1]:.2f}" if paper else "none"))
    lines = [head, "", "| step | OOD online (per evaluation seed) | OOD offline-context | ID online / offline-context "
             "|", "|---|---|---|---|"]
    for r in rows:
        seeds = " ".join(f"{v:.2f}" for v in r["ood_per_seed"])
        lines.append(f"| {r['step']} | **{r['ood']:.2f}** ({len(r['ood_per_seed'])}: {seeds}) | "
                     f"{f(r['ood_offline'])} | {f(r['id'])} / {f(r['id_offline'])} |")
    return lines + ["", summarise_midrun(midrun_window(d, rows, since), paper)]


def plot_midrun(dirs: list[str], out: str, since: int = 0) -> dict:
    """Write one panel per midrun folder to ``out`` (OOD online with its evaluation seeds' range, offline-context,
    the dataset's mean, the random policy, the paper's cell with its interval, and with ``since`` > 0 the window
    that ``format_midrun`` summarises shaded); returns {dir: rows}. Nothing is drawn if a folder has no meta-test
    at or after ``since``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tcmrl.files import save_figure

    read = {d: read_midrun(d) for d in dirs}
    for d, rows in read.items():
        midrun_window(d, rows, since)
    fig, axes = plt.subplots(1, len(dirs), figsize=(6 * len(dirs), 4), squeeze=False)
    for ax, rows in zip(axes[0], read.values()):
        steps = [r["step"] for r in rows]
        ood = np.array([r["ood"] for r in rows])
        lo, hi = (np.array([f(r["ood_per_seed"]) for r in rows]) for f in (min, max))
        ax.plot(steps, ood, marker="o", label="OOD online (mean of evaluation seeds)")
        ax.fill_between(steps, lo, hi, alpha=0.2, label="evaluation seeds' range")
        off = [(r["step"], r["ood_offline"]) for r in rows if r["ood_offline"] is not None]
        if off:
            ax.plot(*zip(*off), marker="s", linestyle="--", label="OOD offline-context")
        r0 = rows[0]
        for value, style, label in ((_latest(rows, "data"), ":", "dataset mean"),
                                    (_latest(rows, "random"), "-.", "random policy")):
            if value is not None:
                ax.axhline(value, color="grey", linestyle=style, label=label)
        paper = paper_cell(r0["family"], r0["method"])
        if paper:
            ax.axhspan(paper[0] - paper[1], paper[0] + paper[1], color="tab:green", alpha=0.15,
                       label=f"paper Table 2: {paper[0]:.1f} ± {paper[1]:.1f}")
        if since > 0:
            ax.axvspan(since, steps[-1], color="grey", alpha=0.08, label=f"summarised: steps >= {since}")
        ax.set_title(f"{r0['family']} {r0['method']} seed {r0['seed']}")
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("meta-test return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("meta-tests of checkpoints (scripts/midrun_eval.sh)")
    fig.tight_layout()
    save_figure(fig, out)
    return read
