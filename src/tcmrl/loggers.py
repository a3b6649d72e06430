"""Metric loggers behind one small protocol: ``log(step, metrics)`` and ``close()``.

``make_loggers(run_dir, purge_after=step)`` gives JSONL (``metrics.jsonl``), CSV (``metrics.csv``)
and TensorBoard (``tb/``). On resume, records after the checkpoint step are dropped so that a
resumed run's logs read as if it had never stopped.
"""

from __future__ import annotations

import csv
import json
import os

from tcmrl.files import atomic_open


class JsonlLogger:
    def __init__(self, path: str, purge_after: int | None = None):
        self.path = path
        if purge_after is not None and os.path.exists(path):
            with open(path) as fh:
                keep = [line for line in fh if line.strip() and json.loads(line).get("step", 0) <= purge_after]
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

    def close(self) -> None:
        for lg in self.loggers:
            lg.close()


def make_loggers(run_dir: str, purge_after: int | None = None, tensorboard: bool = True) -> Loggers:
    out = [JsonlLogger(os.path.join(run_dir, "metrics.jsonl"), purge_after),
           CsvLogger(os.path.join(run_dir, "metrics.csv"), purge_after)]
    if tensorboard:
        out.append(TensorBoardLogger(os.path.join(run_dir, "tb"), purge_after))
    return Loggers(out)
