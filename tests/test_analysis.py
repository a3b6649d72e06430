"""Analysis: context metrics against a hand-computed example, t-SNE pictures, report, landscape, sweep."""

import json
import os
import shutil

import numpy as np
import pytest
import torch

from tcmrl.analysis.contexts import context_metrics, online_context_identification, plot_tsne
from tcmrl.analysis.report import mean_ci
from tcmrl.errors import ConfigError
from tcmrl.methods import get_method


def test_context_metrics_hand_computed():
    # Task 0: (1, 0) and (1, 1); task 1: (0, 2).
    c = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 2.0]])
    m = context_metrics(c, np.array([0, 0, 1]))
    # intra pair (0, 1): cos = 1/sqrt(2), euclid = 1, l1 = 1
    assert m["intra_cosine"] == pytest.approx(1 / np.sqrt(2))
    assert m["intra_euclidean"] == pytest.approx(1.0) and m["intra_l1"] == pytest.approx(1.0)
    # inter pairs (0, 2): cos 0, euclid sqrt(5), l1 3; (1, 2): cos 1/sqrt(2), euclid sqrt(2), l1 2
    assert m["inter_cosine"] == pytest.approx((0 + 1 / np.sqrt(2)) / 2)
    assert m["inter_euclidean"] == pytest.approx((np.sqrt(5) + np.sqrt(2)) / 2)
    assert m["inter_l1"] == pytest.approx(2.5)


def _geometry_by_loops(c, scal):
    """context_geometry written out: a loop over dimensions, tasks and contexts; PCA from the covariance matrix."""
    T, k, z = c.shape
    pts = [c[t, i] for t in range(T) for i in range(k)]
    mean = sum(pts) / len(pts)
    sd = [np.sqrt(sum((p[d] - mean[d]) ** 2 for p in pts) / len(pts)) for d in range(z)]
    total = sum(float((p - mean) @ (p - mean)) for p in pts)
    within = 0.0
    for t in range(T):
        mu_t = c[t].mean(0)
        within += sum(float((c[t, i] - mu_t) @ (c[t, i] - mu_t)) for i in range(k))
    cent = np.array([c[t].mean(0) - mean for t in range(T)])
    cov = sum(np.outer(x, x) for x in cent)
    w, v = np.linalg.eigh(cov)
    pc1 = [float(x @ v[:, -1]) for x in cent]
    rank = lambda a: np.argsort(np.argsort(a)).astype(float)  # noqa: E731 (no ties in random data)
    r1, r2 = rank(pc1), rank(scal)
    rho = float(np.corrcoef(r1, r2)[0, 1])
    return {"constant_dims": sum(s < 0.01 * max(sd) for s in sd),
            "offset_ratio": float(np.linalg.norm(mean) / np.sqrt(total / len(pts))),
            "between_task_share": 1 - within / total, "pc1_share": float(w[-1] / w.sum()),
            "pc1_task_rank_corr": abs(rho)}


def test_context_geometry_against_loops_and_by_hand():
    from tcmrl.analysis.contexts import context_geometry

    rng = np.random.default_rng(3)
    c = rng.normal(size=(7, 4, 5))
    c[..., 2] = 0.9995 + 1e-4 * rng.random((7, 4))  # a saturated unit: constant over every context
    scal = rng.random(7)
    got, want = context_geometry(c, scal), _geometry_by_loops(c, scal)
    assert got.keys() == want.keys() and got["constant_dims"] == want["constant_dims"] == 1
    for key in want:
        assert got[key] == pytest.approx(want[key], rel=1e-9, abs=1e-12), key
    # by hand: 3 tasks on a line x = v (one context each at the centroid, two others +-0.1 in y), offset (0, 0, 5)
    v = np.array([0.0, 1.0, 2.0])
    hand = np.array([[[x, 0, 5], [x, 0.1, 5], [x, -0.1, 5]] for x in v])
    g = context_geometry(hand, -v)
    assert g["constant_dims"] == 1 and g["pc1_share"] == pytest.approx(1.0) and g["pc1_task_rank_corr"] == 1.0
    # total variance per context: x 2/3, y 0.02/3; between tasks: 2/3
    assert g["between_task_share"] == pytest.approx((2 / 3) / (2 / 3 + 0.02 / 3))
    assert g["offset_ratio"] == pytest.approx(np.hypot(1, 5) / np.sqrt(2 / 3 + 0.02 / 3))
    assert "pc1_task_rank_corr" not in context_geometry(hand)


def test_online_context_identification_by_hand():
    # 3 tasks with offline centroids at 0, 10 and 20 on a line (two offline contexts each, ids unsorted input order)
    off = np.array([[[0.0], [0.0]], [[9.0], [11.0]], [[20.0], [20.0]]])
    off_ids = np.array([4, 7, 9])
    ep = np.array([[[1.0], [0.0]], [[16.0], [10.0]], [[20.0], [21.0]]])  # tasks 4, 7, 9; episode 0 and 1
    o = online_context_identification(ep, np.array([4, 7, 9]), off, off_ids)
    assert o["accuracy"] == pytest.approx([2 / 3, 1.0])  # task 7's first context (16) is nearer task 9's centroid
    between = (10 + 20 + 10) / 3  # mean distance between different centroids
    assert o["rel_distance"] == pytest.approx([(1 + 6 + 0) / 3 / between, (0 + 0 + 1) / 3 / between])


def test_tsne_png(tmp_path):
    rng = np.random.default_rng(0)
    ids = np.repeat(np.arange(6), 5)
    c = rng.normal(size=(30, 4)) + ids[:, None]
    for dim in (2, 3):
        p = plot_tsne(c, ids, ids >= 4, str(tmp_path / f"t{dim}.png"), dim=dim)
        assert open(p, "rb").read(8) == b"\x89PNG\r\n\x1a\n" and os.path.getsize(p) > 5000


def test_t_interval():
    from scipy.stats import t

    from tcmrl.analysis.report import fmt

    v = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    m, ci, n = mean_ci(v)
    assert m == 3.5 and n == 6 and ci == pytest.approx(t.ppf(0.975, 5) * np.std(v, ddof=1) / np.sqrt(6))
    assert mean_ci([2.0]) == (2.0, None, 1)
    assert mean_ci([2.0, 2.0]) == (2.0, 0.0, 2)
    assert fmt(*mean_ci([1.0, 3.0])).endswith("(2 seeds)") and fmt(*mean_ci([2.0])) == "2.00 (1 seed)"
    assert "seeds" not in fmt(*mean_ci([1.0, 2.0, 3.0]))


def test_variant_naming():
    """A saved config names its variant; a flat config of sessions 1-4 has it recovered from its switches."""
    from dataclasses import asdict

    from tcmrl.config import config_from_dict, make_train_config

    for v in ("full", "no-cm", "no-cycl", "only-inv"):
        d = asdict(make_train_config("point-robot", variant=v))
        assert config_from_dict(d, "c").variant == v
        flat = {**{k: x for k, x in d.items() if k not in ("variant", "method_config")}, **d["method_config"]}
        assert config_from_dict(flat, "c").variant == v


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    from tcmrl.sweep import load_grid, sweep

    out = tmp_path_factory.mktemp("sweep")
    grid_path = out / "grid.json"
    grid_path.write_text(json.dumps({"out": str(out / "runs"), "families": ["point-robot"],
                                     "methods": ["tcmrl", "focal"], "seeds": [0, 1], "steps": 6,
                                     "collect_profile": "quick", "overrides": {"meta_batch": 4, "rl_batch": 32,
                                     "hidden": 16, "n_hidden": 1, "latent": 4, "eval_every": 0}}))
    runs = sweep(load_grid(str(grid_path)), backend="local", workers=2)
    return out, runs


def test_context_diagnostic_scripts_read_a_checkpoint_as_evaluate_does(tiny_sweep):
    """scripts/diagnose_context_geometry.py computes the contexts ``tcmrl evaluate`` wrote (same checkpoint, same
    draws), and scripts/diagnose_context_terms.py splits the encoder's gradient by TCMRL's terms."""
    import subprocess
    import sys

    from tcmrl.analysis.contexts import context_geometry

    _, runs = tiny_sweep
    run = next(r for r in runs if "tcmrl" in r)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def script(name, *extra, rc=0):
        p = subprocess.run([sys.executable, os.path.join(root, "scripts", name), run, *extra], capture_output=True,
                           text=True)
        assert p.returncode == rc, p.stderr
        return p.stdout if rc == 0 else p.stderr

    z = np.load(os.path.join(run, "eval", "contexts.npz"))
    c = z["offline_contexts"]
    out = script("diagnose_context_geometry.py")
    for line, m in (("table 1", context_metrics(c.reshape(-1, c.shape[-1]), np.repeat(z["offline_task_ids"],
                                                                                        c.shape[1]))),
                    ("geometry", context_geometry(c, z["offline_task_scalar"]))):
        assert f"  {line}: " + ", ".join(f"{k} {v:.4g}" for k, v in m.items()) in out.splitlines()
    terms = script("diagnose_context_terms.py")
    assert "  sum    |g| / |g_sum| 1.000" in terms and "L_Cm pairs: same task d_Cm" in terms
    for t in ("L_r", "L_s", "L_Dm", "L_Cm", "L_For", "L_Back", "L_Inv"):
        assert f"  {t:6s} |g| / |g_sum| " in terms
    assert "  last hidden features: mean norm " in terms
    assert "  d_Cm's terms, same task / different tasks: reward |r̂_i - r̂_j| " in terms
    kept = os.path.join(os.path.dirname(run), "kept-copy.pt")  # a checkpoint outside the run (as checkpoints/)
    shutil.copy(os.path.join(run, "checkpoint.pt"), kept)
    assert script("diagnose_context_terms.py", "--checkpoint", kept) == terms  # the same state, the same read
    err = script("diagnose_context_terms.py", "--checkpoint", kept + ".missing", rc=2)
    assert err.count("\n") == 1 and "no such checkpoint" in err


def test_sweep_local_and_report(tiny_sweep):
    out, runs = tiny_sweep
    assert len(runs) == 4 and all(os.path.exists(os.path.join(r, "eval", "results.json")) for r in runs)
    text = open(out / "runs" / "report" / "report.md").read()
    assert "| point-robot | tcmrl | 2 |" in text and "| point-robot | focal | 2 |" in text
    assert "-4.73 ± 0.12" in text  # the paper's value stands beside ours
    # the paper's rows of methods not run: SimBelief (Table 6, online), marked as the paper's
    assert "| point-robot | SimBelief (paper-reported only: online meta-RL" in text and "-99.56 ± 5.55" in text
    rows = open(out / "runs" / "report" / "table2.csv").read().splitlines()
    assert rows[0].startswith("family,method,seeds") and len(rows) == 3
    assert "## Online contexts: task identification" in text
    assert "A run's return is the mean over 5 evaluation seed(s)" in text  # the default eval_seeds
    assert "RL backbone: brac_sac in every run." in text and text.count(", backbone brac_sac)") == 4
    from tcmrl.cli import main

    blocker = out / "a-file"
    blocker.write_text("keep")
    assert main(["report", runs[0], "--out", str(blocker)]) == 2  # --out is a file: one line, nothing overwritten
    assert blocker.read_text() == "keep"
    for f in ("adaptation-point-robot.png", "tsne-point-robot-tcmrl.png", "table1.csv", "context_geometry.csv",
              "online_contexts.csv"):
        assert os.path.exists(out / "runs" / "report" / f), f
    # a second sweep skips finished trials
    mtime = os.path.getmtime(os.path.join(runs[0], "eval", "results.json"))
    from tcmrl.sweep import run_trial, trials

    grid = json.loads((out / "grid.json").read_text())
    grid.setdefault("variants", ["full"])
    grid.setdefault("data", {})
    assert run_trial(trials(grid)[0]) == runs[0]
    assert os.path.getmtime(os.path.join(runs[0], "eval", "results.json")) == mtime


def test_sweep_axes_a_failing_trial_and_a_conflicting_directory(tiny_sweep, capsys):
    from tcmrl.cli import main

    out, runs = tiny_sweep
    data = json.load(open(os.path.join(runs[0], "config.json")))["data"]
    base = {"out": str(out / "runs-axes"), "families": ["point-robot"], "seeds": [0], "steps": 6,
            "data": {"point-robot": data}, "overrides": {"meta_batch": 4, "rl_batch": 32, "hidden": 16,
                                                          "n_hidden": 1, "latent": 4, "eval_every": 0}}
    # K is an axis of TCMRL only; K = 64 cannot fit one 20-step trajectory (ctx_concat = 1): that trial
    # fails with its error logged, FOCAL's trial (no K) runs, and the exit status says a trial failed
    grid = dict(base, methods=["tcmrl", "focal"], axes={"K": [8, 64]},
                overrides={**base["overrides"], "ctx_concat": 1})
    path = out / "axes.json"
    path.write_text(json.dumps(grid))
    assert main(["sweep", str(path), "--workers", "1", "--status-every", "0.5"]) == 1
    cap = capsys.readouterr()
    assert "sweep: 2/3 done, 0 running, 0 queued, 1 failed" in cap.out  # the monitor's last line
    trial = out / "runs-axes" / "point-robot"
    assert f"FAILED {trial / 'tcmrl-full-K64' / 'seed0'}" in cap.err and "exceeds" in cap.err
    assert (trial / "tcmrl-full-K64" / "seed0" / "error.log").exists()
    for ok in ("tcmrl-full-K8", "focal-full"):
        assert (trial / ok / "seed0" / "eval" / "results.json").exists()
    assert json.load(open(trial / "tcmrl-full-K8" / "seed0" / "config.json"))["method_config"]["K"] == 8
    assert "[3/3 trials, 1 failed]" in cap.out
    # a finished trial directory is not reused for a grid that sets one of its fields otherwise
    path.write_text(json.dumps(dict(base, out=str(out / "runs"), methods=["focal"],
                                    overrides={**base["overrides"], "lr": 1e-3})))
    assert main(["sweep", str(path), "--workers", "1"]) == 1
    assert "holds a run with lr=0.0003, the grid asks lr=0.001" in capsys.readouterr().err


def test_sweep_monitor_states_and_table(tmp_path):
    from rich.console import Console

    from tcmrl.sweep import SweepMonitor, trials

    grid = {"out": str(tmp_path), "families": ["point-robot"], "methods": ["focal"], "variants": ["full"],
            "seeds": [0, 1, 2, 3], "steps": 100, "data": {}, "overrides": {}}
    ts = trials(grid)
    os.makedirs(ts[3]["run"])  # an earlier sweep's trial, untouched since: queued, with its steps shown
    with open(os.path.join(ts[3]["run"], "metrics.jsonl"), "w") as fh:
        fh.write(json.dumps({"step": 40, "loss_q": 2.5}) + "\n")
    old = os.path.getmtime(os.path.join(ts[3]["run"], "metrics.jsonl")) - 100
    os.utime(os.path.join(ts[3]["run"], "metrics.jsonl"), (old, old))
    mon = SweepMonitor(ts, every=0)
    os.makedirs(ts[2]["run"])
    with open(os.path.join(ts[2]["run"], "metrics.jsonl"), "w") as fh:
        for step, extra in ((10, {}), (20, {"eval/return_ood": -7.5}), (30, {})):
            fh.write(json.dumps({"step": step, "loss_q": 1.0, **extra}) + "\n")
    mon.finished({"run": ts[0]["run"], "ok": True})
    mon.finished({"run": ts[1]["run"], "ok": False, "error": "ValueError: boom", "log": None})
    rows = mon.rows()
    assert [r["state"] for r in rows] == ["done", "failed", "running", "queued"]
    assert rows[2]["step"] == 30 and rows[2]["metric"] == "return_ood -7.50" and rows[3]["step"] == 40
    line = mon.line()
    assert "1/4 done, 1 running, 1 queued, 1 failed" in line and "step 30/100 return_ood -7.50" in line
    con = Console(record=True, width=200)
    con.print(mon.table())
    text = con.export_text()
    assert "ValueError: boom" in text and "30/100" in text and "queued" in text


def test_landscape(tiny_sweep):
    from tcmrl.analysis.landscape import landscape

    _, runs = tiny_sweep
    r = landscape(runs[0], grid=5, n_batches=1)
    assert r["loss_center"] > 0 and r["hessian_condition_number"] >= 1
    assert 0 < r["low_loss_area_fraction"] <= 1
    assert os.path.exists(os.path.join(runs[0], "landscape", "landscape.png"))
    # the report picks it up as Table 7, for the runs that have it
    from tcmrl.analysis.report import report

    out = os.path.join(os.path.dirname(runs[0]), "report-with-landscape")
    text = open(report(runs, out, tsne=False)).read()
    assert "## Table 7" in text and f"{r['sharpness']:.4f}" in text
    method = json.load(open(os.path.join(runs[0], "config.json")))["method"]
    assert os.path.exists(os.path.join(out, f"landscape-point-robot-{method}.png"))
    assert "| offline-context OOD / ID |" in text


def test_report_errors(tmp_path, capsys):
    from tcmrl.cli import main

    assert main(["report", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "not a run directory" in capsys.readouterr().err
    bad = tmp_path / "g.json"
    bad.write_text('{"out": "x", "families": ["point-robot"], "methods": ["tcmrl"], "seeds": [0], "colour": 1}')
    assert main(["sweep", str(bad)]) == 2
    assert "unknown grid field(s) ['colour']" in capsys.readouterr().err


def test_sweep_ray_backend(tmp_path):
    pytest.importorskip("ray")
    from tcmrl.sweep import sweep

    grid = {"out": str(tmp_path / "runs"), "families": ["point-robot"], "methods": ["focal"], "seeds": [0],
            "steps": 3, "collect_profile": "quick", "data": {}, "variants": ["full"],
            "overrides": {"meta_batch": 4, "rl_batch": 16, "hidden": 8, "n_hidden": 1, "latent": 3, "eval_every": 0}}
    runs = sweep(grid, backend="ray", workers=2)
    assert runs == [str(tmp_path / "runs" / "point-robot" / "focal-full" / "seed0")]
    assert os.path.exists(os.path.join(runs[0], "eval", "results.json"))


def test_sweep_resumes_an_interrupted_trial_with_its_saved_config(tiny_sweep, tmp_path):
    from tcmrl.config import make_train_config
    from tcmrl.sweep import run_trial
    from tcmrl.train import Trainer

    out, runs = tiny_sweep
    data = json.load(open(os.path.join(runs[0], "config.json")))["data"]
    run = str(tmp_path / "t")
    cfg = make_train_config("point-robot", "focal", preset="tiny", data=data, steps=8, lr=5e-4)
    Trainer(cfg, run).fit(stop_at=4, progress=False)  # interrupted at step 4, with a non-default lr
    t = {"family": "point-robot", "method": "focal", "variant": "full", "seed": 0, "run": run, "steps": 8,
         "data": data, "collect_profile": "quick", "overrides": {}, "data_dir": str(tmp_path)}
    from tcmrl.evaluation import evaluate_run

    evaluate_run(run, splits=("test",))  # a look at the step-4 checkpoint must not mark the trial finished
    assert run_trial(t) == run
    res = json.load(open(os.path.join(run, "eval", "results.json")))
    assert res["step"] == 8 and json.load(open(os.path.join(run, "config.json")))["lr"] == 5e-4


def test_start_from_trains_another_roots_runs_on_and_leaves_them_as_they_were(tiny_sweep, tmp_path):
    """Grid field ``start_from``: a trial with no checkpoint begins from the same trial's checkpoint under that
    root, so a finished 8-step run trained on to 16 under a new ``out`` ends bit for bit as one 16-step run, and
    the source (checkpoint, meta-test) is untouched; ``--plan`` counts from the source's step; a source without a
    checkpoint, or the grid's own out, is refused."""
    import hashlib

    from tcmrl.agent import read_checkpoint
    from tcmrl.sweep import load_grid, plan, run_trial, trials

    out, runs = tiny_sweep
    data = json.load(open(os.path.join(runs[0], "config.json")))["data"]
    over = {"meta_batch": 4, "rl_batch": 32, "hidden": 16, "n_hidden": 1, "latent": 4, "eval_every": 0}

    def grid(root, steps, **extra):
        path = tmp_path / f"{os.path.basename(root)}-{steps}.json"
        path.write_text(json.dumps({"out": str(tmp_path / root), "families": ["point-robot"], "methods": ["tcmrl"],
                                    "seeds": [0], "steps": steps, "data": {"point-robot": data},
                                    "overrides": over, **extra}))
        return load_grid(str(path))

    short = trials(grid("short", 8))[0]
    run_trial(short)
    src = short["run"]
    digest = lambda p: hashlib.sha256(open(p, "rb").read()).hexdigest()  # noqa: E731
    before = {n: digest(os.path.join(src, n)) for n in ("checkpoint.pt", "eval/results.json", "metrics.jsonl")}
    longer = grid("long", 16, start_from=str(tmp_path / "short"))
    (row,) = plan([longer])
    assert (row["state"], row["step"], row["note"]) == ("partial", 8, f"starts from {src}")
    (t,) = trials(longer)
    assert run_trial(t) == t["run"] and json.load(open(os.path.join(t["run"], "eval", "results.json")))["step"] == 16
    assert {n: digest(os.path.join(src, n)) for n in before} == before  # the 8-step run and its meta-test stay
    mine, theirs = (open(os.path.join(r, "metrics.jsonl")).readlines() for r in (t["run"], src))
    logged = [json.loads(line)["step"] for line in mine]
    assert mine[:len(theirs)] == theirs and logged == sorted(set(logged)) and logged[-1] == 16  # one log, continued
    assert len(json.load(open(os.path.join(t["run"], "run.json")))["starts"]) == 2  # the source's start, then ours
    (direct,) = trials(grid("direct", 16))
    run_trial(direct)
    a, b = read_checkpoint(t["run"]), read_checkpoint(direct["run"])
    assert a["step"] == b["step"] == 16
    for k, v in b["ac"].items():
        assert torch.equal(a["ac"][k], v), k
    assert run_trial(t) == t["run"]  # done: nothing copied over it again
    (lonely,) = trials(grid("lonely", 16, start_from=str(tmp_path / "nowhere")))  # a root that a queue fills later
    assert plan([grid("lonely", 16, start_from=str(tmp_path / "nowhere"))])[0]["note"].startswith(
        f"start_from: {lonely['start_from']} has no checkpoint; estimate timed on")
    with pytest.raises(ConfigError, match="no checkpoint.pt to start"):
        run_trial(lonely)
    assert not os.path.exists(lonely["run"])
    with pytest.raises(ConfigError, match="grid field 'start_from' must be a directory path"):
        grid("typo", 16, start_from=["short"])
    (tmp_path / "self").mkdir()
    with pytest.raises(ConfigError, match="grid field 'start_from' is the grid's own 'out'"):
        grid("self", 16, start_from=str(tmp_path / "self"))


def test_sweep_plan_lists_each_trial_state_without_writing(tiny_sweep, tmp_path, capsys):
    """``tcmrl sweep --plan``: done / partial at its checkpoint's step / running (lock held) / failed / not
    started, with the hours left at the run's own rate or its finished siblings' rate; nothing is written."""
    from tcmrl.cli import main
    from tcmrl.config import make_train_config
    from tcmrl.files import RunLock
    from tcmrl.sweep import load_grid, plan
    from tcmrl.train import Trainer

    out, runs = tiny_sweep
    data = json.load(open(os.path.join(runs[0], "config.json")))["data"]
    root = tmp_path / "runs"
    grid = {"out": str(root), "families": ["point-robot"], "methods": ["focal"], "seeds": [0, 1, 2, 3, 4],
            "steps": 8, "data": {"point-robot": data}, "overrides": {}}
    (tmp_path / "g.json").write_text(json.dumps(grid))
    seed = {k: str(root / "point-robot" / "focal-full" / f"seed{k}") for k in range(5)}
    cfg = make_train_config("point-robot", "focal", preset="tiny", data=data, steps=8, checkpoint_every=2,
                            log_every=1, eval_every=0)
    Trainer(cfg, seed[0]).fit(progress=False)  # trained to 8 but never meta-tested
    Trainer(cfg, seed[1]).fit(stop_at=4, progress=False)  # interrupted at its step-4 checkpoint
    Trainer(cfg, seed[2]).fit(stop_at=2, progress=False)
    os.makedirs(seed[3])
    with open(os.path.join(seed[3], "error.log"), "w") as fh:  # an earlier sweep's failure
        fh.write("Traceback: boom")
    before = {p: os.path.getmtime(p) for p in map(str, root.rglob("*"))}
    with RunLock(seed[2]):  # a live writer
        rows = {r["run"]: r for r in plan([load_grid(str(tmp_path / "g.json"))])}
        assert main(["sweep", "--plan", str(tmp_path / "g.json")]) == 0
    assert [rows[seed[k]]["state"] for k in range(5)] == ["to evaluate", "partial", "running", "failed",
                                                          "not started"]
    assert rows[seed[1]]["step"] == 4 and rows[seed[2]]["note"] == "last checkpoint at step 2"
    with RunLock(seed[0]):  # trained to its steps, its lock held: the sweep's final meta-test is running
        row = plan([load_grid(str(tmp_path / "g.json"))])[0]
    assert (row["state"], row["note"]) == ("running", "meta-testing (trained to step 8)")
    ck = torch.load(os.path.join(seed[1], "checkpoint.pt"), weights_only=True)
    assert rows[seed[1]]["hours_left"] == pytest.approx(4 * ck["train_time"] / 4 / 3600)
    sums = [json.load(open(p)) for p in sorted(root.rglob("train_summary.json"))]
    rate = np.mean([s["train_time_s"] / s["step"] for s in sums])  # the siblings' mean rate
    assert sums and rows[seed[4]]["hours_left"] == pytest.approx(8 * rate / 3600)
    assert rows[seed[3]]["note"] == f"Traceback: boom (see {seed[3]}/error.log)"  # the error's last line
    text = capsys.readouterr().out
    assert "0/5 done; 5 to run" in text and f"{seed[1]}  partial" in text
    assert {p: os.path.getmtime(p) for p in map(str, root.rglob("*"))} == before
    with open(os.path.join(seed[1], "error.log"), "w") as fh:  # a resume refused on a remade dataset
        fh.write("Traceback ...\ntcmrl.errors.ConfigError: d.h5: not the dataset run r started on (fingerprint ...)\n")
    row = next(r for r in plan([load_grid(str(tmp_path / "g.json"))]) if r["run"] == seed[1])
    assert (row["state"], row["step"]) == ("other data", 4) and "dataset differs" in row["note"]
    os.remove(os.path.join(seed[1], "error.log"))
    missing = dict(grid, data={"point-robot": str(tmp_path / "nowhere.h5")}, seeds=[4], variants=["full"])
    assert plan([missing])[0]["note"] == f"dataset {tmp_path / 'nowhere.h5'} not made yet"
    # the evaluated runs of the tiny sweep show as done; several grids may be listed together
    tiny = json.loads((out / "grid.json").read_text())
    assert all(r["state"] == "done" for r in plan([load_grid(str(out / "grid.json"))]))
    assert main(["sweep", str(out / "grid.json"), str(tmp_path / "g.json")]) == 2  # several grids: --plan only
    assert "one grid at a time" in capsys.readouterr().err and tiny["steps"] == 6


def test_sweep_plan_times_an_untimed_trial_on_the_nearest_runs(tiny_sweep, tmp_path):
    """A trial without a checkpoint or timed sibling seeds is estimated at the rate of the same family/method under
    another root (a 40k grid beside the 10k one), else of the family's other methods, and the note names them;
    a running sibling's checkpoint counts as timed; a family with no timed run anywhere has no estimate."""
    import shutil

    from tcmrl.sweep import plan

    out, runs = tiny_sweep
    data = json.load(open(os.path.join(runs[0], "config.json")))["data"]
    roots = tmp_path / "runs"

    def summary(run, seconds, step):
        os.makedirs(run, exist_ok=True)
        (run / "train_summary.json").write_text(json.dumps({"train_time_s": seconds, "step": step}))

    summary(roots / "v2" / "point-robot" / "focal-full" / "seed0", 30.0, 10)  # 3 s a step
    summary(roots / "v2" / "point-robot" / "focal-full" / "seed1", 50.0, 10)  # 5 s a step
    tc = roots / "v2" / "point-robot" / "tcmrl-full" / "seed3"
    os.makedirs(tc)  # a run in training: its checkpoint's time is its rate
    shutil.copy(os.path.join(next(r for r in runs if "tcmrl" in r), "checkpoint.pt"), tc / "checkpoint.pt")
    ck = torch.load(tc / "checkpoint.pt", weights_only=True)
    ck_rate = ck["train_time"] / ck["step"]

    def grid(root, methods, families=("point-robot",), seeds=(1,)):
        return {"out": str(root), "families": list(families), "methods": methods, "seeds": list(seeds),
                "steps": 100, "data": {f: data for f in families}, "overrides": {}, "variants": ["full"]}

    rows = {r["run"]: r for r in plan([_grid(grid(roots / "v2-40k", ["focal", "tcmrl"]), tmp_path)])}
    focal = str(roots / "v2-40k" / "point-robot" / "focal-full" / "seed1")
    tcmrl = str(roots / "v2-40k" / "point-robot" / "tcmrl-full" / "seed1")
    assert rows[focal]["hours_left"] == pytest.approx(100 * 4.0 / 3600)  # the mean of the other root's two seeds
    assert f"estimate timed on {roots / 'v2' / 'point-robot' / 'focal-full' / 'seed0'}" in rows[focal]["note"]
    assert rows[tcmrl]["hours_left"] == pytest.approx(100 * ck_rate / 3600)  # same trial, other root, in training
    assert str(tc) in rows[tcmrl]["note"]
    shutil.rmtree(tc)  # now the family's TCMRL is untimed: the other method's rate stands in, named
    row = next(r for r in plan([_grid(grid(roots / "v2-40k", ["tcmrl"]), tmp_path)]) if r["run"] == tcmrl)
    assert row["hours_left"] == pytest.approx(100 * 4.0 / 3600) and "focal-full" in row["note"]
    sib = next(r for r in plan([_grid(grid(roots / "v2", ["focal"], seeds=(2,)), tmp_path)]))
    assert sib["hours_left"] == pytest.approx(100 * 4.0 / 3600) and "estimate timed" not in sib["note"]
    far_grid = _grid(grid(roots / "v3", ["focal"], families=("sparse-point-robot",)), tmp_path)
    far = next(r for r in plan([far_grid]))
    assert far["hours_left"] is None  # no timed run of the family anywhere, and no other family's has a config

    # Then another family's run of the method, scaled by the FLOPs of the two steps: of the family nearest in
    # observation + action size (Point-Robot's 2 + 2 before Half-Cheetah's 20 + 6, which is also timed here).
    from tcmrl.bench import step_flops
    from tcmrl.config import config_from_dict, load_config, make_train_config
    from tcmrl.sweep import trials

    tiny_focal = next(r for r in runs if "focal" in r)
    point = roots / "v2" / "point-robot" / "focal-full" / "seed0"
    shutil.copy(os.path.join(tiny_focal, "config.json"), point / "config.json")
    cheetah = roots / "v2" / "cheetah-vel" / "focal-full" / "seed0"
    summary(cheetah, 1.0, 10)
    (cheetah / "config.json").write_text(make_train_config("cheetah-vel", "focal").to_json())
    far = next(r for r in plan([far_grid]))
    t = trials(far_grid)[0]
    ratio = step_flops(make_train_config(t["family"], "focal", seed=1)) / step_flops(load_config(str(point /
                                                                                                   "config.json")))
    assert ratio > 10  # a full-size Sparse-Point-Robot step against the tiny nets of the sweep above
    assert far["hours_left"] == pytest.approx(100 * 3.0 * ratio / 3600)
    assert f"estimate timed on {point} x {ratio:.2f} (FLOPs per step)" in far["note"]
    assert config_from_dict(json.load(open(cheetah / "config.json")), "c").family == "cheetah-vel"
    bad = _grid({**grid(roots / "v4", ["focal"], families=("sparse-point-robot",)), "overrides": {"w_cm": 0.5}},
                tmp_path)  # a field FOCAL does not have: listed, not estimated (running it reports the error)
    assert [r["hours_left"] for r in plan([bad])] == [None]


def test_step_flops_counts_on_random_data_what_a_step_on_the_real_dataset_costs(tiny_sweep, tmp_path):
    """``bench.step_flops`` (which times a family with no data yet) builds its trainer on random data of the
    family's shapes; the FLOPs of a step there equal those of a step on the run's real dataset."""
    from torch.utils.flop_counter import FlopCounterMode

    from tcmrl.bench import shape_dataset, step_flops
    from tcmrl.config import load_config
    from tcmrl.data import load
    from tcmrl.train import Trainer

    _, runs = tiny_sweep
    for method in ("tcmrl", "focal"):
        cfg = load_config(os.path.join(next(r for r in runs if f"{method}-full" in r), "config.json"))
        tr = Trainer(cfg, str(tmp_path / method))
        with FlopCounterMode(display=False) as fc:
            tr.train_step()
        assert step_flops(cfg) == fc.get_total_flops() > 0
    real, shapes = load(cfg.data), shape_dataset(cfg.family)
    assert (shapes.obs_dim, shapes.act_dim, shapes.horizon, shapes.split) == \
        (real.obs_dim, real.act_dim, real.horizon, real.split)


def _grid(spec: dict, tmp_path) -> dict:
    """A grid as ``load_grid`` reads it from a file."""
    from tcmrl.sweep import load_grid

    path = tmp_path / f"grid-{abs(hash(json.dumps(spec, sort_keys=True)))}.json"
    path.write_text(json.dumps(spec))
    return load_grid(str(path))


def test_report_names_config_differences_within_a_cell():
    from tcmrl.analysis.report import config_differences

    runs = [{"cfg": {"seed": 0, "lr": 3e-4}}, {"cfg": {"seed": 1, "lr": 1e-3, "K": 16}}]
    assert config_differences(runs) == ["lr"]  # K = 16 is the default, the missing field counts as it
    # a run saved before enc_out existed was trained with the linear encoder (config.LEGACY_VALUES)
    assert config_differences([{"cfg": {}}, {"cfg": {"enc_out": "tanh"}}]) == ["enc_out"]
    assert config_differences([{"cfg": {}}, {"cfg": {"enc_out": "linear"}}]) == []
    assert config_differences(runs[:1]) == []
    # how a run was saved and evaluated is not what it computed (the eval seeds used are in results.json)
    assert config_differences([{"cfg": {"eval_seeds": 1, "checkpoint_every": 500}}, {"cfg": {}}]) == []


def test_paper_table3_full_column_is_table2_tcmrl():
    from tcmrl.paper import table2_returns, table3_ablations

    VARIANTS = get_method("tcmrl").variants

    t3 = table3_ablations()
    assert len(t3) == 8 * 2 * 9 and {v for _, _, v in t3} == set(VARIANTS)
    t2 = {(r["family"], r["split"]): (r["mean"], r["ci95"]) for r in table2_returns() if r["method"] == "TCMRL"}
    mismatched = {k: (t3[(*k, "full")], v) for k, v in t2.items() if t3[(*k, "full")] != v}
    assert len(t2) == 16 and not mismatched, mismatched


def test_report_table3_beside_the_paper(tiny_sweep, tmp_path):
    import shutil

    from tcmrl.analysis.report import report

    _, runs = tiny_sweep
    tcmrl_runs = [r for r in runs if "/tcmrl-" in r]
    ablated = str(tmp_path / "no-cm")
    shutil.copytree(tcmrl_runs[0], ablated)
    cfg_path = os.path.join(ablated, "config.json")
    cfg = json.load(open(cfg_path))
    cfg["method_config"]["w_cm"] = 0.0
    cfg["variant"] = "no-cm"
    json.dump(cfg, open(cfg_path, "w"))
    text = open(report([*tcmrl_runs, ablated], str(tmp_path / "rep"), tsne=False)).read()
    assert "## Ablations of TCMRL (Table 3)" in text and "| OOD (paper) |" in text
    assert "| point-robot | no-cm | 1 |" in text and "-4.85 ± 0.12" in text  # the paper's w/o L_Cm cell


def test_report_says_why_a_method_has_no_number_in_a_family(tmp_path):
    from tcmrl.analysis.report import ReportContext, table2_returns_section
    from tcmrl.config import make_train_config

    run = {"res": {}, "config": make_train_config("point-robot-wind", "anole")}
    md = "\n".join(table2_returns_section(ReportContext([], {("point-robot-wind", "anole"): [run]}, str(tmp_path))))
    assert "| point-robot-wind | anole | 1 | | n/a: tasks share one reward function" in md
    assert "| ANOLE" not in md  # ANOLE is registered: no paper-only row for it


def test_report_says_which_backbone_each_run_used(tmp_path):
    from tcmrl.analysis.report import _backbone_note
    from tcmrl.config import make_train_config

    run = lambda m, v="full": {"config": make_train_config("point-robot", m, variant=v)}  # noqa: E731
    assert _backbone_note({("point-robot", "focal"): [run("focal")], ("point-robot", "gentle"): [run("gentle")]}) \
        == "RL backbone: brac_sac in every run."
    mixed = {("point-robot", "focal"): [run("focal")], ("point-robot", "gentle"): [run("gentle", "faithful")]}
    assert _backbone_note(mixed) == "RL backbone: brac_sac for focal; td3bc for gentle."


def test_report_says_which_precision_each_run_really_ran_at():
    """A bf16 config on a CPU without bf16 units trains in float32 (run.json's starts, read by ``load_runs``, say
    so): the report must not call it a bf16 run."""
    from tcmrl.analysis.report import _precision_note

    def run(cfg_prec, *ran):
        return {"cfg": {"matmul_precision": cfg_prec}, "info": {"starts": [{"matmul_precision": p} for p in ran]}}

    assert _precision_note(run("ieee", "ieee")) == ""
    assert _precision_note(run("bf16", "bf16")) == ", bf16 matmuls"
    assert _precision_note(run("bf16", "ieee", "ieee")) == ", bf16 configured, ran exact float32 (no bf16 units)"
    assert _precision_note(run("bf16", "bf16", "ieee")) == ", bf16 matmuls (some starts float32)"
    assert _precision_note(run("bf16")) == ", bf16 matmuls"  # no record of the starts: the config's word


def test_paper_table4_default_k_column_is_table2_tcmrl_where_spec_agrees():
    from tcmrl.paper import table2_returns, table4_subtrajectory_length

    tcmrl_k = get_method("tcmrl").family_defaults

    t4 = table4_subtrajectory_length()
    assert len(t4) == 8 * 2 * 7
    t2 = {(r["family"], r["split"]): (r["mean"], r["ci95"]) for r in table2_returns() if r["method"] == "TCMRL"}
    # Table 2 is TCMRL at each family's own K; ant-goal's Table 2 value is Table 4's K = 16 column,
    # while SPEC sets K = 32 there (docs/methods.md)
    for (family, split), v in t2.items():
        k = 16 if family == "ant-goal" else tcmrl_k[family]["K"]
        assert t4[(family, split, k)] == v, (family, split)


def test_plot_training_curves(tiny_sweep, tmp_path, capsys):
    from tcmrl.cli import main
    from tcmrl.config import make_train_config
    from tcmrl.train import Trainer

    _, runs = tiny_sweep
    data = json.load(open(os.path.join(runs[0], "config.json")))["data"]
    for seed in (0, 1):
        cfg = make_train_config("point-robot", "focal", preset="tiny", data=data, steps=4, eval_every=2, seed=seed)
        Trainer(cfg, str(tmp_path / f"s{seed}")).fit(progress=False)
    out = tmp_path / "curves.png"
    assert main(["plot", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(out)]) == 0
    assert out.stat().st_size > 1000 and "FOCAL" not in capsys.readouterr().err
    from tcmrl.analysis.curves import plot_curves

    (steps, mean, half, n), = plot_curves([str(tmp_path / "s0"), str(tmp_path / "s1")], str(out)).values()
    r0 = [json.loads(x) for x in open(tmp_path / "s0" / "metrics.jsonl") if "eval/return_ood" in x]
    r1 = [json.loads(x) for x in open(tmp_path / "s1" / "metrics.jsonl") if "eval/return_ood" in x]
    assert steps == [2, 4] and n == 2
    assert mean[0] == pytest.approx((r0[0]["eval/return_ood"] + r1[0]["eval/return_ood"]) / 2)
    assert main(["plot", runs[0], "--out", str(out)]) == 2  # eval_every = 0: nothing to plot, one line
    from tcmrl.analysis.curves import read_curve

    log = tmp_path / "s0" / "metrics.jsonl"
    with open(log, "a") as fh:  # a line a running (or killed) trainer has not finished writing: skipped
        fh.write('{"step": 6, "eval/return_ood": -1')
    assert read_curve(str(tmp_path / "s0"), "eval/return_ood")[0].tolist() == [2, 4]
    with open(log, "a") as fh:  # the same line inside the file: an error naming the file and its line
        fh.write("\n" + json.dumps({"step": 8}) + "\n")
    with pytest.raises(ConfigError, match=f"{log}: line {len(open(log).readlines()) - 1} is not JSON"):
        read_curve(str(tmp_path / "s0"), "eval/return_ood")


def test_iqm_and_probability_of_improvement_against_loops():
    from tcmrl.analysis.report import iqm, probability_of_improvement

    rng = np.random.default_rng(0)
    for n in (4, 8, 12):
        x = rng.normal(size=n)
        s = np.sort(x)
        k = n // 4
        assert iqm(x) == pytest.approx(s[k:n - k].mean())  # the middle 50% (n divisible by 4)
    x, y = rng.integers(0, 3, 7), rng.integers(0, 3, 5)
    loop = sum((a > b) + 0.5 * (a == b) for a in x for b in y) / (len(x) * len(y))
    assert probability_of_improvement(x, y) == pytest.approx(loop)
    assert probability_of_improvement([1.0], [0.0]) == 1.0 and probability_of_improvement([1.0], [1.0]) == 0.5


def test_table8_shows_pretraining_apart_from_rl(tmp_path):
    from tcmrl.analysis.report import ReportContext, table8_cost_section

    res = {"ood": {"test_time_s": 1.5}, "torch_threads": 1}
    old = {"ood": {"test_time_s": 0.5}}  # a results.json from before the thread count was recorded
    main = {("point-robot", "corro"): [{"summary": {"steps_per_s": 3.0, "train_time_s": 100.0, "pretrain_steps": 400,
                                                    "pretrain_time_s": 12.0}, "res": res}],
            ("point-robot", "focal"): [{"summary": {"steps_per_s": 4.0, "train_time_s": 80.0}, "res": r}
                                       for r in (res, {**res, "torch_threads": 2}, old)]}
    md = "\n".join(table8_cost_section(ReportContext([], main, str(tmp_path))))
    assert "| point-robot | corro | 1 | 3.00 | 100 | 400, 12 | 1.50 (1) |" in md
    assert "| point-robot | focal | 3 | 4.00 | 80 | none | 1.17 (1-2, ?) |" in md


def test_report_adds_the_best_of_corros_negative_generators(tmp_path):
    from dataclasses import asdict

    from tcmrl.analysis.report import _method_tables
    from tcmrl.config import make_train_config

    runs = []
    for variant, ood in (("full", [-6.0, -6.5]), ("rr", [-5.0, -5.5])):
        cfg = make_train_config("point-robot", "corro", variant=variant)
        for x in ood:
            runs.append({"cfg": asdict(cfg), "config": cfg, "variant": variant, "default_swept": True, "swept": {},
                         "res": {"ood": {"return": x}, "id": {"return": x + 1}}})
    md = "\n".join(_method_tables(runs, str(tmp_path)))
    assert "## Ablations of CORRO" in md and "| point-robot | rr | 2 |" in md
    assert "| point-robot | best of full, rr: rr | 2 | -5.25" in md
    # Table 2 has the `full` row and, beside the paper's CORRO cell, the better variant's row
    from tcmrl.analysis.report import ReportContext, table2_returns_section
    from tcmrl.config import make_train_config

    for r in runs:
        r["res"]["step"] = 10
        r["res"]["ood"]["random_policy_return"] = -20.0
    main = {("point-robot", "corro"): [r for r in runs if r["variant"] == "full"]}
    md = "\n".join(table2_returns_section(ReportContext(runs, main, str(tmp_path))))
    assert "| point-robot | corro | 2 | 10 | -6.25" in md
    assert "| point-robot | corro (best of full, rr: rr) | 2 | 10 | -5.25" in md and md.count("-5.82 ± 0.50") == 2


def test_archived_runs_report_without_checkpoints_or_dataset(tiny_sweep, tmp_path):
    """scripts/archive_runs.sh keeps what the report reads (no checkpoint, no TensorBoard files): a report
    of the archived copies, on a machine without the dataset, has the same returns and Table 9 from run.json."""
    import subprocess

    from tcmrl.analysis.report import report

    out, runs = tiny_sweep
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    subprocess.run(["bash", os.path.join(root, "scripts", "archive_runs.sh"), str(out / "runs"), str(tmp_path)],
                   check=True, capture_output=True)
    archived = [str(tmp_path / "runs" / os.path.relpath(r, out / "runs")) for r in runs]
    for a in archived:
        assert os.path.exists(os.path.join(a, "eval", "results.json"))
        assert not os.path.exists(os.path.join(a, "checkpoint.pt")) and not os.path.exists(os.path.join(a, "tb"))
        cfg = json.load(open(os.path.join(a, "config.json")))
        json.dump(dict(cfg, data=str(tmp_path / "elsewhere" / os.path.basename(cfg["data"]))),
                  open(os.path.join(a, "config.json"), "w"))
    text = open(report(archived, str(tmp_path / "rep"), tsne=False)).read()
    original = open(out / "runs" / "report" / "report.md").read()
    table2 = [ln for ln in original.splitlines() if ln.startswith("| point-robot | tcmrl | 2 |")]
    assert table2 and table2[0] in text
    t9 = [ln for ln in original.splitlines() if ln.startswith("| point-robot | ") and "(quick)" in ln]
    assert t9 and t9[0] in text


def test_table9_has_a_row_per_dataset_content_and_says_when_one_name_has_two():
    """Runs whose dataset file has one name but two contents (a collection remade on another kind of CPU) get a
    row each, named by content and CPU, and a note; runs on one content share a row and are counted."""
    from tcmrl.analysis.report import ReportContext, table9_datasets_section

    def run(fp, avg, cpu=None):
        summ = {"family": "cheetah-vel", "profile": "fast", "avg_return": avg,
                **({"written_on": {"model": "m", "capability": cpu}} if cpu else {})}
        data = {"fingerprint": fp, "summary": summ}
        return {"cfg": {"data": "datasets/cheetah-vel-fast.h5"}, "info": {"data": data}}

    one = table9_datasets_section(ReportContext(runs=[run("aa" * 32, -151.69), run("aa" * 32, -151.69)], main={},
                                                out_dir=""))
    assert "| cheetah-vel | cheetah-vel-fast.h5 (fast) | -151.69 | -138.29 | 2 |" in one
    assert not any("two contents" in ln for ln in one)
    two = table9_datasets_section(ReportContext(runs=[run("aa" * 32, -151.69), run("bb" * 32, -149.02, "AVX2")],
                                                main={}, out_dir=""))
    assert "| cheetah-vel | cheetah-vel-fast.h5 (fast, content aaaaaaaa) | -151.69 | -138.29 | 1 |" in two
    assert ("| cheetah-vel | cheetah-vel-fast.h5 (fast, content bbbbbbbb written on AVX2) | -149.02 | -138.29 | 1 |"
            in two)
    assert any("two contents" in ln for ln in two)
    part = run("aa" * 32, -80.5)  # the same content, trained on a checkpoint range of it: a row of its own
    part["cfg"]["data_first_checkpoint"] = 12000
    ranged = table9_datasets_section(ReportContext(runs=[run("aa" * 32, -151.69), part], main={}, out_dir=""))
    assert "| cheetah-vel | cheetah-vel-fast.h5 (fast, checkpoints 12000..last) | -80.50 | -138.29 | 1 |" in ranged
    assert "| cheetah-vel | cheetah-vel-fast.h5 (fast) | -151.69 | -138.29 | 1 |" in ranged
    assert not any("two contents" in ln for ln in ranged)
    fewer = run("aa" * 32, -140.0)  # the same content, 10 trajectories per checkpoint and task: another row
    fewer["cfg"]["data_traj_per_checkpoint"] = 10
    rows = table9_datasets_section(ReportContext(runs=[run("aa" * 32, -151.69), fewer], main={}, out_dir=""))
    assert ("| cheetah-vel | cheetah-vel-fast.h5 (fast, 10 trajectories per checkpoint and task) | -140.00 | -138.29 "
            "| 1 |") in rows


def test_returns_relative_to_the_data_each_side_learnt_from(tmp_path):
    """(return − random) / (data − random) per run, ours on each run's own dataset average (run.json), the paper's on
    its Tables 2 and 9 with our random policy; a run whose data is no better than random has no share."""
    import csv

    from tcmrl.analysis.report import ReportContext, data_relative_section
    from tcmrl.paper import table2_returns, table9_dataset_returns

    def run(ret, rnd, avg):
        summ = {"family": "hopper-rand-params", "profile": "fast", "avg_return": avg}
        return {"cfg": {"data": "datasets/hopper-rand-params-fast.h5"}, "info": {"data": {"summary": summ}},
                "res": {"ood": {"return": ret, "random_policy_return": rnd}}}

    tc = [run(141.0, 16.0, 171.0), run(120.0, 18.0, 160.0)]  # two seeds on two contents: each on its own data
    fo = [run(100.0, 16.0, 171.0), run(90.0, 20.0, 15.0)]  # the second's data is below its random policy
    main = {("hopper-rand-params", "tcmrl"): tc, ("hopper-rand-params", "focal"): fo}
    md = "\n".join(data_relative_section(ReportContext([], main, str(tmp_path))))
    p2 = {(r["split"], r["method"]): r["mean"] for r in table2_returns() if r["family"] == "hopper-rand-params"}
    p9 = table9_dataset_returns()["hopper-rand-params"]
    share = [(141.0 - 16.0) / (171.0 - 16.0), (120.0 - 18.0) / (160.0 - 18.0)]
    paper_tc = (p2[("ood", "TCMRL")] - 17.0) / (p9 - 17.0)  # the cell's mean random policy stands in for the paper's
    with open(tmp_path / "data_relative.csv") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert abs(float(rows["tcmrl"]["share_of_data"]) - np.mean(share)) < 1e-9
    assert abs(float(rows["tcmrl"]["paper_share_of_data"]) - paper_tc) < 1e-9
    assert abs(float(rows["tcmrl"]["data_avg"]) - 165.5) < 1e-9
    assert abs(float(rows["focal"]["share_of_data"]) - (100.0 - 16.0) / (171.0 - 16.0)) < 1e-9
    assert "| hopper-rand-params | tcmrl | 2 | 165.50 | 130.50 " in md and f"| {paper_tc:.2f} |" in md
    assert "| tcmrl | 1 | 2 |" in md and "| focal | 1 | 1 |" in md  # the IQM rows count the runs with a share
    alone = {("hopper-rand-params", "focal"): [fo[1]]}
    assert "n/a (data not above random)" in "\n".join(data_relative_section(ReportContext([], alone, str(tmp_path))))
    from tcmrl.config import make_train_config

    no_number = dict(run(-8.0, -20.0, -10.0), config=make_train_config("point-robot-wind", "anole"))  # a share if asked
    assert data_relative_section(ReportContext([], {("point-robot-wind", "anole"): [no_number]}, str(tmp_path))) == []
    assert data_relative_section(ReportContext([], {("hopper-rand-params", "tcmrl"): [{
        "cfg": {"data": str(tmp_path / "missing.h5")}, "info": {}, "res": tc[0]["res"]}]}, str(tmp_path))) == []


def test_table2_gives_runs_on_other_data_a_row_each(tmp_path):
    """Runs of one method on another dataset content, another part of one file or after another number of steps
    are other experiments: Table 2 shows each with its own mean (not pooled as seeds), and one content with several
    seeds stays one row."""
    from tcmrl.analysis.report import ReportContext, table2_returns_section
    from tcmrl.config import make_train_config

    def run(seed, ret, fp, **part):
        cfg = make_train_config("cheetah-vel", "tcmrl", data="datasets/cheetah-vel-fast.h5", seed=seed, **part)
        res = {"step": 10000, "ood": {"return": ret, "random_policy_return": -349.0},
               "id": {"return": ret + 1, "random_policy_return": -349.0}}
        return {"cfg": json.loads(cfg.to_json()), "config": cfg, "res": res, "info": {"data": {"fingerprint": fp}},
                "variant": "full", "default_swept": True}

    same = [run(0, -150.0, "aa" * 32), run(1, -170.0, "aa" * 32)]
    md = table2_returns_section(ReportContext(runs=same, main={("cheetah-vel", "tcmrl"): same}, out_dir=str(tmp_path)))
    assert sum(ln.startswith("| cheetah-vel | tcmrl | 2 | 10000 | -160.00") for ln in md) == 1
    assert not any("a row each here" in ln for ln in md)
    rs = [*same, run(1, -100.0, "aa" * 32, data_first_checkpoint=12000), run(1, -120.0, "bb" * 32),
          run(2, -200.0, "aa" * 32, data_traj_per_checkpoint=10)]
    md = table2_returns_section(ReportContext(runs=rs, main={("cheetah-vel", "tcmrl"): rs}, out_dir=str(tmp_path)))
    rows = {ln.split(" | ")[1]: ln.split(" | ")[2:5] for ln in md if ln.startswith("| cheetah-vel | tcmrl")}
    assert rows == {"tcmrl [cheetah-vel-fast.h5, content aaaaaaaa]": ["2", "10000", "-160.00 ± 127.06 (2 seeds)"],
                    "tcmrl [cheetah-vel-fast.h5, checkpoints 12000..last]": ["1", "10000", "-100.00 (1 seed)"],
                    "tcmrl [cheetah-vel-fast.h5, content bbbbbbbb]": ["1", "10000", "-120.00 (1 seed)"],
                    "tcmrl [cheetah-vel-fast.h5, 10 trajectories per checkpoint and task]":
                        ["1", "10000", "-200.00 (1 seed)"]}
    assert any("a row each here" in ln for ln in md)
    other = run(1, -130.0, "cc" * 32)  # one file name in another folder: the folder names it
    other["cfg"]["data"] = "datasets/n50/cheetah-vel-fast.h5"
    md = table2_returns_section(ReportContext(runs=[same[0], other], main={("cheetah-vel", "tcmrl"): [same[0], other]},
                                              out_dir=str(tmp_path)))
    assert {ln.split(" | ")[1] for ln in md if ln.startswith("| cheetah-vel | tcmrl")} == {
        "tcmrl [datasets/cheetah-vel-fast.h5]", "tcmrl [n50/cheetah-vel-fast.h5]"}
    longer = run(2, -110.0, "aa" * 32)  # the paper's budget beside 10k runs: another experiment, not a seed
    longer["res"]["step"] = 40000
    md = table2_returns_section(ReportContext(runs=[*same, longer], main={("cheetah-vel", "tcmrl"): [*same, longer]},
                                              out_dir=str(tmp_path)))
    rows = {ln.split(" | ")[1]: ln.split(" | ")[2:5] for ln in md if ln.startswith("| cheetah-vel | tcmrl")}
    assert rows == {"tcmrl [10000 steps]": ["2", "10000", "-160.00 ± 127.06 (2 seeds)"],
                    "tcmrl [40000 steps]": ["1", "40000", "-110.00 (1 seed)"]}
    md = table2_returns_section(ReportContext(runs=[same[0], other, longer], out_dir=str(tmp_path),
                                              main={("cheetah-vel", "tcmrl"): [same[0], other, longer]}))
    assert {ln.split(" | ")[1] for ln in md if ln.startswith("| cheetah-vel | tcmrl")} == {
        "tcmrl [datasets/cheetah-vel-fast.h5, 10000 steps]", "tcmrl [datasets/cheetah-vel-fast.h5, 40000 steps]",
        "tcmrl [n50/cheetah-vel-fast.h5, 10000 steps]"}


def test_table1_beside_the_paper_orders_every_measured_method():
    from tcmrl.analysis.report import table1_against_paper
    from tcmrl.paper import TABLE1_HIGHER_BETTER, TABLE1_KEYS, table1_context_metrics

    paper = {r["method"]: r for r in table1_context_metrics()}
    assert list(paper) == ["TCMRL", "ER-TRL", "UNICORN", "GENTLE"] and paper["TCMRL"]["inter_cosine"] == 0.1323
    for k in TABLE1_KEYS:  # the paper ranks TCMRL first on every metric (the arrows of its table)
        best = (max if TABLE1_HIGHER_BETTER[k] else min)(paper, key=lambda m: paper[m][k])
        assert best == "TCMRL", k

    def m(*v):
        return dict(zip(TABLE1_KEYS, v))

    assert table1_against_paper({}) == []
    one = "\n".join(table1_against_paper({"TCMRL": m(0.98, 0.5, 1.1, 0.9, 1.4, 3.6)}))
    assert "| TCMRL (paper) | 0.9971 | 0.2592 |" in one and "here only TCMRL" in one and "order here" not in one
    # TCMRL better than GENTLE on intra_euclidean and inter_l1 only; FOCAL (not in the paper) worst on intra_cosine
    ours = {"TCMRL": m(0.98, 0.5, 1.1, 0.9, 1.4, 3.6), "GENTLE": m(0.99, 0.6, 1.0, 0.5, 2.0, 3.0),
            "FOCAL": m(0.90, 0.7, 2.0, 0.95, 1.0, 1.0)}
    rows = {line.split(" | ")[0].lstrip("| "): line.strip("| ").split(" | ")[1:]
            for line in table1_against_paper(ours) if line.startswith("| intra_") or line.startswith("| inter_")}
    assert rows["intra_cosine"] == ["GENTLE > TCMRL > FOCAL", "TCMRL > GENTLE", "no"]
    assert rows["intra_euclidean"] == ["TCMRL > GENTLE > FOCAL", "TCMRL > GENTLE", "yes"]
    assert rows["inter_cosine"] == ["GENTLE > TCMRL > FOCAL", "TCMRL > GENTLE", "no"]
    assert rows["inter_l1"] == ["TCMRL > GENTLE > FOCAL", "TCMRL > GENTLE", "yes"]
    only_focal = "\n".join(table1_against_paper({"TCMRL": ours["TCMRL"], "FOCAL": ours["FOCAL"]}))
    assert "| inter_euclidean | TCMRL > FOCAL | (not in the paper) | yes |" in only_focal


def test_cheetah_modes_diagnostic_counts_flips_and_stalls_as_a_loop_does(tmp_path):
    """scripts/diagnose_cheetah_modes.py: its per-trajectory modes equal a per-step loop on random observations,
    its data table counts them per behaviour checkpoint, it prints one row per test task by goal velocity, and
    a run of another family is one line, status 2."""
    import subprocess
    import sys

    from tcmrl.config import make_train_config
    from tcmrl.data import collect
    from tcmrl.evaluation import evaluate_run
    from tcmrl.train import Trainer

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sys.path.insert(0, os.path.join(root, "scripts"))
    try:
        from diagnose_cheetah_modes import SETTLE, trajectory_modes
    finally:
        sys.path.pop(0)
    g = np.random.default_rng(0)
    obs = g.normal(0, 1.2, (30, 80, 20))
    obs[:, :, 1] = g.normal(0, 0.5, (30, 80))  # the pitch passes pi/2 in some trajectories only
    obs[:10, :, 8] = g.normal(0, 0.02, (10, 80))  # some stand still
    lengths, goal = g.integers(1, 81, 30), g.uniform(0, 3, 30)
    modes = trajectory_modes(obs, lengths, goal)
    for n in range(30):  # the obvious loop
        flip = any(abs(obs[n, t, 1]) > np.pi / 2 for t in range(lengths[n]))
        late = [obs[n, t, 8] for t in range(SETTLE, lengths[n])]
        v = sum(late) / len(late) if late else 0.0
        assert modes["flipped"][n] == flip and modes["stalled"][n] == (abs(v) < 0.1)
        assert modes["on_target"][n] == (abs(v - goal[n]) < 0.3)
    assert modes["stalled"][:10].sum() >= 5 and modes["flipped"].any() and not modes["flipped"].all()

    data = collect("cheetah-vel", "quick", out_dir=str(tmp_path / "d"), progress=False, total_steps=60,
                   random_steps=60, update_after=60, checkpoint_every=60, keep_from=60, keep_to=60, n_traj=2)
    Trainer(make_train_config("cheetah-vel", "tcmrl", preset="tiny", data=data, steps=2), str(tmp_path / "r")).fit(
        progress=False)
    script = os.path.join(root, "scripts", "diagnose_cheetah_modes.py")
    p = subprocess.run([sys.executable, script, str(tmp_path / "r"), "--offline", "1", "--resets", "1"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    from tcmrl.data import load

    ds = load(data)
    tr = ds.trajectories
    m = trajectory_modes(tr["observations"], tr["lengths"], ds.task_params["velocity"][tr["task_id"], 0])
    row = (f"{60:>20d} | {ds.n_trajectories:>12d} | {ds.returns().mean():6.1f} | "
           + " | ".join(f"{m[k].mean():7.2f}" for k in ("flipped", "stalled", "on_target")))
    assert "  " + row in p.stdout.splitlines()
    goals = [float(ln.split("v*=")[1].split()[0]) for ln in p.stdout.splitlines() if "v*=" in ln]
    assert len(goals) == 20 and goals == sorted(goals)
    # --stochastic: the offline-context episodes sample their actions, seeded (two runs print the same rows),
    # and differ from the deterministic ones; the online column stays deterministic
    sampled = [subprocess.run([sys.executable, script, str(tmp_path / "r"), "--offline", "1", "--resets", "1",
                               "--stochastic"], capture_output=True, text=True) for _ in range(2)]
    assert sampled[0].returncode == 0, sampled[0].stderr
    assert sampled[0].stdout == sampled[1].stdout and "(sampled)" in sampled[0].stdout
    rows = {ln.split("|")[0]: ln.split("|") for ln in p.stdout.splitlines() if "v*=" in ln}
    # the two "all tasks" lines sum the per-task counts (1 episode per task here) of their velocity groups
    agg = {ln.split("|")[0].split("tasks")[1].strip(): ln.split("|") for ln in p.stdout.splitlines()
           if ln.startswith("  all ")}
    assert set(agg) <= {"v* < 2", "v* >= 2"} and agg
    for name, cells in agg.items():
        mine = [r for k, r in rows.items() if (float(k.split("v*=")[1]) < 2) == (name == "v* < 2")]
        for col in (1, 2):
            counts = np.array([[int(x) for x in r[col].split()[1:4]] for r in mine]).sum(0)
            assert [int(x) for x in cells[col].split()[1:4]] == counts.tolist()
            assert cells[col].split()[5] == str(len(mine))
            assert abs(float(cells[col].split()[0]) - np.mean([float(r[col].split()[0]) for r in mine])) < 0.06
    rows_s = {ln.split("|")[0]: ln.split("|") for ln in sampled[0].stdout.splitlines() if "v*=" in ln}
    assert all(len(r) == 3 for r in (*rows.values(), *rows_s.values()))
    assert rows.keys() == rows_s.keys() and all(rows[k][2] == rows_s[k][2] for k in rows)
    assert any(rows[k][1] != rows_s[k][1] for k in rows)
    # --critic's table: its masked means over (trajectory, step) equal a loop over single states
    from diagnose_cheetah_modes import critic_table

    from tcmrl.agent import Agent

    agent = Agent.load(str(tmp_path / "r"))
    g = torch.Generator().manual_seed(0)
    w = {"obs": torch.randn(2, 2, 5, 20, generator=g), "act": torch.rand(2, 2, 5, 6, generator=g) * 2 - 1}
    mask = torch.rand(2, 2, 5, generator=g) > 0.3
    mask[:, :, 0] = True
    ctx = torch.rand(2, 2, agent.latent, generator=g) * 2 - 1
    lines = critic_table(agent, agent.cfg, [7, 8], [0.5, 2.5], w, mask, ctx)
    ac, alpha = agent.ac, float(agent.ac.alpha_used(agent.cfg).detach())
    for k in range(2):
        qd, qa, divs, dists, gq, gd, cs = [], [], [], [], [], [], []
        for j in range(2):
            for t in range(5):
                if not mask[k, j, t]:
                    continue
                sc = torch.cat([w["obs"][k, j, t], ctx[k, j]])[None]
                a_det = torch.tanh(ac.pi_dist(sc)[0]).detach()
                with torch.no_grad():
                    qd.append(float(ac.q(sc, w["act"][k, j, t][None]).min(0).values))
                    qa.append(float(ac.q(sc, a_det).min(0).values))
                    d_b = ac.dual(torch.cat([sc, w["act"][k, j, t][None]], -1))
                    d_p = ac.dual(torch.cat([sc, a_det], -1))
                    divs.append(float(-torch.nn.functional.softplus(d_b)
                                      + torch.log(torch.nn.functional.softplus(d_p) + 1e-8) + 1))
                dists.append(float((a_det[0] - w["act"][k, j, t]).norm()))
                a = a_det.detach().requires_grad_(True)
                g1 = torch.autograd.grad(ac.q(sc, a).min(0).values.sum(), a)[0][0]
                g2 = torch.autograd.grad(torch.log(torch.nn.functional.softplus(ac.dual(torch.cat([sc, a], -1)))
                                                   + 1e-8).sum(), a)[0][0]
                gq.append(float(g1.norm()))
                gd.append(alpha * float(g2.norm()))
                cs.append(float(g1 @ -g2 / (g1.norm() * g2.norm())))
        cells = lines[1 + k].split("|")
        q_data, q_det = (float(x) for x in cells[1].split()[:2])
        assert abs(q_data - np.mean(qd)) < 0.051 and abs(q_det - np.mean(qa)) < 0.051
        assert abs(float(cells[3]) - alpha * np.mean(divs)) < 0.051 and abs(float(cells[4]) - np.mean(dists)) < 0.006
        g_q, g_d, cos = (float(x) for x in cells[5].split())
        assert abs(g_q - np.mean(gq)) < 0.006 and abs(g_d - np.mean(gd)) < 0.006 and abs(cos - np.mean(cs)) < 0.006
    res = str(tmp_path / "r" / "eval" / "results.json")  # --results: the OOD return split by goal velocity
    evaluate_run(str(tmp_path / "r"), splits=("test",), eval_seeds=1)
    r = json.load(open(res))["ood"]
    x, v = np.array(r["per_task_return"]), np.array([ds.task_params["velocity"][k, 0] for k in r["task_ids"]])
    split = subprocess.run([sys.executable, script, str(tmp_path / "r"), "--results", res], capture_output=True,
                           text=True)
    assert split.returncode == 0, split.stderr
    assert f"OOD {x.mean():7.1f}; v* < 2: {x[v < 2].mean():7.1f}" in split.stdout
    assert f"v* >= 2: {x[v >= 2].mean():7.1f}" in split.stdout
    bad = subprocess.run([sys.executable, script, str(tmp_path / "nope")], capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def test_save_figure_replaces_a_figure_whole_or_not_at_all(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tcmrl.files import save_figure

    out = tmp_path / "fig.png"
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    assert save_figure(fig, str(out)) == str(out)
    old = out.read_bytes()
    assert old[:8] == b"\x89PNG\r\n\x1a\n" and not plt.get_fignums()

    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])

    def half_then_fail(fh, **kw):  # a writer that dies after part of the file, as a full disk would
        fh.write(b"\x89PNG half")
        raise OSError("no space left on device")

    fig.savefig = half_then_fail
    with pytest.raises(OSError):
        save_figure(fig, str(out))
    assert out.read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.png"]
    plt.close("all")

    fig, _ = plt.subplots()
    save_figure(fig, str(tmp_path / "fig.pdf"))
    assert (tmp_path / "fig.pdf").read_bytes()[:5] == b"%PDF-"


def test_metric_blocks_script_averages_each_block_as_a_loop_does(tmp_path, monkeypatch):
    """scripts/metric_blocks.py: per block of --every steps, the mean of each key over the training rows logged in
    it (evaluation rows and missing or non-finite values left out), against a loop over the rows."""
    import importlib.util
    import subprocess
    import sys

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts", "metric_blocks.py")
    monkeypatch.syspath_prepend(os.path.dirname(path))  # as when the script runs: it imports same_contexts
    spec = importlib.util.spec_from_file_location("metric_blocks", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rng = np.random.default_rng(0)
    rows = [{"step": s, "loss_context": 1.0, "alpha": float(rng.normal()),
             **({"d": float(rng.normal())} if s % 3 else {})} for s in range(100, 1001, 100)]
    rows.insert(5, {"step": 500, "eval/return_ood": 7.0, "alpha": 99.0})  # an evaluation row: not averaged
    rows[7]["d"] = float("nan")
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    got = mod.blocks(str(tmp_path), ["alpha", "d"], every=300)
    want = {}
    for end in (300, 600, 900, 1200):
        for k in ("alpha", "d"):
            vals = [r[k] for r in rows if "loss_context" in r and end - 300 < r["step"] <= end and k in r
                    and np.isfinite(r[k])]
            if vals:
                want.setdefault(end, {})[k] = sum(vals) / len(vals)
    assert got.keys() == want.keys() and all(got[e] == pytest.approx(want[e]) for e in want)
    out = subprocess.run([sys.executable, path, str(tmp_path), "--keys", "alpha", "--every", "300"],
                         capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.count("\n") == 6 and "| 901-1,200 |" in out.stdout, out.stdout
    bad = subprocess.run([sys.executable, path, str(tmp_path / "none"), "--keys", "alpha"], capture_output=True,
                         text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "metrics.jsonl" in bad.stderr


def test_dual_heldout_script_reads_the_estimator_on_both_splits(tiny_sweep, monkeypatch):
    """scripts/dual_heldout.py: D̂ on the training tasks and on the test tasks; with the dual critic's output held
    at a constant t, both read the "kl" form's closed value -softplus(t) + log softplus(t) + 1 exactly, the same
    draws give the same reading, and a run that trains no dual critic is refused in one line."""
    import importlib.util
    import subprocess
    import sys

    from tcmrl.config import load_config
    from tcmrl.train import Trainer

    _, runs = tiny_sweep
    run = next(r for r in runs if "tcmrl" in r)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.path.join(root, "scripts", "dual_heldout.py")
    monkeypatch.syspath_prepend(os.path.join(root, "scripts"))
    spec = importlib.util.spec_from_file_location("dual_heldout", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    tr = Trainer(load_config(f"{run}/config.json"), run, resume=True, read_only=True)
    first = mod.split_estimates(tr, 3, seed=1)
    assert first == mod.split_estimates(tr, 3, seed=1) and first != mod.split_estimates(tr, 3, seed=2)
    assert len(first["train"]) == len(first["test"]) == 3
    last = [m for m in tr.ac.dual.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(0.3)
    t = torch.tensor(0.3)
    closed = float(-torch.nn.functional.softplus(t) + torch.log(torch.nn.functional.softplus(t) + 1e-8) + 1)
    for split, est in mod.split_estimates(tr, 2).items():
        assert est == pytest.approx([closed] * 2, abs=1e-6), split

    p = subprocess.run([sys.executable, path, run], capture_output=True, text=True)  # point-robot: no BRAC
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "trains no dual critic" in p.stderr, p.stderr
    with_dual = os.path.join(os.path.dirname(run), "with-dual")
    shutil.copytree(run, with_dual)
    d = json.load(open(os.path.join(with_dual, "config.json")))
    d["brac"] = True  # (its dual critic is in the checkpoint either way)
    json.dump(d, open(os.path.join(with_dual, "config.json"), "w"))
    p = subprocess.run([sys.executable, path, with_dual, "--batches", "2"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[0].startswith(f"{with_dual}: step 6, alpha ") and lines[1].startswith("  train: D̂ ")
    assert lines[2].startswith("  test: D̂ ") and lines[3].startswith("  train - test: ")


def test_dual_heldout_refit_trains_a_fresh_critic_and_leaves_the_run_as_it_is(tiny_sweep, monkeypatch):
    """scripts/dual_heldout.py --refit: a fresh dual critic trained on the kept side of dual_holdout's split
    (TaskData.split_trajectories, tested in test_backbone.py), read on both sides; the same draws give the same
    readings, the critic moves, and the run's own critic is left as it is."""
    import importlib.util

    from tcmrl.config import load_config
    from tcmrl.train import Trainer

    _, runs = tiny_sweep
    run = next(r for r in runs if "focal" in r)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    monkeypatch.syspath_prepend(os.path.join(root, "scripts"))
    spec = importlib.util.spec_from_file_location("dual_heldout", os.path.join(root, "scripts", "dual_heldout.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    tr = Trainer(load_config(f"{run}/config.json"), run, resume=True, read_only=True)
    before = {k: v.clone() for k, v in tr.ac.dual.state_dict().items()}
    out = list(mod.refit(tr, 4, 0.25, 2, seed=0, batches=2))
    assert [s for s, _, _ in out] == [0, 2, 4] and all(np.isfinite([a for _, a, b in out] + [b for *_, b in out]))
    assert out == list(mod.refit(tr, 4, 0.25, 2, seed=0, batches=2))  # the same draws, the same readings
    assert out[0][1:] != out[-1][1:]  # the fresh critic trained
    assert all(torch.equal(before[k], v) for k, v in tr.ac.dual.state_dict().items())


def test_window_table_summarises_each_window_of_a_runs_metrics(tmp_path):
    """scripts/window_table.py: per window of steps the largest Eq. 9 L_Cm (``L_Cm_eq9`` where logged), the rows
    above the burst level, saturated units (largest, last), the last inter-task distance and the gradient norm;
    a directory without metrics is one line, exit 2."""
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    rows = [dict(step=100 * k, L_Cm=0.1 * k, L_Cm_eq9=float(k), ctx_saturated_dims=float(k % 3),
                 ctx_dist_inter=1.0 + k, enc_grad_norm=2.0 * k) for k in range(1, 21)]
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "metrics.jsonl").write_text("\n".join(map(json.dumps, rows)) + "\n")
    p = subprocess.run([sys.executable, os.path.join(root, "scripts", "window_table.py"), str(tmp_path / "run"),
                        "--every", "1000", "--burst", "7.5"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    table = [ln for ln in p.stdout.splitlines() if ln.startswith("| 1")]
    # steps 100..1000: eq9 1..10 (8, 9, 10 above 7.5), saturated k % 3 (max 2, last 10 % 3 = 1), inter 11, grad 2k
    assert table == ["| 1-1,000 | 10.00 | 3 | 2.00 / 1.00 | 11.000 | 11.0 / 20.0 |",
                     "| 1,001-2,000 | 20.00 | 10 | 2.00 / 2.00 | 21.000 | 31.0 / 40.0 |"]
    assert "(L_Cm_eq9)" in p.stdout
    bad = subprocess.run([sys.executable, os.path.join(root, "scripts", "window_table.py"), str(tmp_path)],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "metrics.jsonl" in bad.stderr


def test_evidence_status_finds_each_run_here_archived_or_committed(tiny_sweep, tmp_path):
    """scripts/evidence_status.py: a trial is done where it was meta-tested at its steps, here or archived
    (scripts/archive_runs.sh), with the numbers of its results.json and run.json; a longer grid over the same runs
    finds them partial, here or committed (scripts/keep_inflight.sh); a start_from trial starts from its source's
    step; the queue's cpu: tags and data: jobs are read as the lanes read them; a bad queue is one line, exit 2."""
    import importlib.util
    import shutil
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.path.join(root, "scripts", "evidence_status.py")
    spec = importlib.util.spec_from_file_location("evidence_status", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out, runs = tiny_sweep
    # a copy of the tiny runs as they were trained (other tests of this module leave refusals in their error.log)
    machine = tmp_path / "machine" / "runs"
    shutil.copytree(out / "runs", machine, ignore=shutil.ignore_patterns("error.log", ".lock", "report"))
    runs = [str(machine / os.path.relpath(r, out / "runs")) for r in runs]
    grid = dict(json.loads((out / "grid.json").read_text()), out=str(machine))

    def status(name, evidence, **changes):
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps({**grid, **changes}))
        return {os.path.relpath(r["run"], changes.get("out", grid["out"])): r
                for r in (mod.trial_row(t, "AVX2", str(evidence)) for t in mod.trials(mod.load_grid(str(p))))}

    evidence = tmp_path / "evidence"
    here = status("same", evidence)
    assert len(here) == 4 and all(r["state"] == "done" and r["where"] == "here" for r in here.values())
    for r in runs:
        res = json.load(open(os.path.join(r, "eval", "results.json")))
        avg = json.load(open(os.path.join(r, "run.json")))["data"]["summary"]["avg_return"]
        got = here[os.path.relpath(r, grid["out"])]["result"]
        rnd = res["ood"]["random_policy_return"]
        assert got["ood"] == res["ood"]["return"] and got["id"] == res["id"]["return"] and got["random"] == rnd
        assert got["data"] == pytest.approx(avg)
        assert got["share"] == (pytest.approx((res["ood"]["return"] - rnd) / (avg - rnd)) if avg > rnd else None)
    subprocess.run(["bash", os.path.join(root, "scripts", "archive_runs.sh"), grid["out"], str(evidence)],
                   check=True, capture_output=True)
    gone = str(tmp_path / "elsewhere" / "runs")  # another machine: nothing here, the archive has it
    away = status("away", evidence, out=gone)
    assert all(r["state"] == "done" and r["where"] == "archived" for r in away.values())
    assert [r["result"] for r in away.values()] == [r["result"] for r in here.values()]
    longer = status("longer", evidence, steps=12)
    assert all((r["state"], r["step"], r["where"]) == ("partial", 6, "here") for r in longer.values())
    subprocess.run(["bash", os.path.join(root, "scripts", "keep_inflight.sh"), grid["out"], str(evidence)],
                   check=True, capture_output=True, env={**os.environ, "KEEP_FINISHED": "1"})
    assert all(r["where"] == "committed" for r in status("kept", evidence, steps=12).values())
    assert all((r["state"], r["step"]) == ("partial", 6) for r in status("kept", evidence, steps=12, out=gone).values())
    started = status("from", evidence, steps=12, out=str(tmp_path / "v2x"), start_from=grid["out"])
    assert all((r["state"], r["step"]) == ("starts from", 6) for r in started.values())
    assert all(r["state"] == "not started" for r in status("new", evidence, steps=12, seeds=[5]).values())
    lines = mod.format_rows(list(longer.values()))
    kind = torch.backends.cpu.get_cpu_capability().replace("AVX512", "AVX-512")  # the kind that wrote the tiny file
    assert len(lines) == 6 and f"| {kind} | partial 6/12 here |" in lines[2]
    assert all(r["left"] and r["left"] > 0 for r in longer.values()) and all(r["left"] == 0 for r in here.values())
    from tcmrl.files import RunLock

    with open(os.path.join(runs[0], "metrics.jsonl"), "a") as fh:  # a lane logged step 9 past its step-6 checkpoint
        fh.write(json.dumps({"step": 6, "eval/return_ood": -12.5}) + "\n")
        fh.write(json.dumps({"step": 9, "loss_q": 1.0}) + "\n" + '{"step": 10, "eval/return_ood": -3')  # mid-write
    with RunLock(runs[0]):
        held = status("held", evidence, steps=12)[os.path.relpath(runs[0], grid["out"])]
    assert (held["state"], held["step"], held["checkpoint"]) == ("running", 9, 6)
    assert "| running 9/12 here (checkpoint 6) |" in mod.format_rows([held])[2]
    # its last lane evaluation (the line being written skipped) beside the random policy as the meta-test computes it
    rnd = json.load(open(os.path.join(runs[0], "eval", "results.json")))["ood"]["random_policy_return"]
    assert held["lane_eval"] == (6, -12.5) and mod.random_ood("point-robot") == pytest.approx(rnd, abs=1e-5)
    assert f"| -12.50 (6) |  |  | {rnd:.2f} |" in mod.format_rows([held])[2]
    assert all(r["lane_eval"] is None for r in here.values())
    from tcmrl.paper import table2_returns, table3_ablations

    t2 = {(r["family"], r["split"], r["method"]): r["mean"] for r in table2_returns()}
    assert mod.paper_ood("point-robot", "focal", "full") == t2[("point-robot", "ood", "FOCAL")]
    assert mod.paper_ood("point-robot", "tcmrl", "no-cycl") == table3_ablations()[("point-robot", "ood", "no-cycl")][0]
    assert mod.paper_ood("point-robot", "focal", "no-cycl") is None
    queue = tmp_path / "queue.txt"
    queue.write_text("# plan\ncpu:AVX512 data:cheetah-vel g1 g2\ncpu:AVX2 data:ant-goal g3  # note\ng1\ng4\n")
    assert mod.queue_grids(str(queue)) == [("g1", "AVX512"), ("g2", "AVX512"), ("g3", "AVX2"), ("g4", "")]
    bad = subprocess.run([sys.executable, path, "--queue", str(tmp_path / "none.txt")], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "none.txt" in bad.stderr
    stray = subprocess.run([sys.executable, path, "--queue", str(queue)], capture_output=True, text=True, cwd=tmp_path)
    assert stray.returncode == 2 and stray.stderr.count("\n") == 1
    assert f"{queue} names grids/g1.json: cannot read the grid file" in stray.stderr


def test_quickstart_runs_its_four_stages_end_to_end(tmp_path):
    """README command 1's function, whole, at a few steps: collection, both methods trained side by side in two
    processes, meta-tested, and a report that lists both; the printed step count is the one trained."""
    from tcmrl.quickstart import quickstart

    said = []
    out = tmp_path / "qs"
    path = quickstart(str(out), say=said.append, train_overrides=dict(steps=20, log_every=10, checkpoint_every=10,
                                                                      eval_seeds=1),
                      collect_overrides=dict(total_steps=600, keep_from=300, keep_to=600, n_traj=2))
    text = "\n".join(said)
    assert "(20 gradient steps each" in text
    for m in ("tcmrl", "focal"):
        res = json.load(open(out / "runs" / m / "eval" / "results.json"))
        assert res["step"] == 20 and res["eval_seeds"] == [0]
        assert f"  {m:6s} test tasks: return {res['ood']['return']:7.2f}" in text
        assert np.isfinite(res["id"]["return"])
    assert path == str(out / "report" / "report.md")
    md = open(path).read()
    assert "(tcmrl, full, K=16, seed 0, step 20," in md and "(focal, full, seed 0, step 20," in md
    for f in ("table2.csv", "tsne-point-robot-tcmrl.png", "tsne-point-robot-focal.png", "adaptation-point-robot.png"):
        assert os.path.getsize(out / "report" / f) > 0, f


@pytest.mark.parametrize("family,weight", [("humanoid-dir", 0.25), ("humanoid-dir-pearl", 1.25)])
def test_humanoid_data_diagnostic_splits_the_reward_as_the_env_does(tmp_path, family, weight):
    """scripts/diagnose_humanoid_data.py: on an episode of the real env, its progress term (the reward less the
    alive bonus, the scaled control cost and the next observation's impact) equals the env's own
    ``info["progress"]``, and its torso-velocity progress along each task's direction equals a per-step loop over
    the simulator's qvel; on a collected file it prints a row per behaviour checkpoint; bad input, status 2."""
    import subprocess
    import sys
    from types import SimpleNamespace

    from tcmrl.data import collect
    from tcmrl.envs import get_family

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sys.path.insert(0, os.path.join(root, "scripts"))
    try:
        from diagnose_humanoid_data import _Data, decompose, direction_errors
    finally:
        sys.path.pop(0)
    fam = get_family(family)
    dirs = np.array([fam.task_params(i)["direction"][0] for i in range(fam.n_tasks)])
    env, g = fam.make_env(3), np.random.default_rng(0)
    o, _ = env.reset(seed=0)
    obs, nxt, act, rew, prog, vel = [], [], [], [], [], []
    for _ in range(40):
        a = g.uniform(-1, 1, 17).astype(np.float32)
        vel.append(env.unwrapped.data.qvel[:2].copy())
        o2, r, term, trunc, info = env.step(a)
        obs.append(o), nxt.append(o2), act.append(a), rew.append(r), prog.append(info["progress"])
        o = o2
        if term or trunc:
            break
    env.close()
    n, pad = len(rew), 45

    def z(x):  # one trajectory padded past its length, as the file stores it
        x = np.asarray(x, np.float32)
        return np.concatenate([x, np.full((pad - n, *x.shape[1:]), 7.0, np.float32)])[None]

    model = env.unwrapped.model
    ds = SimpleNamespace(rewards=z(rew), actions=z(act), lengths=np.array([n]), task_id=np.array([3]),
                         progress_weight=weight,
                         checkpoint_id=np.array([0]), directions=dirs, ctrl_range=model.actuator_ctrlrange.T.copy(),
                         velocity=z(obs)[..., model.nq - 2:model.nq], cfrc_next=z(nxt)[..., -6 * (model.nbody - 1):])
    parts = decompose(ds)  # the padding (7.0) past the episode's length must not count
    assert parts["progress"][0] == pytest.approx(sum(prog), abs=1e-3) and parts["alive"][0] == 5.0 * n
    assert parts["return"][0] == pytest.approx(sum(rew), rel=1e-5)
    per_task = [sum(weight * (np.cos(t) * v[0] + np.sin(t) * v[1]) for v in vel) for t in dirs]
    assert parts["proxy_own"][0] == pytest.approx(per_task[3], abs=1e-4)
    assert parts["proxy_other"][0] == pytest.approx((sum(per_task) - per_task[3]) / (len(dirs) - 1), abs=1e-4)
    spread = np.mean([np.std([weight * (np.cos(t) * v[0] + np.sin(t) * v[1]) for t in dirs]) for v in vel])
    assert parts["direction_spread"] == pytest.approx(spread, rel=1e-4)

    # the direction read back by least squares: a loop of np.linalg.lstsq on random rows, and exact when it holds
    g = np.random.default_rng(1)
    v, theta, m = g.normal(size=(6, 12, 2)), g.uniform(0, 2 * np.pi, 6), g.random((6, 12)) < 0.7
    pv = g.normal(size=(6, 12))
    for k in range(6):
        x = np.linalg.lstsq(v[k][m[k]], pv[k][m[k]], rcond=None)[0]
        want = np.degrees(abs(np.angle(np.exp(1j * (np.arctan2(x[1], x[0]) - theta[k])))))
        assert direction_errors(v, pv, m, theta)[k] == pytest.approx(want, abs=1e-6)
    exact = np.einsum("ntk,nk->nt", v, np.stack([np.cos(theta), np.sin(theta)], 1))
    assert np.all(direction_errors(v, exact, m, theta) < 1e-4)
    data = collect(family, "quick", out_dir=str(tmp_path), progress=False, total_steps=60, random_steps=60,
                   update_after=60, checkpoint_every=60, keep_from=60, keep_to=60, n_traj=1)
    assert _Data(data).progress_weight == pytest.approx(weight)  # read from the file's family's env
    script = os.path.join(root, "scripts", "diagnose_humanoid_data.py")
    p = subprocess.run([sys.executable, script, data, "--runs", str(tmp_path / "norun")], capture_output=True,
                       text=True)
    assert p.returncode == 0, p.stderr
    assert any(ln.startswith(f"| 60 | {fam.n_tasks} |") for ln in p.stdout.splitlines())
    assert f"| {tmp_path / 'norun'} | no context distances logged |" in p.stdout
    assert f"| whole trajectories | {fam.n_tasks} |" in p.stdout
    short = subprocess.run([sys.executable, script, data, "--window", "1"], capture_output=True, text=True)
    assert short.returncode == 2 and short.stderr.count("\n") == 1 and "--window" in short.stderr
    bad = subprocess.run([sys.executable, script, str(tmp_path / "none.h5")], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "none.h5" in bad.stderr


def test_midrun_summary_is_the_mean_and_spread_over_the_window_by_hand():
    """``summarise_midrun`` on three hand-made checkpoints: mean -140, sample s.d. 52.92 (sqrt(2800)), the lowest
    and highest with their steps, two inside -110 ± 15 (|-100 + 110| = |-120 + 110| = 10); ``midrun_window``
    keeps steps >= since and names the folder when nothing is left."""
    from tcmrl.analysis.curves import midrun_window, summarise_midrun

    rows = [{"step": s, "ood": v} for s, v in ((1000, -100.0), (2000, -120.0), (3000, -200.0))]
    assert summarise_midrun(rows, (-110.0, 15.0)) == (
        "checkpoints at steps 1000-3000 (3): OOD online mean -140.00, s.d. 52.92 over checkpoints; lowest -200.00 "
        "(step 3000), highest -100.00 (step 1000); inside the paper's -110.00 ± 15.00: 2 of 3")
    assert summarise_midrun(rows[2:], None) == ("checkpoints at steps 3000-3000 (1): OOD online mean -200.00 over "
                                                "checkpoints; lowest -200.00 (step 3000), highest -200.00 (step 3000)")
    assert midrun_window("D", rows, 1500) == rows[1:] and midrun_window("D", rows, 0) == rows
    with pytest.raises(ConfigError, match=r"--since 3001: D has no checkpoint meta-test at step >= 3001 \(its last is "
                                          r"step 3000\)"):
        midrun_window("D", rows, 3001)
