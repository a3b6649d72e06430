"""Where every evidence run of the queue stands, as one markdown table read from files (nothing is written).

The lanes' plan (grids/queue-next.txt: one line per job, ``cpu:KIND`` and ``data:FAMILY`` prefixes, then grid names;
its done section lists finished grids without prefixes) spans machines that come and go: a run lives in runs/ on the
machine that trains it, its checkpoint is committed under evidence/inflight/ (scripts/keep_inflight.sh) and its
result files under evidence/ when it is meta-tested (scripts/archive_runs.sh). For each trial of each grid named,
this script looks in all three, the way ``tcmrl sweep --plan`` looks at one (``tcmrl.sweep.trial_state``):

- ``done``: meta-tested at the grid's steps (here or archived); its OOD and ID returns (mean over evaluation seeds),
  the random policy's OOD return, its data's average (run.json), the share (OOD − random) / (data − random), and the
  paper's OOD cell (Table 2; Table 3 for TCMRL's ablations);
- ``partial N/M committed`` (evidence/inflight/ holds a checkpoint at least as new as this machine's) or ``N/M
  here`` (only this machine has that step; ``running`` if a lane holds it now: the step it has logged, and its last
  checkpoint where that is older), with the RL hours left as ``--plan`` estimates them, its last lane evaluation
  (``eval/return_ood`` of metrics.jsonl: test tasks, one evaluation seed, every ``eval_every`` steps) and the
  random policy's OOD return there (evaluation seed 0, as the final meta-test computes it), so that a run in
  training can be read against the floor it must clear;
- ``starts from N`` (a ``start_from`` trial whose source checkpoint exists), ``not started``, ``failed``,
  ``other data`` (as ``--plan`` says them).

    .venv/bin/python scripts/evidence_status.py  # the grids of grids/queue-next.txt
    .venv/bin/python scripts/evidence_status.py --queue logs/queue.txt
    .venv/bin/python scripts/evidence_status.py grids/humanoid-v2-s1-tcmrl.json ...  # these grids only (kind not known)

Exit status 2 with one line for a missing or unreadable queue or grid file.
"""
from __future__ import annotations

import argparse
import functools
import os
import sys

from tcmrl.errors import TcmrlError
from tcmrl.sweep import _checkpoint_summary, load_grid, trial_state, trials
from tcmrl.train import evaluated_at


def queue_grids(path: str) -> list[tuple[str, str]]:
    """(grid name, CPU kind or "") for every grid a queue file names, in its order, each once; ``data:`` jobs and
    comments are not grids."""
    try:
        with open(path) as fh:
            lines = fh.read().splitlines()
    except OSError as e:
        raise TcmrlError(f"{path}: cannot read the queue file ({e.strerror})") from None
    seen, out = set(), []
    for ln in lines:
        words = ln.split("#", 1)[0].split()
        kind = next((w.split(":", 1)[1] for w in words if w.startswith("cpu:")), "")
        for w in words:
            if ":" not in w and w not in seen:
                seen.add(w)
                out.append((w, kind))
    return out


def locations(run: str, evidence: str) -> tuple[str, str]:
    """The archived and the committed in-flight copy of ``run``, as scripts/archive_runs.sh and keep_inflight.sh
    name them: OUT/F/M/seedK -> EVIDENCE/basename(OUT)/F/M/seedK and EVIDENCE/inflight/basename(OUT)/F/M/seedK."""
    out = os.path.dirname(os.path.dirname(os.path.dirname(os.path.normpath(run))))
    rel = os.path.join(os.path.basename(out), os.path.relpath(run, out))
    return os.path.join(evidence, rel), os.path.join(evidence, "inflight", rel)


def trial_row(t: dict, kind: str, evidence: str) -> dict:
    """One trial's state and, if done, its numbers; the freshest of its three locations wins."""
    archived, inflight = locations(t["run"], evidence)
    here = trial_state(t)
    kind = data_kind([t["run"], archived, inflight]) or kind.replace("AVX512", "AVX-512")
    row = {"run": t["run"], "kind": kind, "family": t["family"], "method": t["method"], "variant": t["variant"],
           "seed": t["seed"],
           "steps": here["steps"], "state": here["state"], "step": here["step"], "where": "here", "result": None,
           "left": here["hours_left"], "checkpoint": None, "lane_eval": None}
    if here["state"] == "running":  # the step a lane has logged; what a restart resumes from is its checkpoint
        ck = _checkpoint_summary(t["run"])
        row["checkpoint"] = ck.get("step") if ck else None
    if here["state"] == "done":
        row["result"] = result(t["run"])
        return row
    row["lane_eval"] = last_lane_eval(t["run"])
    if evaluated_at(archived) >= here["steps"]:
        return {**row, "state": "done", "step": here["steps"], "where": "archived", "result": result(archived),
                "left": 0.0}
    kept = trial_state({**t, "run": inflight, "start_from": None})
    if kept["state"] != "not started" and (kept["step"] >= here["step"] and here["state"] != "running"
                                           or here["state"] == "not started"):  # safe in git at that step
        row.update(state=kept["state"], step=kept["step"], where="committed",
                   left=kept["hours_left"] if kept["hours_left"] is not None else here["hours_left"])
        kept_eval = last_lane_eval(inflight)
        if kept_eval and (not row["lane_eval"] or kept_eval[0] > row["lane_eval"][0]):
            row["lane_eval"] = kept_eval
    elif here["note"].startswith("starts from"):  # --plan shows it partial at its source's step
        row.update(state="starts from", where="here")
    elif here["state"] == "not started" and t.get("start_from"):
        src = trial_state({**t, "run": locations(t["start_from"], evidence)[1], "start_from": None})
        if src["step"]:
            row.update(state="starts from", step=src["step"], where="committed", left=src["hours_left"])
    return row


def last_lane_eval(run: str) -> tuple[int, float] | None:
    """(step, return) of the last ``eval/return_ood`` that training logged in ``run``'s metrics.jsonl, or None."""
    from tcmrl.analysis.curves import read_curve

    try:
        steps, values = read_curve(run, "eval/return_ood")
    except TcmrlError:
        return None
    return (int(steps[-1]), float(values[-1])) if len(steps) else None


@functools.cache
def random_ood(family: str) -> float:
    """The random policy's mean return on ``family``'s test tasks (its default tasks and split, as every queued
    grid uses) at evaluation seed 0 (what ``evaluate_run`` reports as ``random_policy_return``); simulated once
    per family (seconds)."""
    from tcmrl.envs import get_family
    from tcmrl.evaluation import random_policy_return

    fam = get_family(family)
    return float(random_policy_return(fam, fam.test_tasks, seed=0).mean())


def data_kind(dirs: list[str]) -> str:
    """The CPU kind the run's dataset was written on (run.json's data summary; docs/data.md: a file's bits depend
    on it), from the first of ``dirs`` that records it, else ""."""
    import json

    for d in dirs:
        try:
            with open(os.path.join(d, "run.json")) as fh:
                cpu = ((json.load(fh).get("data") or {}).get("summary") or {}).get("written_on") or {}
        except (OSError, ValueError, AttributeError):
            continue
        if cpu.get("capability"):
            return cpu["capability"].replace("AVX512", "AVX-512")
    return ""


def result(run: str) -> dict:
    """The meta-test of a done run: OOD / ID returns, random policy, data average and share of the way to it."""
    from tcmrl.analysis.report import _data_record, load_runs, share_of_data

    r = load_runs([run])[0]
    ood, rnd = r["res"]["ood"]["return"], r["res"]["ood"]["random_policy_return"]
    rec = _data_record(r)
    data = rec["avg"] if rec else None
    return {"ood": ood, "id": r["res"]["id"]["return"], "random": rnd, "data": data,
            "share": share_of_data(ood, rnd, data)}


@functools.cache
def _paper_tables() -> tuple[dict, dict]:
    """Table 2's OOD means by (family, method) and Table 3's by (family, variant), read once."""
    from tcmrl.paper import table2_returns, table3_ablations

    t2 = {(r["family"], r["method"]): r["mean"] for r in table2_returns() if r["split"] == "ood"}
    t3 = {(f, v): cell[0] for (f, split, v), cell in table3_ablations().items() if split == "ood"}
    return t2, t3


def paper_ood(family: str, method: str, variant: str) -> float | None:
    """The paper's OOD mean for the trial: Table 2 for a method's full form, Table 3 for TCMRL's ablations."""
    from tcmrl.analysis.report import paper_name
    from tcmrl.envs import paper_family

    t2, t3 = _paper_tables()
    if variant != "full":
        return t3.get((paper_family(family), variant)) if method == "tcmrl" else None
    return t2.get((paper_family(family), paper_name(method)))


def format_rows(rows: list[dict]) -> list[str]:
    f = lambda x: "" if x is None else f"{x:.2f}"  # noqa: E731
    out = ["| run | data kind | state | left (h, est.) | last lane eval (step) | OOD | ID | random | data avg | share "
           "| paper OOD |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["state"] == "done":
            state = f"done ({r['steps']})"
        elif r["state"] == "not started":
            state = "not started"
        elif r["state"] == "starts from":
            state = f"starts from {r['step']}/{r['steps']} {r['where']}"
        else:
            state = f"{r['state']} {r['step']}/{r['steps']} {r['where']}".rstrip()
            if r.get("checkpoint") is not None and r["checkpoint"] != r["step"]:
                state += f" (checkpoint {r['checkpoint']})"
        res = r["result"] or {}
        lane = ""
        if r["state"] != "done" and r.get("lane_eval"):
            lane = f"{r['lane_eval'][1]:.2f} ({r['lane_eval'][0]})"
            res = {"random": random_ood(r["family"])}
        left = "" if r["state"] == "done" or r["left"] is None else f"{r['left']:.1f}"
        out.append(f"| {r['run']} | {r['kind']} | {state} | {left} | {lane} | {f(res.get('ood'))} | "
                   f"{f(res.get('id'))} | {f(res.get('random'))} | {f(res.get('data'))} | {f(res.get('share'))} | "
                   f"{f(paper_ood(r['family'], r['method'], r['variant']))} |")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("grids", nargs="*", help="grid files (default: the grids the queue names)")
    ap.add_argument("--queue", default="grids/queue-next.txt", help="the lanes' queue file")
    ap.add_argument("--evidence", default="evidence", help="the committed evidence folder")
    args = ap.parse_args(argv)
    try:
        named = [(g, "") for g in args.grids] or [(os.path.join("grids", f"{n}.json"), k)
                                                 for n, k in queue_grids(args.queue)]
        rows, seen = [], set()
        for path, kind in named:
            try:
                grid = load_grid(path)
            except TcmrlError as e:  # a queue's line names the grid: say which queue, so its line can be mended
                raise TcmrlError(str(e) if args.grids else f"{args.queue} names {e}") from None
            for t in trials(grid):
                if t["run"] not in seen:
                    seen.add(t["run"])
                    rows.append(trial_row(t, kind, args.evidence))
    except TcmrlError as e:
        print(f"evidence_status: {e}", file=sys.stderr)
        return 2
    print("\n".join(format_rows(rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
