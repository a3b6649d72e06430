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
    """Long format (step, key, value): robust to metrics that appear later (e.g. evaluations)."""

    def __init__(self, path: str, purge_after: int | None = None):
        if purge_after is not None and os.path.exists(path):
            with open(path) as fh:
                rows = [r for r in csv.reader(fh)]
            keep = [rows[0]] + [r for r in rows[1:] if int(r[0]) <= purge_after] if rows else []
            with atomic_open(path, newline="") as fh:
                csv.writer(fh).writerows(keep)
        new = not os.path.exists(path)
        self.fh = open(path, "a", newline="")
        self.w = csv.writer(self.fh)
        if new:
            self.w.writerow(["step", "key", "value"])

    def log(self, step: int, metrics: dict) -> None:
        for k, v in metrics.items():
            self.w.writerow([step, k, v])
        self.fh.flush()

    def close(self) -> None:
        self.fh.close()


class TensorBoardLogger:
    def __init__(self, log_dir: str, purge_after: int | None = None):
        from torch.utils.tensorboard import SummaryWriter

        self.w = SummaryWriter(log_dir, purge_step=None if purge_after is None else purge_after + 1)

    def log(self, step: int, metrics: dict) -> None:
        for k, v in metrics.items():
            self.w.add_scalar(k, v, step)
        self.w.flush()

    def close(self) -> None:
        self.w.close()


class Loggers:
    def __init__(self, loggers: list):
        self.loggers = loggers

    def log(self, step: int, metrics: dict) -> None:
        for lg in self.loggers:
            lg.log(step, metrics)

    def close(self) -> None:
        for lg in self.loggers:
            lg.close()


def make_loggers(run_dir: str, purge_after: int | None = None, tensorboard: bool = True) -> Loggers:
    out = [JsonlLogger(os.path.join(run_dir, "metrics.jsonl"), purge_after),
           CsvLogger(os.path.join(run_dir, "metrics.csv"), purge_after)]
    if tensorboard:
        out.append(TensorBoardLogger(os.path.join(run_dir, "tb"), purge_after))
    return Loggers(out)
