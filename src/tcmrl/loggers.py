"""Metric loggers behind one small protocol: ``log(step, metrics)`` and ``close()``.

``make_loggers(run_dir, purge_after=step)`` gives JSONL (``metrics.jsonl``), CSV (``metrics.csv``)
and TensorBoard (``tb/``), and Weights & Biases when a project is named (``wandb_project``; the
``wandb`` extra; ``WANDB_MODE=offline`` keeps it on disk). On resume, records after the checkpoint step
are dropped so that a resumed run's logs read as if it had never stopped (W&B ignores steps it has
already seen). ``log_final`` adds a finished meta-test (``tcmrl evaluate``) to TensorBoard and W&B.
"""

from __future__ import annotations

import csv
import json
import os

from tcmrl.errors import ConfigError
from tcmrl.files import atomic_open


class JsonlLogger:
    def __init__(self, path: str, purge_after: int | None = None):
        self.path = path
        if purge_after is not None and os.path.exists(path):
            with open(path) as fh:
                lines = [line for line in fh if line.strip()]
            if lines and not lines[-1].endswith("\n"):  # a write torn by a kill (or a copy taken mid-write)
                lines.pop()
            keep = [line for line in lines if json.loads(line).get("step", 0) <= purge_after]
            with atomic_open(path) as fh:
                fh.writelines(keep)
        self.fh = open(path, "a")

    def log(self, step: int, metrics: dict) -> None:
        self.fh.write(json.dumps({"step": step, **metrics}) + "\n")
        self.fh.flush()

    def close(self) -> None:
        self.fh.close()


class CsvLogger:
    """Wide format: one row per logged step, one column per metric (columns that appear later, such as
    evaluations, are added and earlier rows left empty there). The file is rewritten atomically at each
    log (a few thousand rows at most); a long-format file (step, key, value) of older runs is converted."""

    def __init__(self, path: str, purge_after: int | None = None):
        self.path = path
        self.rows: dict[int, dict] = {}
        if os.path.exists(path):
            with open(path, newline="") as fh:
                rows = list(csv.reader(fh))
            if rows and rows[0] == ["step", "key", "value"]:  # sessions 1-4
                for step, k, v in rows[1:]:
                    self.rows.setdefault(int(step), {})[k] = v
            elif rows:
                for r in rows[1:]:
                    self.rows[int(r[0])] = {k: v for k, v in zip(rows[0][1:], r[1:]) if v != ""}
        if purge_after is not None:
            self.rows = {s: r for s, r in self.rows.items() if s <= purge_after}

    def log(self, step: int, metrics: dict) -> None:
        self.rows.setdefault(step, {}).update(metrics)
        keys = list(dict.fromkeys(k for r in self.rows.values() for k in r))
        with atomic_open(self.path, newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["step", *keys])
            for s in sorted(self.rows):
                w.writerow([s, *(self.rows[s].get(k, "") for k in keys)])

    def close(self) -> None:
        pass


def tb_tag(key: str) -> str:
    """TensorBoard groups: losses/ (the objectives), eval/ (meta-tests), charts/ (everything else)."""
    if "/" in key:
        return key
    if key.startswith(("loss", "L_", "NLL")):
        return f"losses/{key}"
    return f"charts/{key}"


class TensorBoardLogger:
    def __init__(self, log_dir: str, purge_after: int | None = None):
        from torch.utils.tensorboard import SummaryWriter

        self.w = SummaryWriter(log_dir, purge_step=None if purge_after is None else purge_after + 1)

    def log(self, step: int, metrics: dict) -> None:
        for k, v in metrics.items():
            self.w.add_scalar(tb_tag(k), v, step)
        self.w.flush()

    def text(self, tag: str, text: str) -> None:
        self.w.add_text(tag, text)
        self.w.flush()

    def close(self) -> None:
        self.w.close()


class WandbLogger:
    """One W&B run per run directory: its id is kept in ``RUN/wandb_id`` so that a resumed run, and the
    meta-test that follows it, log into the same W&B run; W&B's files go under ``RUN/wandb``."""

    def __init__(self, run_dir: str, project: str, config: dict | None = None):
        try:
            import wandb
        except ImportError:
            raise ConfigError(f"config field 'wandb_project' = {project!r} needs the wandb package: "
                              "pip install 'tcmrl[wandb]'") from None
        id_path = os.path.join(run_dir, "wandb_id")
        if os.path.exists(id_path):
            with open(id_path) as fh:
                run_id = fh.read().strip()
        else:
            import secrets

            run_id = secrets.token_hex(4)  # W&B run ids: lower-case letters and digits
            with atomic_open(id_path) as fh:
                fh.write(run_id + "\n")
        name = "/".join(os.path.abspath(run_dir).split(os.sep)[-3:])  # family/method-variant/seedK of a sweep
        self.run = wandb.init(project=project, id=run_id, resume="allow", dir=run_dir, name=name, config=config,
                              settings=wandb.Settings(silent=True, console="off"))

    def log(self, step: int, metrics: dict) -> None:
        self.run.log({tb_tag(k): v for k, v in metrics.items()}, step=step)

    def text(self, tag: str, text: str) -> None:
        self.run.summary[tag] = text

    def summary(self, metrics: dict) -> None:
        self.run.summary.update(metrics)

    def close(self) -> None:
        self.run.finish()


class Loggers:
    def __init__(self, loggers: list):
        self.loggers = loggers

    def log(self, step: int, metrics: dict) -> None:
        for lg in self.loggers:
            lg.log(step, metrics)

    def text(self, tag: str, text: str) -> None:
        """Text for the loggers that show it (TensorBoard: the resolved config, the final meta-test)."""
        for lg in self.loggers:
            if hasattr(lg, "text"):
                lg.text(tag, text)

    def summary(self, metrics: dict) -> None:
        """A run's final numbers, for the loggers that keep a summary (W&B)."""
        for lg in self.loggers:
            if hasattr(lg, "summary"):
                lg.summary(metrics)

    def close(self) -> None:
        for lg in self.loggers:
            lg.close()


def make_loggers(run_dir: str, purge_after: int | None = None, tensorboard: bool = True, wandb_project: str = "",
                 config: dict | None = None, files: bool = True) -> Loggers:
    """``files``: the JSONL and CSV metric files (off for ``log_final``); ``config``: what W&B records."""
    out = []
    if files:
        out += [JsonlLogger(os.path.join(run_dir, "metrics.jsonl"), purge_after),
                CsvLogger(os.path.join(run_dir, "metrics.csv"), purge_after)]
    if tensorboard:
        out.append(TensorBoardLogger(os.path.join(run_dir, "tb"), purge_after))
    if wandb_project:
        out.append(WandbLogger(run_dir, wandb_project, config))
    return Loggers(out)


def final_metrics(results: dict) -> dict[str, float]:
    """The headline numbers of an ``evaluate_run`` result, by TensorBoard tag."""
    out = {}
    sfx = f"_{results['test_time_variant']}" if results.get("test_time_variant") else ""  # beside, not over, eval/
    for tag in ("ood", "id"):
        r = results.get(tag)
        if r:
            out[f"eval/final_return_{tag}{sfx}"] = r["return"]
            out[f"eval/random_policy_return_{tag}{sfx}"] = r["random_policy_return"]
            if "offline_context_return" in r:
                out[f"eval/offline_context_return_{tag}{sfx}"] = r["offline_context_return"]
    return out


def log_final(run_dir: str, results: dict, wandb_project: str = "") -> None:
    """A finished meta-test into the run's TensorBoard (scalars at the evaluated step and a text table) and,
    if the run logs there, its W&B run (summary)."""
    metrics = final_metrics(results)
    rows = ["| split | return | random policy | adaptation curve (per episode) |", "|---|---|---|---|"]
    for tag, name in (("ood", "test (OOD)"), ("id", "train (ID)")):
        if tag in results:
            r = results[tag]
            curve = ", ".join(f"{x:.2f}" for x in r["adaptation_curve"])
            rows.append(f"| {name} | {r['return']:.2f} | {r['random_policy_return']:.2f} | {curve} |")
    log = make_loggers(run_dir, wandb_project=wandb_project, files=False)
    try:
        log.log(int(results["step"]), metrics)
        name = "final meta-test" + (f" ({results['test_time_variant']})" if results.get("test_time_variant") else "")
        log.text(name, f"step {results['step']}, eval seed {results.get('eval_seed', 0)}\n\n"
                 + "\n".join(rows))
        log.summary(metrics)
    finally:
        log.close()
