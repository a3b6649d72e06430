"""``tcmrl report RUN... --out DIR``: aggregate runs over seeds into the paper's tables and figures.

The report is the list ``SECTIONS`` of table builders, each ``(ReportContext) -> markdown lines`` that
also writes its CSV or figure; a method adds its own tables by declaring ``variants`` / ``paper_ablations``
and ``swept_fields`` (``methods/base.py``).

Runs are grouped by (family, method, variant[, K]). Each cell is the mean over seeds ± the half-width
of the 95% Student-t confidence interval of the mean (with one seed there is no interval and the cell
says so; with two it is marked). Writes ``report.md``,
one CSV per table, adaptation-curve plots (Figure 9), a t-SNE picture per (family, method), and
Table 7 / Figure 11 from the runs that hold ``tcmrl landscape`` results.
"""

from __future__ import annotations

import csv
import json
import os
from collections import Counter, defaultdict
from dataclasses import dataclass

import numpy as np

from tcmrl.agent import RUN_INFO
from tcmrl.analysis.contexts import context_geometry, context_metrics, online_context_identification, plot_tsne
from tcmrl.config import config_from_dict, make_train_config, read_json_object, test_time_variant
from tcmrl.envs import FAMILIES, paper_family
from tcmrl.errors import ConfigError
from tcmrl.evaluation import eval_dir_name
from tcmrl.files import atomic_open, ensure_dir, save_figure
from tcmrl.methods import DEFAULT_METHOD, METHODS, get_method
from tcmrl.paper import (
    TABLE1_FAMILY,
    TABLE1_HIGHER_BETTER,
    TABLE1_KEYS,
    table1_context_metrics,
    table2_returns,
    table6_simbelief,
    table9_dataset_returns,
)


def paper_name(method: str) -> str:
    """The method's label in the paper's tables (its registered ``paper_name``)."""
    return get_method(method).paper_name or method


def mean_ci(values) -> tuple[float, float | None, int]:
    """Mean, the half-width of its 95% Student-t interval (None for fewer than two values), and n.

    Not the percentile bootstrap used until session 4, which undercovers at the seed counts used here
    (measured: ``python benchmarks/interval_coverage.py``, docs/results.md).
    """
    v = np.asarray(values, dtype=np.float64)
    n = len(v)
    if n < 2:
        return float(v.mean()), None, n
    from scipy.stats import t

    half = float(t.ppf(0.975, n - 1) * v.std(ddof=1) / np.sqrt(n))
    return float(v.mean()), half, n


def pf(paper_cell: tuple[float, float] | None) -> str:
    """A paper value (mean, ci95), or n/a where the paper has none."""
    return f"{paper_cell[0]:.2f} ± {paper_cell[1]:.2f}" if paper_cell else "n/a"


def fmt(mean: float, ci: float | None, n: int | None = None) -> str:
    """A cell: mean ± t-interval half-width; fewer than 3 seeds are marked (a 2-seed interval is very wide
    and says little)."""
    if ci is None:
        return f"{mean:.2f} (1 seed)"
    return f"{mean:.2f} ± {ci:.2f}" + (f" ({n} seeds)" if n is not None and n < 3 else "")


def swept_values(cfg) -> dict:
    """The run's values of its method's ``swept_fields`` (TCMRL: K), and whether each is the family default."""
    cls = get_method(cfg.method)
    if not cls.swept_fields:
        return {}
    default = make_train_config(cfg.family, cfg.method).method_config
    return {k: (getattr(cfg.method_config, k), getattr(cfg.method_config, k) == getattr(default, k))
            for k in cls.swept_fields}


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x)


def _check_results(res: dict, path: str) -> None:
    """The fields of ``eval/results.json`` the report reads, with their types (a damaged file is one error)."""
    if not _number(res.get("step")):
        raise ConfigError(f"{path}: field 'step' must be a number")
    for tag in ("ood", "id"):
        part = res.get(tag)
        if not isinstance(part, dict):
            raise ConfigError(f"{path}: field '{tag}' must be an object (was the run evaluated on both splits?)")
        for k in ("return", "random_policy_return", "test_time_s"):
            if not _number(part.get(k)):
                raise ConfigError(f"{path}: field '{tag}.{k}' must be a finite number")
        if "offline_context_return" in part and not _number(part["offline_context_return"]):
            raise ConfigError(f"{path}: field '{tag}.offline_context_return' must be a finite number")
        curve = part.get("adaptation_curve")
        if not isinstance(curve, list) or not curve or not all(_number(x) for x in curve):
            raise ConfigError(f"{path}: field '{tag}.adaptation_curve' must be a list of numbers")


def load_contexts(run: dict) -> dict:
    """``eval/contexts.npz`` of a run as plain arrays (object arrays are refused, never unpickled)."""
    path = os.path.join(_eval_dir(run), "contexts.npz")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError) as e:
        raise ConfigError(f"{path}: cannot read the contexts file ({type(e).__name__}: "
                          f"{str(e).splitlines()[0] if str(e) else ''})") from None


def _eval_dir(run: dict) -> str:
    """The run's meta-test directory: eval/, or eval-V/ where its results are a test-time variant's."""
    return os.path.join(run["path"], eval_dir_name(run["res"].get("test_time_variant")))


def load_runs(paths: list[str]) -> list[dict]:
    runs = []
    for p in paths:
        cfg_path, res_path = os.path.join(p, "config.json"), os.path.join(p, "eval", "results.json")
        if not os.path.exists(cfg_path):
            raise ConfigError(f"{p}: not a run directory (no config.json)")
        if not os.path.exists(res_path):
            raise ConfigError(f"{p}: not evaluated yet (no eval/results.json): run `tcmrl evaluate {p}`")
        raw = read_json_object(cfg_path, "config")
        cfg = config_from_dict(raw, cfg_path)
        res = read_json_object(res_path, "results")
        _check_results(res, res_path)
        summ = {}
        if os.path.exists(os.path.join(p, "train_summary.json")):
            summ = read_json_object(os.path.join(p, "train_summary.json"), "train summary")
        info_path = os.path.join(p, RUN_INFO)  # training's record of its starts and of the data's summary
        info = read_json_object(info_path, "run info") if os.path.exists(info_path) else {}
        swept = swept_values(cfg)
        runs.append({"path": p, "cfg": raw, "config": cfg, "res": res, "summary": summ, "info": info,
                     "variant": cfg.variant,
                     "swept": {k: v for k, (v, _) in swept.items()},
                     "default_swept": all(d for _, d in swept.values())})
        runs += _test_time_variant_runs(runs[-1])
    return runs


def _test_time_variant_runs(run: dict) -> list[dict]:
    """The run meta-tested as its method's test-time variants (``tcmrl evaluate --variant V``: ``eval-V/``),
    each an entry of its own, configured as that variant (same weights, same training summary)."""
    if run["variant"] != "full":
        return []
    out = []
    for v in get_method(run["config"].method).test_time_variants:
        res_path = os.path.join(run["path"], eval_dir_name(v), "results.json")
        if not os.path.exists(res_path):
            continue
        cfg = test_time_variant(run["config"], v)
        res = read_json_object(res_path, "results")
        _check_results(res, res_path)
        out.append({**run, "cfg": json.loads(cfg.to_json()), "config": cfg, "res": res, "variant": v})
    return out


def config_differences(runs: list[dict]) -> list[str]:
    """Config fields (other than seed) whose values differ between runs pooled into one cell.

    A field missing from an older run's config.json counts as the value it was trained with: the
    legacy value where one is recorded (``config.LEGACY_VALUES``), else this version's default.
    """
    import dataclasses

    def flat(cfg) -> dict:  # the resolved config (legacy values filled in), the method's block inlined
        d = dataclasses.asdict(cfg)
        return {**{k: v for k, v in d.items() if k != "method_config"}, **d["method_config"]}

    cfgs = [flat(r["config"] if "config" in r else config_from_dict(r["cfg"], "run config")) for r in runs]
    # where it ran and how often it saved change no result; the evaluation seeds actually used are in each
    # results.json (the report's eval-seed line), whatever the config asked
    keys = sorted(set().union(*cfgs) - {"seed", "device", "wandb_project", "checkpoint_every", "eval_seeds"})
    return [k for k in keys if len({json.dumps(c.get(k), sort_keys=True) for c in cfgs}) > 1]


def _difference_notes(groups: dict) -> list[str]:
    notes = []
    for key, rs in sorted(groups.items(), key=lambda kv: str(kv[0])):
        diff = config_differences(rs)
        if diff:
            notes.append(f"- Note: the runs pooled in {' / '.join(map(str, key))} differ in config field(s) "
                         f"{', '.join(diff)} (see each run's config.json).")
    return [""] + notes if notes else []


def _write_csv(path: str, header: list[str], rows: list[list]) -> None:
    with atomic_open(path, newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def _landscape_table(main: dict, out_dir: str) -> list[str]:
    """Table 7 / Figure 11 from the runs that have ``tcmrl landscape`` results (mean over those seeds)."""
    import shutil

    table, figs, rows, first = [], [], [], None
    for (family, method), rs in sorted(main.items()):
        dirs = [os.path.join(r["path"], "landscape") for r in rs]
        dirs = [d for d in dirs if os.path.exists(os.path.join(d, "landscape.json"))]
        if not dirs:
            continue
        ls = []
        for d in dirs:
            with open(os.path.join(d, "landscape.json")) as fh:
                ls.append(json.load(fh))
        first = first or ls[0]
        radii = sorted(ls[0]["ring_mean_dL"])
        keys = ("loss_center", "sharpness", "hessian_condition_number", "low_loss_area_fraction")
        a = {k: float(np.mean([x[k] for x in ls])) for k in keys}
        rv = {k: [x["ring_mean_dL"][k] for x in ls if x["ring_mean_dL"][k] is not None] for k in radii}
        ring = " / ".join(f"{np.mean(rv[k]):.3f}" if rv[k] else "n/a" for k in radii)  # None: grid too coarse
        table.append(f"| {family} | {method} | {len(ls)} | {a['loss_center']:.4g} | {a['sharpness']:.4f} | {ring} | "
                     f"{a['hessian_condition_number']:.3f} | {a['low_loss_area_fraction']:.3f} |")
        rows.append([family, method, len(ls)] + [a[k] for k in keys])
        png = os.path.join(dirs[0], "landscape.png")
        if os.path.exists(png):
            name = f"landscape-{family}-{method}.png"
            shutil.copyfile(png, os.path.join(out_dir, name))
            figs.append(f"![landscape {method}]({name})")
    if not rows:
        return []
    _write_csv(os.path.join(out_dir, "table7.csv"), ["family", "method", "runs", "loss_center", "sharpness",
                                                     "hessian_condition_number", "low_loss_area_fraction"], rows)
    grid, radii = first["grid"], sorted(first["ring_mean_dL"])
    return (["", f"## Table 7 / Figure 11: loss landscape of the encoder loss (`tcmrl landscape RUN`, grid "
             f"{grid}×{grid})", "", "Each method's own encoder loss (TCMRL: the full objective; FOCAL: L_Dm), so "
             "absolute values are not comparable across methods; sharpness within ε = "
             f"{first['eps']} is relative to 1 + |L0|.", "",
             f"| family | method | runs | L0 | sharpness | ring-mean ΔL r = {' / '.join(radii)} | in-plane Hessian "
             "cond. | low-loss area |", "|---|---|---|---|---|---|---|---|"] + table + [""] + figs)


def _plot_curves(groups: dict, out_dir: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    by_family = defaultdict(list)
    for (family, method), runs in groups.items():
        by_family[family].append((method, runs))
    for family, items in by_family.items():
        fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
        for ax, tag, title in ((axes[0], "ood", "test tasks (OOD)"), (axes[1], "id", "training tasks (ID)")):
            for method, runs in items:
                curves = np.array([r["res"][tag]["adaptation_curve"] for r in runs])
                x = np.arange(1, curves.shape[1] + 1)
                m = curves.mean(0)
                seeds = f"{len(runs)} seed{'s' if len(runs) > 1 else ''}"
                ax.plot(x, m, marker="o", label=f"{paper_name(method)} ({seeds})")
                if len(runs) > 1:
                    half = np.array([mean_ci(curves[:, k])[1] for k in range(curves.shape[1])])
                    ax.fill_between(x, m - half, m + half, alpha=0.25)
            rnd = np.mean([r["res"][tag]["random_policy_return"] for _, runs in items for r in runs])
            ax.axhline(rnd, color="grey", ls="--", lw=1, label="random policy")
            ax.set_xticks(x, [f"{k}" + (" (t_r random)" if k == 1 else " (eval)" if k == len(x) else "")
                              for k in x])
            ax.set_xlabel("episode")
            ax.set_title(title)
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("return")
        axes[1].legend()
        fig.suptitle(f"{family}: adaptation (mean; band: 95% t-interval over seeds where there are 2 or more)")
        fig.tight_layout()
        path = os.path.join(out_dir, f"adaptation-{family}.png")
        paths.append(save_figure(fig, path))
    return paths


def _method_tables(runs: list[dict], out_dir: str) -> list[str]:
    """Tables a method adds: its variants against the paper's ablation cells (TCMRL: Table 3), and each of
    its ``swept_fields`` (TCMRL: Table 4, K), wherever the runs hold more than one value per family."""
    md = []
    for method in sorted({r["cfg"]["method"] for r in runs}):
        cls = get_method(method)
        mine = [r for r in runs if r["cfg"]["method"] == method]
        tables = []
        if len(cls.variants) > 1:
            tables.append((f"Ablations of {cls.paper_name}" + (" (Table 3)" if cls.paper_ablations else ""),
                           "variant", lambda r: r["variant"] if r["default_swept"] else None, cls.paper_ablations))
        for field, (title, paper_fn) in cls.swept_fields.items():
            tables.append((title, field, lambda r, f=field: r["swept"][f] if r["variant"] == "full" else None,
                           paper_fn))
        for title, key, value_of, paper_fn in tables:
            groups = defaultdict(list)
            for r in mine:
                v = value_of(r)
                if v is not None:
                    groups[(r["cfg"]["family"], v)].append(r)
            if len(groups) <= len({f for f, _ in groups}):
                continue  # nothing to compare
            paper_cells = paper_fn() if paper_fn else {}
            md += ["", f"## {title}", "", f"| family | {key} | seeds | OOD | OOD (paper) | ID | ID (paper) |",
                   "|---|---|---|---|---|---|---|"]
            rows = []
            for (family, v), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], str(kv[0][1]))):
                ood = mean_ci([r["res"]["ood"]["return"] for r in rs])
                id_ = mean_ci([r["res"]["id"]["return"] for r in rs])
                p_ood, p_id = (paper_cells.get((paper_family(family), t, v)) for t in ("ood", "id"))
                md.append(f"| {family} | {v} | {len(rs)} | {fmt(*ood)} | {pf(p_ood)} | {fmt(*id_)} | {pf(p_id)} |")
                rows.append([family, v, len(rs), ood[0], ood[1], id_[0], id_[1]])
            if key == "variant" and cls.best_of_variants:
                md += _best_of_variants_rows(cls, groups)
            md += _difference_notes(groups)
            _write_csv(os.path.join(out_dir, f"{method}-{key}.csv"), ["family", key, "seeds", "ood_mean",
                                                                      "ood_ci95", "id_mean", "id_ci95"], rows)
    return md


def _best_variant(have: dict) -> str:
    """Of {variant: runs}, the variant with the higher mean OOD return."""
    return max(have, key=lambda v: np.mean([r["res"]["ood"]["return"] for r in have[v]]))


def _best_of_variants_rows(cls, groups: dict) -> list[str]:
    """The method's row as the paper reports it: per family, the variant (of ``best_of_variants``) with the
    higher mean OOD return (CORRO: the better of its CVAE and RR negatives), beside the paper's Table 2 cell."""
    paper = {(r["family"], r["split"], r["method"]): (r["mean"], r["ci95"]) for r in table2_returns()}
    out = []
    for family in sorted({f for f, _ in groups}):
        have = {v: rs for (f, v), rs in groups.items() if f == family and v in cls.best_of_variants}
        if len(have) < 2:
            continue
        best = _best_variant(have)
        rs = have[best]
        ood, id_ = (mean_ci([r["res"][t]["return"] for r in rs]) for t in ("ood", "id"))
        p_ood, p_id = (paper.get((paper_family(family), t, cls.paper_name)) for t in ("ood", "id"))
        out.append(f"| {family} | best of {', '.join(cls.best_of_variants)}: {best} | {len(rs)} | {fmt(*ood)} | "
                   f"{pf(p_ood)} | {fmt(*id_)} | {pf(p_id)} |")
    return out


@dataclass
class ReportContext:
    runs: list[dict]
    main: dict  # (family, method) -> the runs of Table 2: full variant at the default swept fields
    out_dir: str
    tsne: bool = True


def table2_returns_section(ctx: ReportContext) -> list[str]:
    """Table 2: the main comparison (each method's full variant at its default swept fields) beside the paper."""
    main, out_dir, md = ctx.main, ctx.out_dir, []
    paper = {(r["family"], r["split"], r["method"]): (r["mean"], r["ci95"]) for r in table2_returns()}
    rows, tested_as, split_by_data = [], False, False
    md += ["## Table 2: meta-test returns", "",
           "| family | method | seeds | steps | OOD (ours) | OOD (paper) | ID (ours) | ID (paper) "
           "| random policy (OOD) | offline-context OOD / ID |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for (family, method), rs in sorted(main.items()):
        p_ood = paper.get((paper_family(family), "ood", paper_name(method)))
        p_id = paper.get((paper_family(family), "id", paper_name(method)))
        why = get_method(method).no_result_families.get(family)
        if why:  # the method cannot be run faithfully here: say why instead of printing a number
            md.append(f"| {family} | {method} | {len(rs)} | | n/a: {why} | {pf(p_ood)} | n/a | {pf(p_id)} | | |")
            continue
        by_condition = _by_condition(rs)
        if len(by_condition) > 1:  # runs on other data or trained for other budgets are other experiments: a row each
            split_by_data = True
            for label, rd in by_condition:
                md.append(_table2_row(family, f"{method} [{label}]", rd, p_ood, p_id, rows))
        else:
            md.append(_table2_row(family, method, rs, p_ood, p_id, rows))
        cls = get_method(method)
        have = _variant_runs(ctx.runs, family, method, cls.best_of_variants)
        if len(have) > 1:  # the paper's row of this method: the better of its variants (CORRO, App. I.2)
            best = _best_variant(have)
            label = f"{method} (best of {', '.join(cls.best_of_variants)}: {best})"
            md.append(_table2_row(family, label, have[best], p_ood, p_id, rows))
        for v, rv in _variant_runs(ctx.runs, family, method, cls.test_time_variants).items():
            tested_as = True  # the same runs meta-tested as the variant (BASELINES.md §6: "also report idaq_native")
            md.append(_table2_row(family, f"{method} ({v}, meta-test only)", rv, p_ood, p_id, rows))
    md += _paper_only_rows(sorted({f for f, _ in main}), {paper_name(m) for _, m in main})
    md += _difference_notes(main)
    if split_by_data:
        md += ["- A method's runs on other data (another dataset content, checkpoint range or trajectories per "
               "checkpoint) or meta-tested after another number of training steps have a row each here, labelled "
               "[file, part kept] or [N steps]; the tables below pool them."]
    n_seeds = sorted({len(r["res"].get("eval_seeds", [0])) for rs in main.values() for r in rs})
    md += ["", f"A run's return is the mean over {' or '.join(map(str, n_seeds))} evaluation seed(s) "
           "(`tcmrl evaluate --eval-seeds`)" + ("; the runs differ in this, so compare them with care."
                                                if len(n_seeds) > 1 else ".")]
    md += [_backbone_note(main)]
    if tested_as:
        md += ["A row \"(V, meta-test only)\" holds the method's `full` runs meta-tested as its test-time variant V "
               "(`tcmrl evaluate RUN --variant V`): the same weights, the variant's adaptation protocol (e.g. IDAQ's "
               "`native`: its own 10 exploration episodes instead of Algorithm 2's budget), the same paper cell."]
    _write_csv(os.path.join(out_dir, "table2.csv"), ["family", "method", "seeds", "ood_mean", "ood_ci95", "id_mean",
                                                     "id_ci95", "random_ood", "paper_ood", "paper_id"], rows)
    return md


def _variant_runs(runs: list[dict], family: str, method: str, variants) -> dict[str, list[dict]]:
    """{variant: runs} of one (family, method) at the default swept fields, for the named variants present."""
    have = defaultdict(list)
    for r in runs:
        if r["cfg"]["family"] == family and r["cfg"]["method"] == method and r["default_swept"] \
                and r["variant"] in variants:
            have[r["variant"]].append(r)
    return dict(have)


def _table2_row(family: str, label: str, rs: list[dict], p_ood, p_id, rows: list) -> str:
    """One row of Table 2 (and its CSV row, appended to ``rows``)."""
    ood, id_ = mean_ci([r["res"]["ood"]["return"] for r in rs]), mean_ci([r["res"]["id"]["return"] for r in rs])
    rnd = np.mean([r["res"]["ood"]["random_policy_return"] for r in rs])
    steps = sorted({r["res"]["step"] for r in rs})
    off = "n/a"
    if all("offline_context_return" in r["res"][t] for r in rs for t in ("ood", "id")):
        off = " / ".join(fmt(*mean_ci([r["res"][t]["offline_context_return"] for r in rs])) for t in ("ood", "id"))
    rows.append([family, label, len(rs), ood[0], ood[1], id_[0], id_[1], rnd,
                 p_ood[0] if p_ood else "", p_id[0] if p_id else ""])
    return (f"| {family} | {label} | {len(rs)} | {'/'.join(map(str, steps))} | {fmt(*ood)} | {pf(p_ood)} | "
            f"{fmt(*id_)} | {pf(p_id)} | {rnd:.2f} | {off} |")


def _backbone_note(main: dict) -> str:
    """Which RL backbone the runs of Table 2 used (issue 12: GENTLE can run on its own TD3+BC)."""
    used = defaultdict(set)
    for (_, method), rs in main.items():
        for r in rs:
            used[r["config"].backbone].add(method)
    if len(used) == 1:
        return f"RL backbone: {next(iter(used))} in every run."
    return "RL backbone: " + "; ".join(f"{b} for {', '.join(sorted(ms))}" for b, ms in sorted(used.items())) + "."


def _paper_only_rows(families: list[str], shown: set[str]) -> list[str]:
    """The paper's rows of methods these runs lack, marked as the paper's: SimBelief (Table 6, an online
    method, never run here) and any Table 2 baseline not registered in this library."""
    registered = {cls.paper_name for cls in METHODS.values()}
    cells: dict[tuple, dict] = {}
    for r in table2_returns():
        if r["method"] not in registered:
            cells.setdefault((r["family"], r["method"], "not implemented in tcmrl yet"), {})[r["split"]] = r
    for r in table6_simbelief():
        why = "online meta-RL, not run here (BASELINES.md §9)"
        cells.setdefault((r["family"], r["method"], why), {})[r["split"]] = r
    out = []
    for family in families:
        for (fam, method, why), by_split in sorted(cells.items()):
            if fam == paper_family(family) and method not in shown:
                cell = {k: (v["mean"], v["ci95"]) for k, v in by_split.items()}
                out.append(f"| {family} | {method} (paper-reported only: {why}) | | | | {pf(cell.get('ood'))} | "
                           f"| {pf(cell.get('id'))} | | |")
    if out:
        return ["", "Paper-reported rows of methods not run here:", "", "| family | method | | | | OOD (paper) | "
                "| ID (paper) | | |", "|---|---|---|---|---|---|---|---|---|---|", *out]
    return out


def method_tables_section(ctx: ReportContext) -> list[str]:
    """The tables methods add (``_method_tables``)."""
    return _method_tables(ctx.runs, ctx.out_dir)


def table1_contexts_section(ctx: ReportContext) -> list[str]:
    """Table 1: context metrics (offline trajectory contexts, all tasks), averaged over seeds."""
    main, out_dir, md = ctx.main, ctx.out_dir, []
    md += ["", "## Table 1: intra-task similarity / inter-task distinctness of contexts", "",
           "Offline trajectory contexts (10 per task, all tasks). Intra: same-task pairs; inter: different tasks.",
           "", "| family | method | intra cos ↑ | intra euclid ↓ | intra L1 ↓ | inter cos ↓ | inter euclid ↑ | "
           "inter L1 ↑ |", "|---|---|---|---|---|---|---|---|"]
    rows, geo_rows = [], []
    for (family, method), rs in sorted(main.items()):
        ms, gs = [], []
        for r in rs:
            z = load_contexts(r)
            c, ids = z["offline_contexts"], z["offline_task_ids"]
            ms.append(context_metrics(c.reshape(-1, c.shape[-1]), np.repeat(ids, c.shape[1])))
            gs.append(context_geometry(c, z["offline_task_scalar"] if "offline_task_scalar" in z else None))
        avg = {k: float(np.mean([m[k] for m in ms])) for k in ms[0]}
        md.append(f"| {family} | {method} | " + " | ".join(f"{avg[k]:.4f}" for k in TABLE1_KEYS) + " |")
        rows.append([family, method] + [avg[k] for k in TABLE1_KEYS])
        geo_rows.append([family, method] + [float(np.mean([g[k] for g in gs])) if k in gs[0] else float("nan")
                                            for k in GEOMETRY_KEYS])
    _write_csv(os.path.join(out_dir, "table1.csv"), ["family", "method", *TABLE1_KEYS], rows)
    _write_csv(os.path.join(out_dir, "context_geometry.csv"), ["family", "method", *GEOMETRY_KEYS], geo_rows)
    ours = {paper_name(r[1]): dict(zip(TABLE1_KEYS, r[2:])) for r in rows if r[0] == TABLE1_FAMILY}
    md += table1_against_paper(ours)
    md += ["", "Under the cosines (`context_geometry`, same contexts): cosine is measured from the origin, so a shared "
           "offset (e.g. tanh units saturated for every task: constant dims) makes distinct tasks look alike; "
           "between-task share = η², the share of the contexts' variance between task centroids; PC1 share and "
           "|ρ(PC1, task parameter)| (Spearman): how much of the centroids' spread lies on one axis and whether it "
           "orders the tasks by their parameter.", "",
           "| family | method | constant dims | offset / spread | between-task share | PC1 share | |ρ(PC1, task)| |",
           "|---|---|---|---|---|---|---|"]
    md += [f"| {f} | {m} | {g[0]:.1f} | {g[1]:.2f} | {g[2]:.3f} | {g[3]:.3f} | "
           + ("" if np.isnan(g[4]) else f"{g[4]:.3f}") + " |" for f, m, *g in geo_rows]
    return md


GEOMETRY_KEYS = ["constant_dims", "offset_ratio", "between_task_share", "pc1_share", "pc1_task_rank_corr"]


def table1_against_paper(ours: dict[str, dict[str, float]]) -> list[str]:
    """The paper's Table 1 rows beside ours on its family, and per metric the order (best first) of every method
    measured here against the paper's order of those it has; the paper ranks TCMRL first on all six, so the
    last column says whether TCMRL is first here. ``ours``: the paper's method label -> the six metrics."""
    if not ours:
        return []
    paper = {r["method"]: r for r in table1_context_metrics()}
    md = ["", f"The paper's Table 1 ({TABLE1_FAMILY}; contexts of its own runs, so only the orderings compare):", "",
          "| method | " + " | ".join(TABLE1_KEYS) + " |", "|---|" + "---|" * len(TABLE1_KEYS)]
    md += [f"| {m} (paper) | " + " | ".join(f"{r[k]:.4f}" for k in TABLE1_KEYS) + " |" for m, r in paper.items()]
    if len(ours) < 2:
        return md + ["", f"Orderings need two methods measured on {TABLE1_FAMILY}; here only {', '.join(ours)}."]
    md += ["", "| metric | order here (best first) | the paper's order of these | TCMRL first here |",
           "|---|---|---|---|"]
    for k in TABLE1_KEYS:
        def rank(table, names):
            return sorted(names, key=lambda m: table[m][k], reverse=TABLE1_HIGHER_BETTER[k])

        here = rank(ours, ours)
        there = rank(paper, [m for m in ours if m in paper])
        first = "n/a" if "TCMRL" not in ours else ("yes" if here[0] == "TCMRL" else "no")
        md.append(f"| {k} | {' > '.join(here)} | {' > '.join(there) if len(there) > 1 else '(not in the paper)'} |"
                  f" {first} |")
    return md


def online_contexts_section(ctx: ReportContext) -> list[str]:
    """Online contexts: does the context inferred during meta-testing identify the task? (every variant)"""
    runs, out_dir, md = ctx.runs, ctx.out_dir, []
    groups = defaultdict(list)
    for r in runs:
        groups[(r["cfg"]["family"], r["cfg"]["method"], r["variant"])].append(r)
    md += ["", "## Online contexts: task identification during meta-testing (test tasks)", "",
           "Per adaptation episode (the first with random actions, then the policy; the last is the evaluation "
           "rollout): share of test tasks whose episode context is nearest to their own offline-context centroid, "
           "and the distance to it over the mean distance between task centroids (`analysis.contexts."
           "online_context_identification`). Mean over seeds.", "",
           "| family | method | variant | seeds | accuracy per episode | relative distance per episode |",
           "|---|---|---|---|---|---|"]
    rows = []
    for (family, method, variant), rs in sorted(groups.items()):
        accs, rels = [], []
        for r in rs:
            z = load_contexts(r)
            o = online_context_identification(z["ood_episode_contexts"], z["ood_task_ids"], z["offline_contexts"],
                                              z["offline_task_ids"])
            accs.append(o["accuracy"])
            rels.append(o["rel_distance"])
        acc, rel = np.mean(accs, 0), np.mean(rels, 0)
        md.append(f"| {family} | {method} | {variant} | {len(rs)} | {' → '.join(f'{a:.2f}' for a in acc)} | "
                  f"{' → '.join(f'{d:.2f}' for d in rel)} |")
        rows.append([family, method, variant, len(rs), " ".join(f"{a:.4f}" for a in acc),
                     " ".join(f"{d:.4f}" for d in rel)])
    _write_csv(os.path.join(out_dir, "online_contexts.csv"), ["family", "method", "variant", "seeds",
                                                              "accuracy_per_episode", "rel_distance_per_episode"], rows)
    return md


def iqm(x) -> float:
    """Interquartile mean: the mean of the middle 50% (scipy's trimmed mean at 25% each side; Agarwal et
    al., 2021, rliable)."""
    from scipy.stats import trim_mean

    return float(trim_mean(np.asarray(x, dtype=np.float64), 0.25))


def probability_of_improvement(x, y) -> float:
    """P(X > Y) for one run X of a method and one Y of another, ties counting half (the Mann-Whitney U
    statistic over n·m; rliable's probability of improvement on one task)."""
    x, y = np.asarray(x, dtype=np.float64)[:, None], np.asarray(y, dtype=np.float64)[None, :]
    return float(((x > y) + 0.5 * (x == y)).mean())


def aggregate_section(ctx: ReportContext) -> list[str]:
    """Across families: normalised scores (0 = random policy, 1 = the paper's TCMRL on that family), their
    IQM over all runs of a method, and the probability of improvement between methods averaged over the
    families both ran (families as tasks, as rliable does)."""
    paper = {(r["family"], r["split"], r["method"]): r["mean"] for r in table2_returns()}
    scores = defaultdict(dict)  # method -> family -> normalised OOD returns of its seeds
    for (family, method), rs in ctx.main.items():
        top = paper.get((paper_family(family), "ood", get_method(DEFAULT_METHOD).paper_name))
        if top is None:
            continue
        vals = [(r["res"]["ood"]["return"] - r["res"]["ood"]["random_policy_return"])
                / (top - r["res"]["ood"]["random_policy_return"]) for r in rs]
        scores[method][family] = vals
    if len(scores) < 2:
        return []
    methods = sorted(scores)
    md = ["", "## Aggregate over families: IQM and probability of improvement (OOD)", "",
          "Normalised score per run: (return − random policy) / (the paper's TCMRL − random policy), so 0 is "
          "random and 1 the paper's TCMRL on that family. IQM: interquartile mean over all runs of a method. "
          "P(row > column): probability that a run of the row method beats one of the column method, "
          "averaged over the families both have (Agarwal et al., 2021). Few seeds: read as descriptive.", "",
          "| method | families | runs | IQM | " + " | ".join(f"P(> {m})" for m in methods) + " |",
          "|---|---|---|---|" + "---|" * len(methods)]
    for m in methods:
        allv = [v for f in scores[m].values() for v in f]
        cells = []
        for o in methods:
            common = sorted(set(scores[m]) & set(scores[o]))
            cells.append("—" if o == m or not common else
                         f"{np.mean([probability_of_improvement(scores[m][f], scores[o][f]) for f in common]):.2f}")
        md.append(f"| {m} | {len(scores[m])} | {len(allv)} | {iqm(allv):.3f} | " + " | ".join(cells) + " |")
    return md


def share_of_data(ret: float, rnd: float, data: float | None) -> float | None:
    """(return − random) / (data − random): the share of the way from the random policy to the data's average
    return; None where the data is unknown or no better than random (no way to go)."""
    return (ret - rnd) / (data - rnd) if data is not None and data > rnd else None


def data_relative_section(ctx: ReportContext) -> list[str]:
    """Returns relative to the data each side learnt from: our datasets are not the paper's (Table 9), so a return
    is also read as the share (return − random) / (data − random) of the way from the random policy to the data's
    average, ours on each run's dataset (run.json's summary), the paper's on its Table 9. The paper reports no
    random policy; ours stands in on both sides (same tasks, reward and horizon). The table's IQM pools runs over
    families as the aggregate section does."""
    paper = {(r["family"], r["split"], r["method"]): r["mean"] for r in table2_returns()}
    t9 = table9_dataset_returns()
    rows, md = [], []
    scores, paper_share = defaultdict(list), defaultdict(dict)  # method -> its runs' shares; -> family -> paper's
    for (family, method), rs in sorted(ctx.main.items()):
        if get_method(method).no_result_families.get(family):  # Table 2 says why it has no number: none here either
            continue
        recs = [_data_record(r) for r in rs]
        have = [(r, rec["avg"]) for r, rec in zip(rs, recs) if rec is not None]
        if not have:
            continue
        rnd = float(np.mean([r["res"]["ood"]["random_policy_return"] for r, _ in have]))
        ours = [x for x in (share_of_data(r["res"]["ood"]["return"], r["res"]["ood"]["random_policy_return"], avg)
                            for r, avg in have) if x is not None]
        p_ood, p_data = paper.get((paper_family(family), "ood", paper_name(method))), t9.get(paper_family(family))
        p_frac = share_of_data(p_ood, rnd, p_data) if p_ood is not None else None
        data = float(np.mean([avg for _, avg in have]))
        ood = mean_ci([r["res"]["ood"]["return"] for r, _ in have])
        cell = fmt(*mean_ci(ours)) if ours else "n/a (data not above random)"
        blank = lambda x: "" if x is None else x  # noqa: E731
        rows.append([family, method, len(have), data, ood[0], rnd, np.mean(ours) if ours else "", blank(p_data),
                     blank(p_ood), blank(p_frac)])
        md.append(f"| {family} | {method} | {len(have)} | {data:.2f} | {fmt(*ood)} | {rnd:.2f} | {cell} | "
                  f"{'n/a' if p_data is None else f'{p_data:.2f}'} | {'n/a' if p_ood is None else f'{p_ood:.2f}'} | "
                  f"{'n/a' if p_frac is None else f'{p_frac:.2f}'} |")
        if ours and p_frac is not None:
            scores[method] += ours
            paper_share[method][family] = p_frac
    if not md:
        return []
    _write_csv(os.path.join(ctx.out_dir, "data_relative.csv"), ["family", "method", "runs", "data_avg", "ood_mean",
                                                              "random_ood", "share_of_data", "paper_data_avg",
                                                              "paper_ood", "paper_share_of_data"], rows)
    out = ["", "## Returns relative to the data (OOD)", "",
           "Share of the way from the random policy to the data's average return: (return − random) / (data − "
           "random); 1 = the data's level. Ours: each run's own dataset (Table 9 below). The paper's: its Table 2 "
           "on its Table 9, with our random-policy return on both sides (the paper reports none), so that column "
           "is approximate. Data averages are over all tasks; returns are OOD.", "",
           "| family | method | runs | data (ours) | OOD (ours) | random policy | share of data (ours) "
           "| data (paper) | OOD (paper) | share of data (paper) |",
           "|---|---|---|---|---|---|---|---|---|---|", *md]
    if scores:
        out += ["", "| method | families | runs | IQM of share (ours) | mean share, the paper on those families |",
                "|---|---|---|---|---|"]
        for m, v in sorted(scores.items()):
            out.append(f"| {m} | {len(paper_share[m])} | {len(v)} | {iqm(v):.3f} | "
                       f"{np.mean(list(paper_share[m].values())):.3f} |")
    return out


def table8_cost_section(ctx: ReportContext) -> list[str]:
    """Table 8: cost per run on this machine."""
    main, md = ctx.main, []
    md += ["", "## Table 8: cost per run (this machine)", "",
           "| family | method | seeds | train steps/s | train time (s) | pretraining (steps, s) "
           "| test time (s, OOD; threads) | peak RSS (GiB) |",
           "|---|---|---|---|---|---|---|---|"]
    for (family, method), rs in sorted(main.items()):
        sps = np.mean([r["summary"].get("steps_per_s", np.nan) for r in rs])
        tt = np.mean([r["summary"].get("train_time_s", np.nan) for r in rs])
        et = np.mean([r["res"]["ood"]["test_time_s"] for r in rs])
        mem = np.mean([r["summary"].get("peak_rss_gib_this_process", np.nan) for r in rs])
        pre = "none"  # CORRO and GENTLE pretrain (apart from the RL steps: BASELINES.md rule 3)
        if any("pretrain_steps" in r["summary"] for r in rs):
            pre = (f"{np.mean([r['summary'].get('pretrain_steps', 0) for r in rs]):.0f}, "
                   f"{np.mean([r['summary'].get('pretrain_time_s', 0) for r in rs]):.0f}")
        md.append(f"| {family} | {method} | {len(rs)} | {sps:.2f} | {tt:.0f} | {pre} | {et:.2f} "
                  f"({_threads_cell(rs)}) | {mem:.2f} |")
    md += ["", "Test time: wall clock of one evaluation seed's online meta-test of the test tasks (Algorithm 2), "
           "with the torch threads in brackets (? = not recorded: evaluated before they were); a meta-test this "
           "small is dominated by per-step overhead, so it depends on the threads and on the machine's load more "
           "than on the method."]
    return md


def _precision_note(run: dict) -> str:
    """", bf16 matmuls" for a run whose training ran them; a run configured bf16 on a CPU without bf16 units
    (run.json's starts record the precision each start really ran at) says it ran in exact float32."""
    if run["cfg"].get("matmul_precision", "ieee") == "ieee":
        return ""
    starts = run["info"].get("starts", [])
    ran = {s["matmul_precision"] for s in starts if "matmul_precision" in s}
    if ran == {"ieee"}:
        return ", bf16 configured, ran exact float32 (no bf16 units)"
    return ", bf16 matmuls" + (" (some starts float32)" if "ieee" in ran else "")


def _threads_cell(rs: list[dict]) -> str:
    """The torch thread counts the runs' meta-tests used: "1", "1-2", "?" where a results.json lacks them."""
    ts = {r["res"].get("torch_threads") for r in rs}
    known = sorted(t for t in ts if t is not None)
    cells = [str(known[0]) if len(known) == 1 else f"{known[0]}-{known[-1]}"] if known else []
    return ", ".join(cells + ["?"] * (None in ts))


DATA_PART_FIELDS = ("data_first_checkpoint", "data_last_checkpoint", "data_traj_per_checkpoint")


def data_key(r: dict) -> tuple:
    """What a run trained on: its dataset's content (run.json's fingerprint, else the path) and the part of it kept
    (checkpoint range, trajectories per checkpoint): runs that differ here are not seeds of one experiment."""
    return (r.get("info", {}).get("data", {}).get("fingerprint") or r["cfg"].get("data", ""),
            tuple(r["cfg"].get(k, 0) for k in DATA_PART_FIELDS))


def _data_part(ck: tuple) -> str:
    return (f", checkpoints {ck[0]}..{ck[1] or 'last'}" if any(ck[:2]) else "") + (
        f", {ck[2]} trajectories per checkpoint and task" if ck[2] else "")


def _by_data(rs: list[dict]) -> list[tuple[str, list[dict]]]:
    """The runs grouped by ``data_key``, each group labelled by file name, part kept and (where one name has two
    contents) the content's first 8 hex digits; in the order first seen."""
    groups: dict = {}
    for r in rs:
        groups.setdefault(data_key(r), []).append(r)
    paths = {k: os.path.normpath(g[0]["cfg"].get("data", "")) for k, g in groups.items()}
    short = Counter(os.path.basename(p) for p in set(paths.values()))  # one file name in two folders: name the folder
    shown = {k: os.path.join(os.path.basename(os.path.dirname(p)), os.path.basename(p))
             if short[os.path.basename(p)] > 1 else os.path.basename(p) for k, p in paths.items()}
    names = Counter((shown[k], k[1]) for k in groups)
    out = []
    for (content, ck), g in groups.items():
        name = shown[(content, ck)]
        tag = f", content {str(content)[:8]}" if names[(name, ck)] > 1 else ""
        out.append((name + _data_part(ck) + tag, g))
    return out


def _by_condition(rs: list[dict]) -> list[tuple[str, list[dict]]]:
    """``_by_data``'s groups, each split again by the step its meta-test is of where the runs differ in it (a 40k run
    and 10k runs of one method are two budgets, not seeds); a label names only what differs."""
    by_data, steps = _by_data(rs), {r["res"]["step"] for r in rs}
    if len(steps) == 1:
        return by_data
    out = []
    for label, rd in by_data:
        for step in sorted({r["res"]["step"] for r in rd}):
            parts = ([label] if len(by_data) > 1 else []) + [f"{step} steps"]
            out.append((", ".join(parts), [r for r in rd if r["res"]["step"] == step]))
    return out


def _data_record(r: dict) -> dict | None:
    """What the report knows of the data a run learnt from: family, profile, average return, fingerprint and the
    CPU kind it was written on. From the summary training recorded in run.json (no dataset needed), else from the
    dataset file (a run older than the summary; the run's checkpoint range applied), else None."""
    d, rec = r["cfg"]["data"], r.get("info", {}).get("data", {})
    summ = rec.get("summary")
    if summ:
        family, profile, avg = summ["family"], summ["profile"], float(summ["avg_return"])
    elif os.path.exists(d):
        from tcmrl.data import load

        ds = load(d, verify=False).with_checkpoints(*data_key(r)[1])
        family, profile, avg = ds.family, ds.profile, float(ds.returns().mean())
    else:
        return None
    return dict(family=family, profile=profile, avg=avg, fp=rec.get("fingerprint"),
                cpu=((summ or {}).get("written_on") or {}).get("capability"))


def table9_datasets_section(ctx: ReportContext) -> list[str]:
    """Table 9: the average return of the datasets the runs used, one row per dataset content (run.json's
    fingerprint). One file name with two contents means the runs used two collections of one profile (remade on
    different kinds of CPU, docs/data.md): the table says so, since runs compare only on one content."""
    rows: dict = {}
    for r in ctx.runs:
        key = data_key(r)  # a checkpoint range is other data from the same file
        if key in rows:
            rows[key]["n"] += 1
            continue
        rec = _data_record(r)
        if rec is None:
            continue
        rows[key] = dict(rec, name=os.path.basename(r["cfg"]["data"]), profile=rec["profile"] + _data_part(key[1]),
                         n=1)
    names = Counter(name for name, _ in {(v["name"], v["fp"]) for v in rows.values()})  # contents per file name
    t9 = table9_dataset_returns()
    md = ["", "## Table 9: average return of the offline datasets", "", "| family | dataset | ours | paper | runs |",
          "|---|---|---|---|---|"]
    for v in rows.values():
        tag = ""
        if names[v["name"]] > 1:  # the same name, other content: say which collection
            tag = f", content {v['fp'][:8] if v['fp'] else 'unrecorded'}"
            tag += f" written on {v['cpu']}" if v["cpu"] else ""
        md.append(f"| {v['family']} | {v['name']} ({v['profile']}{tag}) | {v['avg']:.2f} | "
                  f"{t9.get(paper_family(v['family']), 'n/a')} | {v['n']} |")
    if any(n > 1 for n in names.values()):
        md += ["", "A dataset name with two contents: those runs trained on different collections of one profile "
               "(remade on another kind of CPU; docs/data.md), so compare runs within one content."]
    return md


def figures_section(ctx: ReportContext) -> list[str]:
    """Figure 9 (adaptation curves) and Figure 5 (t-SNE of contexts)."""
    main, out_dir, md = ctx.main, ctx.out_dir, []
    md += ["", "## Figures", ""]
    for p in _plot_curves(main, out_dir):
        md.append(f"![adaptation]({os.path.basename(p)})")
    if ctx.tsne:
        for (family, method), rs in sorted(main.items()):
            z = load_contexts(rs[0])
            c, ids, test = z["offline_contexts"], z["offline_task_ids"], z["offline_is_test"]
            # 10 training and 10 test tasks, as the paper's Figure 5
            rng = np.random.default_rng(0)
            pick = np.concatenate([rng.permutation(np.flatnonzero(~test))[:10],
                                   rng.permutation(np.flatnonzero(test))[:10]])
            scal = np.repeat(z["offline_task_scalar"][pick], c.shape[1]) if "offline_task_scalar" in z else None
            path = plot_tsne(c[pick].reshape(-1, c.shape[-1]), np.repeat(ids[pick], c.shape[1]),
                             np.repeat(test[pick], c.shape[1]), os.path.join(out_dir, f"tsne-{family}-{method}.png"),
                             title=f"{method} on {family}: t-SNE of contexts (dots train, crosses test tasks)",
                             task_scalar=scal, scalar_name=FAMILIES[family].task_scalar_name)
            md.append(f"![t-SNE]({os.path.basename(path)})")
    return md


def landscape_section(ctx: ReportContext) -> list[str]:
    """Table 7 / Figure 11 from the runs that hold ``tcmrl landscape`` results."""
    return _landscape_table(ctx.main, ctx.out_dir)

# The report, top to bottom: each builder returns its markdown lines (and writes its CSV / figures).
SECTIONS = [table2_returns_section, aggregate_section, data_relative_section, method_tables_section,
            table1_contexts_section, online_contexts_section, table8_cost_section, table9_datasets_section,
            figures_section, landscape_section]


def report(paths: list[str], out_dir: str, tsne: bool = True) -> str:
    runs = load_runs(paths)
    if not runs:
        raise ConfigError("report: no runs given")
    ensure_dir(out_dir, "the report's --out directory")
    main = defaultdict(list)
    for r in runs:
        if r["variant"] == "full" and r["default_swept"]:
            main[(r["cfg"]["family"], r["cfg"]["method"])].append(r)
    ctx = ReportContext(runs, main, out_dir, tsne)
    md = ["# tcmrl report", "", f"{len(runs)} runs. Cells: mean ± half-width of the 95% Student-t interval of "
          "the mean over seeds (one seed: no interval; two: marked). Paper values from its Table 2 (6 seeds).", ""]
    for section in SECTIONS:
        md += section(ctx)
    swept = lambda r: "".join(f", {k}={v}" for k, v in r["swept"].items())  # noqa: E731
    bb = lambda r: r["cfg"].get("backbone", "brac_sac")  # noqa: E731
    md += ["", "Runs:", ""] + [f"- `{_eval_dir(r) if 'test_time_variant' in r['res'] else r['path']}` "
                                 f"({r['cfg']['method']}, {r['variant']}{swept(r)}, seed "
                                 f"{r['cfg']['seed']}, step {r['res']['step']}{_precision_note(r)}, backbone {bb(r)})"
                                 for r in runs]
    path = os.path.join(out_dir, "report.md")
    with atomic_open(path) as fh:
        fh.write("\n".join(md) + "\n")
    return path
