"""``tcmrl sweep GRID.json``: run a grid of families x methods x variants x seeds, then ``report``.

Grid file (JSON)::

    {"out": "runs/grid", "families": ["point-robot"], "methods": ["tcmrl", "focal"],
     "variants": ["full"], "seeds": [0, 1, 2], "steps": 10000,
     "data": {"point-robot": "datasets/point-robot-paper.h5"},   # or collect on demand:
     "collect_profile": "quick", "overrides": {"meta_batch": 16},
     "axes": {"K": [8, 16, 32]},                                   # any config field as a grid axis
     "start_from": "runs/short"}        # optional: train the trials of another root on, leaving those as they are

Each trial is ``OUT/<family>/<method>-<variant>[-<field><value>...]/seed<k>`` (one ``-field value`` per
axis): finished trials (evaluated at the requested steps) are skipped, interrupted ones resume from their
checkpoint with the config they started with. With ``start_from`` a trial that has no checkpoint yet begins
from the same trial's last checkpoint under that root (its files copied, its meta-test not): a finished 10k run
is trained on to 40k under a new ``out`` while its 10k result stays where it is. A trial directory whose saved
config disagrees with a field the grid sets (an override or an axis) is not reused: that trial fails, naming
the field. One failing trial does not stop the others: each failure is written to ``<trial>/error.log`` and
listed at the end (``tcmrl sweep`` then exits with status 1). While it runs, a status of every trial (done /
running / queued / failed, its step and last metric) is shown: a live table on a terminal, a plain line
every ``status_every`` seconds elsewhere (``SweepMonitor``). Backends: ``local`` (a process pool sized to
the cores, one torch thread per worker) and ``ray`` (Ray tasks, one CPU per trial; the same
directory layout, so ``report`` reads both; a cluster needs a file system shared by every node for
OUT and the data).
"""

from __future__ import annotations

import itertools
import json
import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor

from tcmrl.errors import ConfigError
from tcmrl.files import die_with_parent

GRID_KEYS = {"out", "families", "methods", "variants", "seeds", "steps", "data", "collect_profile", "overrides",
             "workers", "axes", "start_from"}
RESERVED = ("family", "method", "variant", "seed", "data", "steps", "preset")  # set by the grid's own fields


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
    reject_reserved(grid["overrides"], RESERVED, f"{path}: grid field 'overrides'")
    grid.setdefault("axes", {})
    if not isinstance(grid["axes"], dict) or not all(isinstance(v, list) and v for v in grid["axes"].values()):
        raise ConfigError(f"{path}: grid field 'axes' must map config fields to non-empty lists of values")
    reject_reserved(grid["axes"], RESERVED, f"{path}: grid field 'axes'")
    for k in ("families", "methods", "variants", "seeds"):
        if not isinstance(grid[k], list) or not grid[k]:
            raise ConfigError(f"{path}: grid field '{k}' must be a non-empty list")
    if not isinstance(grid["out"], str) or not grid["out"]:
        raise ConfigError(f"{path}: grid field 'out' must be a directory path")
    start = grid.get("start_from")
    if start is not None and not (isinstance(start, str) and start):
        raise ConfigError(f"{path}: grid field 'start_from' must be a directory path")
    if start is not None and os.path.abspath(start) == os.path.abspath(grid["out"]):
        raise ConfigError(f"{path}: grid field 'start_from' is the grid's own 'out' ({start}): a run resumes "
                          "there already; name the root of the runs to train on")
    grid.setdefault("data", {})
    from tcmrl.config import FAMILY_DEFAULTS, TrainConfig, split_fields
    from tcmrl.methods import get_method

    for f in grid["families"]:
        if f not in FAMILY_DEFAULTS:
            raise ConfigError(f"{path}: grid field 'families': unknown family '{f}' (choose from "
                              f"{', '.join(FAMILY_DEFAULTS)})")
    if not all(isinstance(s, int) and not isinstance(s, bool) for s in grid["seeds"]):
        raise ConfigError(f"{path}: grid field 'seeds' must be a list of integers")
    steps = grid.get("steps")
    if steps is not None and not (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1):
        raise ConfigError(f"{path}: grid field 'steps' must be an integer >= 1, got {steps!r}")
    classes = [get_method(m) for m in grid["methods"]]
    for v in grid["variants"]:  # a variant is one method's: one no method of the grid has would run nothing
        if not any(v in cls.variants for cls in classes):
            names = sorted({n for cls in classes for n in cls.variants})
            raise ConfigError(f"{path}: grid field 'variants': no method of the grid has variant '{v}' "
                              f"(choose from {', '.join(names)})")
    for cls in classes:  # unknown methods and wrongly typed overrides are refused before anything runs
        split_fields(cls, grid["overrides"], f"{path}: grid field 'overrides'", lenient=True)
        known = cls.field_names() | set(TrainConfig.__dataclass_fields__)
        for k, values in grid["axes"].items():
            if k in known:
                for v in values:
                    split_fields(cls, {k: v}, f"{path}: grid field 'axes'")
    return grid


def trials(grid: dict) -> list[dict]:
    from tcmrl.config import TrainConfig
    from tcmrl.methods import get_method

    out = []
    axes, start = grid.get("axes", {}), grid.get("start_from")
    for family, method, variant in itertools.product(grid["families"], grid["methods"], grid["variants"]):
        cls = get_method(method)
        if variant not in cls.variants:
            continue  # a variant is one method's (TCMRL's ablations)
        known = cls.field_names() | set(TrainConfig.__dataclass_fields__)
        names = sorted(k for k in axes if k in known)  # an axis of another method's field (K) does not apply
        for point, seed in itertools.product(itertools.product(*(axes[k] for k in names)), grid["seeds"]):
            axis_values = dict(zip(names, point))
            name = f"{method}-{variant}" + "".join(f"-{k}{v}" for k, v in axis_values.items())
            run = os.path.join(grid["out"], family, name, f"seed{seed}")
            out.append({"family": family, "method": method, "variant": variant, "seed": seed, "run": run,
                        "start_from": os.path.join(start, family, name, f"seed{seed}") if start else None,
                        "steps": grid.get("steps"), "data": grid["data"].get(family),
                        "collect_profile": grid.get("collect_profile", "quick"),
                        "overrides": {**grid["overrides"], **axis_values},
                        "data_dir": os.path.join(grid["out"], "datasets")})
    return out


def run_trial(t: dict, threads: int = 1) -> str:
    """Train (or resume) and evaluate one trial; return its run directory. Safe to call again."""
    import torch

    torch.set_num_threads(threads)
    from tcmrl.data import collect
    from tcmrl.train import train_and_evaluate

    data = t["data"] or collect(t["family"], t["collect_profile"], out_dir=t["data_dir"], progress=False)
    cfg = _trial_config(t, data=data, **({"steps": t["steps"]} if t["steps"] else {}))
    if t.get("start_from"):
        start_from(t["start_from"], t["run"])
    _check_saved_config(t["run"], cfg, t["overrides"])
    train_and_evaluate(cfg, t["run"], offline=True)  # the offline-context protocol too: one more rollout per task
    return t["run"]


# what a resume reads; the source's meta-test (eval/), summary, error log and lock stay behind
_NOT_CARRIED = ("eval", "train_summary.json", "error.log")


def start_from(src: str, run: str) -> bool:
    """Give ``run`` the training state of ``src`` (grid field ``start_from``) if ``run`` has no checkpoint yet:
    ``src``'s checkpoint and the files its resume reads (config, metrics, split, kept checkpoints) are copied,
    the checkpoint last, so that an interrupted copy is simply copied again. ``src`` is only read. Returns
    whether it copied. The resume that follows checks the copied config against the grid's fields."""
    import shutil

    from tcmrl.agent import CHECKPOINT
    from tcmrl.files import RunLock, atomic_path

    if os.path.exists(os.path.join(run, CHECKPOINT)):
        return False
    if not os.path.exists(os.path.join(src, CHECKPOINT)):
        raise ConfigError(f"{src}: no {CHECKPOINT} to start {run} from (grid field 'start_from'; a "
                          "finished run keeps it in runs/, and in evidence/inflight/ with KEEP_FINISHED=1)")
    if RunLock.held(src):
        raise ConfigError(f"{src}: still training (its run lock is held); start {run} from it once it has finished")
    os.makedirs(run, exist_ok=True)
    names = sorted(n for n in os.listdir(src) if n not in _NOT_CARRIED and not n.startswith("."))
    for name in [n for n in names if n != CHECKPOINT] + [CHECKPOINT]:
        a, b = os.path.join(src, name), os.path.join(run, name)
        if os.path.isdir(a):  # kept checkpoints: a folder, replaced whole
            tmp = b + ".start-from-tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(a, tmp)
            shutil.rmtree(b, ignore_errors=True)
            os.replace(tmp, b)
        else:
            with atomic_path(b) as tmp:
                shutil.copy2(a, tmp)
    return True


def _checkpoint_summary(run: str) -> dict | None:
    """Step, training time and pretraining time of a run's checkpoint, read memory-mapped (a GENTLE
    checkpoint is > 1 GB while pretraining), or None without one."""
    import torch

    from tcmrl.agent import CHECKPOINT

    path = os.path.join(run, CHECKPOINT)
    if not os.path.exists(path):
        return None
    try:
        st = torch.load(path, weights_only=True, mmap=True, map_location="cpu")
        return {"step": int(st["step"]), "train_time": float(st.get("train_time", 0.0)),
                "pretrain_time": float(st.get("pretrain_time", 0.0))}
    except Exception as e:  # noqa: BLE001  (a damaged checkpoint is a state to show, not a crash of the listing)
        return {"error": f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"}


def _last_step(path: str) -> int | None:
    """The last ``step`` of a ``*.jsonl`` log (pretraining has its own step axis)."""
    return _last_metrics_of(path).get("step")


def _timed_rate(d: str) -> float | None:
    """Training seconds per step of the run in ``d``: its ``train_summary.json`` (written at the end of any
    ``fit``), else its checkpoint's training time (a run still in training); None if it has neither."""
    try:
        with open(os.path.join(d, "train_summary.json")) as fh:
            s = json.load(fh)
        return float(s["train_time_s"]) / int(s["step"])
    except (OSError, ValueError, KeyError, TypeError, ZeroDivisionError):
        pass
    ck = _checkpoint_summary(d)
    return ck["train_time"] / ck["step"] if ck and "error" not in ck and ck["step"] and ck["train_time"] else None


def _seconds_per_step(run: str, cfg=None) -> tuple[float, str] | None:
    """Mean training seconds per step for a run without a checkpoint of its own, and what it was timed on
    (``"seeds"`` or one run's path), from the nearest runs that have one: (1) its sibling seeds (same root,
    family, method and variant), else (2) the same family, method and variant under another root beside it
    (``runs/v2-40k/...`` is timed on ``runs/v2/...``), else (3) the same family with another method or
    variant under any of those roots, else (4) with ``cfg`` (the trial's config), a run of the same method
    and variant on another family, its rate scaled by the FLOPs of a step at ``cfg`` over those of a step at
    its saved config (``bench.step_flops``: seconds each, counted on random data of the family's shapes; on
    this CPU steps/s followed the FLOP ratio within 4%, docs/results.md session 25). Tiers 2-4 are a planning
    figure only: another budget, another machine or method (FOCAL steps cost less than TCMRL's) may run at
    another rate, so the plan names the run used."""
    import glob

    mv_dir = os.path.dirname(run)
    fam_dir = os.path.dirname(mv_dir)
    roots = os.path.dirname(os.path.dirname(fam_dir)) or "."
    family, mv = os.path.basename(fam_dir), os.path.basename(mv_dir)
    me = os.path.abspath(run)
    tiers = [sorted(glob.glob(os.path.join(glob.escape(mv_dir), "*"))),
             sorted(glob.glob(os.path.join(glob.escape(roots), "*", family, mv, "*"))),
             sorted(glob.glob(os.path.join(glob.escape(roots), "*", family, "*", "*")))]
    seen: set[str] = {me}
    for k, dirs in enumerate(tiers):
        timed = []
        for d in dirs:
            if os.path.abspath(d) in seen or not os.path.isdir(d):
                continue
            seen.add(os.path.abspath(d))
            rate = _timed_rate(d)
            if rate:
                timed.append((d, rate))
        if timed:
            basis = "seeds" if k == 0 else ", ".join(d for d, _ in timed[:2]) + (" ..." if len(timed) > 2 else "")
            return sum(r for _, r in timed) / len(timed), basis
    return _flop_scaled_rate(glob.glob(os.path.join(glob.escape(roots), "*", "*", mv, "*")), family,
                             os.path.dirname(fam_dir), cfg)


def _flop_scaled_rate(dirs: list[str], family: str, root: str, cfg) -> tuple[float, str] | None:
    """Tier 4 of ``_seconds_per_step``: a timed run in ``dirs`` of another family with a readable config, its
    seconds per step times the FLOP ratio of the two configs' steps. The run taken is of the family nearest
    in observation + action size (tiny nets run far below the CPU's FLOP rate: a Point-Robot step says
    little about a Humanoid one), under the trial's own ``root`` first (most likely this machine's)."""
    from tcmrl.config import load_config
    from tcmrl.envs import FAMILIES, get_family

    if cfg is None:
        return None

    def size(f: str) -> int:
        fam = get_family(f)
        return fam.obs_dim + fam.act_dim

    fam_of = {d: os.path.basename(os.path.dirname(os.path.dirname(d))) for d in dirs}
    sizes = {f: size(f) for f in set(fam_of.values()) | {family} if f in FAMILIES}
    order = sorted((d for d in dirs if fam_of[d] != family and fam_of[d] in sizes),
                   key=lambda d: (abs(sizes[fam_of[d]] - sizes[family]), not d.startswith(root + os.sep), d))
    for d in order:
        rate = _timed_rate(d)
        if not rate:
            continue
        try:
            other = load_config(os.path.join(d, "config.json"))
        except ConfigError:
            continue
        ratio = _cached_flops(cfg) / _cached_flops(other)
        return rate * ratio, f"{d} x {ratio:.2f} (FLOPs per step)"
    return None


_FLOPS: dict[str, int] = {}


def _cached_flops(cfg) -> int:
    """``bench.step_flops`` once per config in a process: the seeds of a trial, its budget and its data file
    share one count."""
    import dataclasses

    from tcmrl.bench import step_flops

    key = dataclasses.replace(cfg, seed=0, steps=0, data="").to_json()
    if key not in _FLOPS:
        _FLOPS[key] = step_flops(cfg)
    return _FLOPS[key]


def trial_state(t: dict) -> dict:
    """Where one trial stands, from its files alone (nothing is written, no lock is taken):
    ``done`` (evaluated at its steps), ``running`` (another process holds its run lock), ``to evaluate``
    (trained, not meta-tested), ``pretraining`` / ``partial`` (a checkpoint to resume from), ``failed``
    (``error.log`` newer than the checkpoint; ``other data`` if it says the resume was refused on a remade
    dataset), ``not started``. ``hours_left``: the remaining RL steps at this run's own mean rate (its
    checkpoint's training time), else at the rate of the nearest timed runs (``_seconds_per_step``: sibling
    seeds, then the same trial under another root, then the family's other methods, then another family's
    run of the method scaled by FLOPs per step; the note names the run for the last three); pretraining
    time left is not estimated."""
    from tcmrl.files import RunLock
    from tcmrl.train import evaluated_at

    run, steps = t["run"], t["steps"] or _default_steps(t)
    out = {"run": run, "steps": steps, "step": 0, "state": "not started", "hours_left": None, "note": ""}
    if evaluated_at(run) >= steps:
        return {**out, "state": "done", "step": steps, "hours_left": 0.0}
    ck = _checkpoint_summary(run)
    if ck is None and t.get("start_from"):  # a trial to be started from another root's checkpoint
        ck = _checkpoint_summary(t["start_from"])
        out["note"] = f"starts from {t['start_from']}" if ck else f"start_from: {t['start_from']} has no checkpoint"
    if ck and "error" in ck:
        return {**out, "state": "failed", "note": f"checkpoint unreadable: {ck['error']}"}
    own = (ck["train_time"] / ck["step"], "own") if ck and ck["step"] else None
    rate, basis = own or _seconds_per_step(run, _trial_config(t, strict=False)) or (None, "")
    if ck:
        out["step"] = ck["step"]
        if ck["step"] >= steps:
            out.update(state="to evaluate", hours_left=0.0)
        elif ck["step"] == 0:
            done = _last_step(os.path.join(run, "pretrain_metrics.jsonl"))
            out.update(state="pretraining", note=f"pretraining step {done}, {ck['pretrain_time'] / 3600:.2f} h so far"
                       if done is not None else "")
        else:
            out["state"] = "partial"
    elif os.path.exists(os.path.join(run, "metrics.jsonl")):
        logged = _last_step(os.path.join(run, "metrics.jsonl"))
        out["note"] = f"logged to step {logged} before any checkpoint: restarts at 0"
    err = os.path.join(run, "error.log")
    if os.path.exists(err) and out["state"] != "to evaluate":
        ck_time = os.path.getmtime(os.path.join(run, "checkpoint.pt")) if ck else 0.0
        if os.path.getmtime(err) > ck_time:
            out.update(_failure(err))
    if RunLock.held(run):
        logged = _last_step(os.path.join(run, "metrics.jsonl"))
        note = f"last checkpoint at step {ck['step']}" if ck else "no checkpoint yet"
        if ck and ck["step"] >= steps:
            note = f"meta-testing (trained to step {ck['step']})"
        out.update(state="running", step=logged or out["step"], note=note)
    if out["hours_left"] is None and rate:
        out["hours_left"] = (steps - out["step"]) * rate / 3600
        if basis not in ("own", "seeds"):
            out["note"] = "; ".join(filter(None, [out["note"], f"estimate timed on {basis}"]))
    if out["state"] == "not started" and t["data"] and not os.path.exists(t["data"]):
        out["note"] = "; ".join(filter(None, [f"dataset {t['data']} not made yet", out["note"]]))
    return out


def _failure(err: str) -> dict:
    """A failed trial's state and note from its ``error.log``: the error's last line, so that ``--plan`` tells a
    crash from a refusal. A resume refused because the dataset file now holds other content (remade on another
    kind of CPU, docs/data.md) is ``other data``: that run waits for its own file and is not to be rerun."""
    with open(err, errors="replace") as fh:
        lines = [ln.strip() for ln in fh if ln.strip()]
    last = lines[-1] if lines else ""
    if "not the dataset run" in last:
        return {"state": "other data", "note": f"the dataset differs from the run's (see {err})"}
    return {"state": "failed", "note": f"{last[:120]} (see {err})" if last else f"see {err}"}


def _trial_config(t: dict, strict: bool = True, **extra):
    """The trial's TrainConfig (``run_trial`` adds its dataset and steps in ``extra``); ``strict=False``: None
    where the grid's overrides do not make one (the plan still lists the trial; running it reports the error)."""
    from tcmrl.config import make_train_config

    try:
        return make_train_config(t["family"], t["method"], variant=t["variant"], seed=t["seed"],
                                 **{**t["overrides"], **extra})
    except ConfigError:
        if strict:
            raise
        return None


def _default_steps(t: dict) -> int:
    return _trial_config(t).steps


def plan(grids: list[dict]) -> list[dict]:
    """``trial_state`` of every trial of ``grids`` (a trial listed by two grids is shown once)."""
    seen, rows = set(), []
    for g in grids:
        for t in trials(g):
            if t["run"] not in seen:
                seen.add(t["run"])
                rows.append(trial_state(t))
    return rows


def format_plan(rows: list[dict]) -> list[str]:
    """The plan as plain lines: one per trial, then the totals (what is still to run, in core-hours)."""
    width = max(len(r["run"]) for r in rows)
    lines = [f"{'trial':<{width}}  {'state':<12} {'step':>13}  {'left (est.)':>11}  note"]
    for r in rows:
        left = "" if r["hours_left"] is None else f"{r['hours_left']:.2f} h"
        lines.append(f"{r['run']:<{width}}  {r['state']:<12} {r['step']:>6}/{r['steps']:<6}  {left:>11}  {r['note']}")
    todo = [r for r in rows if r["state"] != "done"]
    known = sum(r["hours_left"] or 0.0 for r in todo)
    unknown = sum(r["hours_left"] is None for r in todo)
    lines.append(f"{len(rows) - len(todo)}/{len(rows)} done; {len(todo)} to run: {known:.1f} core-hours of RL "
                 "steps estimated" + (f", {unknown} without an estimate (no timed run of the family)" if unknown
                                      else "")
                 + "; pretraining and meta-testing not included")
    return lines


def _check_saved_config(run: str, cfg, requested: dict) -> None:
    """A trial directory is reused only if its saved config agrees with every field the grid sets."""
    from tcmrl.config import load_config

    path = os.path.join(run, "config.json")
    if not os.path.exists(path):
        return
    from tcmrl.config import RUNTIME_FIELDS

    saved = load_config(path)
    for k in requested:
        if k in RUNTIME_FIELDS:
            continue
        mine = getattr(cfg.method_config, k) if hasattr(cfg.method_config, k) else getattr(cfg, k)
        theirs = getattr(saved.method_config, k, None) if hasattr(cfg.method_config, k) else getattr(saved, k)
        if mine != theirs:
            raise ConfigError(f"{run}: holds a run with {k}={theirs!r}, the grid asks {k}={mine!r} "
                              "(use another 'out' or make the field an axis)")


def safe_trial(t: dict, threads: int = 1) -> dict:
    """``run_trial`` that reports a failure instead of raising it (written to ``<run>/error.log``)."""
    import traceback

    try:
        return {"run": run_trial(t, threads), "ok": True}
    except Exception as e:  # noqa: BLE001  (one trial's failure, whatever it is, must not stop the grid)
        log = os.path.join(t["run"], "error.log")
        try:
            os.makedirs(t["run"], exist_ok=True)
            with open(log, "w") as fh:
                fh.write(traceback.format_exc())
        except OSError:
            log = None
        return {"run": t["run"], "ok": False, "error": f"{type(e).__name__}: {e}", "log": log}


class SweepResult(list):
    """The run directories of the trials that finished; ``failures``: the others (run, error, log)."""

    failures: list[dict]


def _last_metrics(run: str) -> dict:
    """The last logged step of a trial and its latest meta-test return (or Q loss), from ``metrics.jsonl``."""
    return _last_metrics_of(os.path.join(run, "metrics.jsonl"))


def _last_metrics_of(path: str) -> dict:
    out: dict = {}
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            start = max(0, fh.tell() - 65536)
            fh.seek(start)
            lines = fh.read().decode("utf-8", "replace").splitlines()[1 if start else 0:]  # a cut first line
    except OSError:
        return out
    for line in lines:
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        out["step"] = rec.get("step", out.get("step"))
        for k in ("eval/return_ood", "loss_q"):
            if k in rec:
                out[k] = rec[k]
    return out


class SweepMonitor:
    """The state of every trial while a sweep runs. A trial is done or failed when its result came back,
    running when its run directory was written since the sweep started (any backend: the files are the
    signal), else queued (possibly with steps from an earlier, interrupted sweep)."""

    def __init__(self, ts: list[dict], every: float = 60.0, stream=None):
        self.ts, self.every, self.stream = ts, every, stream or sys.stdout
        self.start = time.time()
        self.results: dict[str, dict] = {}
        self._stop = threading.Event()
        self._thread = None
        self._live = None

    def finished(self, r: dict) -> None:
        self.results[r["run"]] = r

    def _touched(self, run: str) -> bool:
        for f in ("metrics.jsonl", "config.json", "checkpoint.pt"):
            try:
                if os.path.getmtime(os.path.join(run, f)) >= self.start:
                    return True
            except OSError:
                pass
        return False

    def rows(self) -> list[dict]:
        out = []
        for t in self.ts:
            r = self.results.get(t["run"])
            state = ("done" if r["ok"] else "failed") if r else ("running" if self._touched(t["run"]) else "queued")
            m = _last_metrics(t["run"])
            metric = (f"return_ood {m['eval/return_ood']:.2f}" if "eval/return_ood" in m else
                      f"loss_q {m['loss_q']:.3g}" if "loss_q" in m else "")
            out.append({"run": t["run"], "state": state, "step": m.get("step"), "steps": t.get("steps"),
                        "metric": metric, "error": r.get("error") if r and not r["ok"] else None})
        return out

    def line(self) -> str:
        rows = self.rows()
        count = {s: sum(r["state"] == s for r in rows) for s in ("done", "running", "queued", "failed")}
        head = (f"{time.strftime('%H:%M:%S')} sweep: {count['done']}/{len(rows)} done, {count['running']} running, "
                f"{count['queued']} queued, {count['failed']} failed")
        busy = [f"{r['run']} step {r['step'] or 0}/{r['steps'] or '?'} {r['metric']}".rstrip()
                for r in rows if r["state"] == "running"]
        return head + ("; running: " + "; ".join(busy) if busy else "")

    def table(self):
        from rich.table import Table

        tab = Table(title=f"tcmrl sweep ({len(self.ts)} trials)", expand=False)
        for col in ("trial", "state", "step", "last metric"):
            tab.add_column(col)
        colour = {"done": "green", "running": "cyan", "queued": "dim", "failed": "red"}
        for r in self.rows():
            step = f"{r['step'] or 0}/{r['steps'] or '?'}" if r["step"] is not None or r["state"] == "running" else ""
            tab.add_row(r["run"], f"[{colour[r['state']]}]{r['state']}[/]", step, r["error"] or r["metric"])
        return tab

    def __enter__(self) -> SweepMonitor:
        if self.every <= 0:
            return self
        if getattr(self.stream, "isatty", lambda: False)():
            from rich.live import Live

            self._live = Live(self.table(), refresh_per_second=1, transient=False)
            self._live.__enter__()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def _loop(self) -> None:
        wait = 2.0 if self._live else self.every
        while not self._stop.wait(wait):
            if self._live:
                self._live.update(self.table())
            else:
                print(self.line(), file=self.stream, flush=True)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join()
        if self._live:
            self._live.update(self.table())
            self._live.__exit__(*exc)
        elif self.every > 0:
            print(self.line(), file=self.stream, flush=True)


def _collect_first(grid: dict) -> None:
    """Datasets are made once, before the trials fan out (parallel trials must not race on them)."""
    from tcmrl.data import collect

    for fam in grid["families"]:
        if not grid["data"].get(fam):
            grid["data"][fam] = collect(fam, grid.get("collect_profile", "quick"),
                                        out_dir=os.path.join(grid["out"], "datasets"), progress=False)


def sweep(grid: dict, backend: str = "local", workers: int = 0, report_dir: str | None = None,
          say=None, status_every: float = 0.0) -> SweepResult:
    """Run every trial (``safe_trial``), say each as it ends, report the finished ones; ``status_every`` > 0:
    show every trial's state while it runs (``SweepMonitor``: a live table on a terminal, else a line per
    ``status_every`` seconds)."""
    _collect_first(grid)
    ts = trials(grid)
    results: list[dict] = []
    with SweepMonitor(ts, status_every) as monitor:
        _run_all(ts, backend, workers or grid.get("workers") or 0, results, monitor, say)
    order = {t["run"]: i for i, t in enumerate(ts)}
    results.sort(key=lambda r: order[r["run"]])
    out = SweepResult(r["run"] for r in results if r["ok"])
    out.failures = [r for r in results if not r["ok"]]
    if out:
        from tcmrl.analysis.report import report

        report(list(out), report_dir or os.path.join(grid["out"], "report"))
    return out


def _run_all(ts: list[dict], backend: str, workers: int, results: list, monitor: SweepMonitor, say) -> None:
    def done(r: dict) -> None:
        results.append(r)
        monitor.finished(r)
        if say:
            n_fail = sum(not x["ok"] for x in results)
            state = "done" if r["ok"] else f"FAILED ({r['error']})"
            say(f"[{len(results)}/{len(ts)} trials, {n_fail} failed] {r['run']}: {state}")

    if backend == "local":
        n = workers or os.cpu_count() or 1
        if n == 1:
            for t in ts:
                done(safe_trial(t))
        else:
            from concurrent.futures import as_completed

            with ProcessPoolExecutor(max_workers=n, initializer=die_with_parent) as ex:
                for f in as_completed([ex.submit(safe_trial, t) for t in ts]):
                    done(f.result())
    elif backend == "ray":
        from tcmrl.parallel import init_ray

        ray = init_ray(workers)
        remote = ray.remote(num_cpus=1)(safe_trial)
        pending = [remote.remote(t) for t in ts]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            done(ray.get(ready[0]))
    else:
        raise ConfigError(f"unknown backend '{backend}' (local | ray)")
