"""``tcmrl plot RUN... --out FILE.png``: training curves of runs, seeds pooled.

For each (family, method, variant): the mean over seeds of a logged metric against gradient steps
(default ``eval/return_ood``, the meta-test return on the test tasks logged every ``eval_every`` steps),
with a 95% Student-t band where two or more seeds have the step; one panel per family.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict

import numpy as np

from tcmrl.errors import ConfigError


def read_curve(run_dir: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        raise ConfigError(f"{run_dir}: not a run directory (no metrics.jsonl)")
    steps, values = [], []
    with open(path) as fh:
        for i, line in enumerate(fh):
            try:
                row = json.loads(line)
            except ValueError:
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
    from tcmrl.files import atomic_path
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
    with atomic_path(out) as tmp, open(tmp, "wb") as fh:
        fig.savefig(fh, dpi=110, format=os.path.splitext(out)[1].lstrip(".") or "png")
    plt.close(fig)
    return summary
