"""Bad input, table-driven (issue 14): every row is a command line that must end in exactly one line on
stderr naming the problem, exit status 2, and nothing written outside the test's folder. A new command
joins by adding rows."""

import json
import os

import pytest

from tcmrl.cli import main
from tcmrl.data import collect


@pytest.fixture(scope="module")
def ctx(tmp_path_factory):
    """A quick dataset, a trained tiny run, and damaged copies of their files."""
    from tcmrl.config import make_train_config
    from tcmrl.train import Trainer

    d = tmp_path_factory.mktemp("bad")
    data = collect("point-robot", "quick", out_dir=str(d / "data"), progress=False)
    run = str(d / "run")
    Trainer(make_train_config("point-robot", "focal", preset="tiny", data=data, steps=2), run).fit(progress=False)
    (d / "afile").write_text("x")
    (d / "notjson.json").write_text("{nope")
    (d / "list.json").write_text("[1, 2]")
    (d / "binary.json").write_bytes(b"\xff\xfe\x00")
    (d / "grid-seeds.json").write_text(json.dumps({"out": str(d / "g"), "families": ["point-robot"],
                                                   "methods": ["focal"], "seeds": 3}))
    (d / "grid-out.json").write_text(json.dumps({"out": None, "families": ["point-robot"], "methods": ["focal"],
                                                 "seeds": [0]}))
    (d / "grid-method.json").write_text(json.dumps({"out": str(d / "g"), "families": ["point-robot"],
                                                    "methods": ["nope"], "seeds": [0]}))
    (d / "grid-over.json").write_text(json.dumps({"out": str(d / "g"), "families": ["point-robot"],
                                                  "methods": ["focal"], "seeds": [0], "overrides": {"data": "x"}}))
    (d / "grid-type.json").write_text(json.dumps({"out": str(d / "g"), "families": ["point-robot"],
                                                  "methods": ["focal"], "seeds": [0], "overrides": {"hidden": "abc"}}))
    (d / "grid-axis.json").write_text(json.dumps({"out": str(d / "g"), "families": ["point-robot"],
                                                  "methods": ["tcmrl"], "seeds": [0], "axes": {"K": [16, 2.5]}}))
    for name, fields in (("grid-variant", {"methods": ["focal", "tcmrl"], "variants": ["ful"]}),
                         ("grid-family", {"families": ["cheetah"]}), ("grid-seed", {"seeds": [0, "1"]}),
                         ("grid-steps", {"steps": -5}), ("grid-start", {"start_from": 5})):
        (d / f"{name}.json").write_text(json.dumps({"out": str(d / "g"), "families": ["point-robot"],
                                                    "methods": ["tcmrl"], "seeds": [0], **fields}))
    (d / "junk.h5").write_bytes(os.urandom(4096))
    trunc = d / "trunc.h5"
    trunc.write_bytes(open(data, "rb").read()[:5000])
    broken = d / "broken-run"
    broken.mkdir()
    (broken / "config.json").write_text('{"family": "point-robot", "hidden": "big"}')
    import shutil

    import numpy as np

    from tcmrl.evaluation import evaluate_run

    done = str(d / "done")
    shutil.copytree(run, done)
    evaluate_run(done, splits=("test", "train"))
    for name, damage in (("res-trunc", lambda p: open(p, "w").write('{"step": 2, "ood": {')),
                         ("res-list", lambda p: open(p, "w").write("[]")),
                         ("res-type", lambda p: json.dump({**json.load(open(p)), "ood": {
                             **json.load(open(p))["ood"], "return": "good"}}, open(p + ".new", "w")))):
        target = d / name
        shutil.copytree(done, target)
        damage(str(target / "eval" / "results.json"))
        if (target / "eval" / "results.json.new").exists():
            os.replace(target / "eval" / "results.json.new", target / "eval" / "results.json")
    shutil.copytree(done, d / "npz-object")
    shutil.copytree(run, d / "eval-blocked")  # a file where evaluate writes its eval/ directory
    (d / "eval-blocked" / "eval").write_text("x")
    np.savez(d / "npz-object" / "eval" / "contexts.npz", offline_contexts=np.array([{"a": 1}], dtype=object))
    return {"d": str(d), "data": data, "run": run, "done": done}


TRAIN = ["train", "--family", "point-robot", "--data", "{data}", "--out", "{d}/t", "--quiet", "--preset", "tiny"]
CASES = [  # (argv, a piece of the one-line message)
    (["nope"], "invalid choice"),
    (TRAIN + ["--set", "hidden=abc"], "field 'hidden' must be int"),
    (TRAIN + ["--set", "hidden=1.5"], "field 'hidden' must be int"),
    (TRAIN + ["--set", "meta_batch=1e4"], "field 'meta_batch' must be int"),
    (TRAIN + ["--set", "use_for=maybe"], "field 'use_for' must be true/false"),
    (TRAIN + ["--set", "gamma=[1]"], "field 'gamma' must be float"),
    (TRAIN + ["--set", "family=cheetah-vel"], "'family' is not an override"),
    (TRAIN + ["--set", "data=x.h5"], "'data' is not an override"),
    (TRAIN + ["--set", "nonsense=1"], "unknown field 'nonsense'"),
    (TRAIN + ["--set", "noequals"], "--set expects key=value"),
    (TRAIN + ["--method", "nope"], "unknown method 'nope'"),
    (TRAIN + ["--variant", "no-cm", "--method", "focal"], "unknown variant 'no-cm' of method 'focal'"),
    (TRAIN + ["--method", "focal", "--set", "K=16"], "unknown field 'K'"),
    (TRAIN + ["--steps", "0"], "--steps: must be in [1"),
    (TRAIN + ["--seed", "-1"], "--seed: must be in [0"),
    (TRAIN + ["--seed", "99999999999"], "--seed: must be in [0"),
    (TRAIN + ["--set", "meta_batch=0"], "'meta_batch' must be >= 1"),
    (TRAIN + ["--set", "meta_batch=500"], "'meta_batch' = 500 exceeds"),
    (TRAIN + ["--set", "checkpoint_every=15"], "multiple of 'log_every'"),
    (TRAIN + ["--set", "keep_every=7"], "'keep_every' = 7 must be 0 or a multiple of 'checkpoint_every'"),
    (TRAIN + ["--method", "corro", "--set", "backbone=context_only"],
     "method 'corro' trains its contexts with the actor-critic (rl_context)"),
    (TRAIN + ["--set", "enc_norm=batchnorm"], "'enc_norm' must be one of"),
    (TRAIN + ["--set", "enc_preact_reg=-0.1"], "'enc_preact_reg' must be >= 0"),
    (TRAIN + ["--set", "enc_grad_clip=-10"], "'enc_grad_clip' must be >= 0"),
    (TRAIN + ["--set", "dual_holdout=1.5"], "'dual_holdout' must be in [0, 1)"),
    (TRAIN + ["--set", "cm_form=cubic"], "'cm_form' must be one of ['squared', 'distance', 'huber']"),
    (TRAIN + ["--set", "cm_form=huber", "--set", "cm_huber_delta=0"], "'cm_huber_delta' must be > 0"),
    (TRAIN + ["--set", "hidden=1000000"], "networks of width 1000000"),
    (TRAIN + ["--set", "K=100000000", "--set", "hidden=256"], "for the encoder alone"),
    (TRAIN + ["--set", "matmul_precision=fp8"], "'matmul_precision' must be one of"),
    (["train", "--family", "point-robot", "--data", "{d}/none.h5", "--out", "{d}/t2"], "no such dataset file"),
    (["train", "--family", "point-robot", "--data", "{d}/junk.h5", "--out", "{d}/t3"], "not a readable HDF5 file"),
    (["train", "--family", "point-robot", "--data", "{d}/trunc.h5", "--out", "{d}/t4"], "trunc.h5"),
    (["train", "--family", "cheetah-vel", "--data", "{data}", "--out", "{d}/t5"], "expected 'cheetah-vel'"),
    (["train", "--family", "point-robot", "--data", "{data}", "--out", "{d}/afile"], "is not a directory"),
    (["train", "--family", "point-robot", "--data", "{data}", "--out", "/proc/tcmrl-run"], "/proc/tcmrl-run"),
    (["train", "--config", "{d}/notjson.json", "--out", "{d}/t6"], "cannot read the config file"),
    (["train", "--config", "{d}/list.json", "--out", "{d}/t6"], "must be a JSON object"),
    (["train", "--config", "{d}/binary.json", "--out", "{d}/t6"], "cannot read the config file"),
    (["train", "--config", "{run}/config.json", "--method", "tcmrl"], "come from the file"),
    (["train", "--family", "point-robot"], "--data is required"),
    (["evaluate", "{d}/nowhere"], "config.json"),
    (["evaluate", "{d}/broken-run"], "field 'hidden' must be int"),
    (["evaluate", "{run}", "--data", "{d}/none.h5"], "no such dataset file"),
    (["rollout", "{run}", "--task", "9999"], "9999"),
    (["rollout", "{run}", "--episodes", "0"], "--episodes: must be in [1"),
    (["landscape", "{run}", "--grid", "1"], "--grid: must be in [3"),
    (["landscape", "{run}", "--eps", "-1"], "--eps: must be a positive number"),
    (["report", "{d}", "--out", "{d}/rep"], "not a run directory"),
    (["report", "{run}", "--out", "{d}/rep"], "not evaluated yet"),
    (["plot", "{run}", "--out", "{d}/p.png"], "none of the runs logged"),
    (["report", "{d}/res-trunc", "--out", "{d}/rep"], "cannot read the results file"),
    (["report", "{d}/res-list", "--out", "{d}/rep"], "must hold a JSON object"),
    (["report", "{d}/res-type", "--out", "{d}/rep"], "field 'ood.return' must be a finite number"),
    (["report", "{d}/npz-object", "--out", "{d}/rep"], "cannot read the contexts file"),
    (["collect", "--family", "point-robot", "--set", "seed=-1", "--out", "{d}/c"], "'seed' must be in [0"),
    (["sweep", "{d}/grid-seeds.json"], "'seeds' must be a non-empty list"),
    (["sweep", "{d}/grid-out.json"], "'out' must be a directory path"),
    (["sweep", "{d}/grid-method.json"], "unknown method 'nope'"),
    (["sweep", "{d}/grid-over.json"], "'data' is not an override"),
    (["sweep", "{d}/notjson.json"], "cannot read the grid file"),
    (["sweep", "{d}/grid-type.json"], "field 'hidden' must be int"),
    (["sweep", "{d}/grid-axis.json"], "field 'K' must be int"),
    (["sweep", "{d}/grid-variant.json"], "no method of the grid has variant 'ful' (choose from full, no-back"),
    (["sweep", "--plan", "{d}/grid-variant.json"], "no method of the grid has variant 'ful'"),
    (["sweep", "{d}/grid-family.json"], "'families': unknown family 'cheetah' (choose from point-robot"),
    (["sweep", "{d}/grid-seed.json"], "'seeds' must be a list of integers"),
    (["sweep", "{d}/grid-steps.json"], "grid field 'steps' must be an integer >= 1, got -5"),
    (["sweep", "--plan", "{d}/grid-start.json"], "grid field 'start_from' must be a directory path"),
    (TRAIN + ["--set", "torch_threads=-1"], "'torch_threads' must be >= 0"),
    (TRAIN + ["--set", "eval_every=-5"], "'eval_every' must be >= 0"),
    (TRAIN + ["--set", "explore_steps=-7"], "'explore_steps' must be >= -1"),
    (TRAIN + ["--set", "gamma=1.5"], "'gamma' must be in (0, 1]"),
    (TRAIN + ["--set", "lr=0"], "'lr' must be > 0"),
    (["collect", "--family", "nope", "--out", "{d}/c"], "nope"),
    (["collect", "--family", "point-robot", "--set", "n_traj=2.5", "--out", "{d}/c"], "field 'n_traj' must be int"),
    (["collect", "--family", "point-robot", "--set", "family=x", "--out", "{d}/c"], "'family' is not an override"),
    (["collect", "--family", "point-robot", "--shard", "3", "--out", "{d}/c"], "--shard must be i/n"),
    (["collect", "--family", "point-robot", "--out", "{d}/afile"], "afile"),
    (["data", "info", "{d}/junk.h5"], "not a readable HDF5 file"),
    (["data", "info", "{d}/trunc.h5"], "trunc.h5"),
    (["data", "export-minari", "{data}", "--out", "{d}/m", "--task", "100"], "--task 100"),
    (["envs", "--family", "nope"], "nope"),
    (["envs", "--seconds", "0"], "--seconds: must be a positive number"),
    (TRAIN + ["--device", "gpu"], "--device: must be auto, cpu, cuda or cuda:N"),
    (TRAIN + ["--set", "device=tpu"], "field 'device' must be auto, cpu, cuda or cuda:N"),
    (["evaluate", "{run}", "--device", "cuda:x"], "--device: must be auto, cpu, cuda or cuda:N"),
    (["evaluate", "{run}", "--eval-seeds", "0"], "--eval-seeds: must be in [1, 1000), got 0"),
    (["evaluate", "{d}/eval-blocked"], "eval-blocked/eval: cannot use as the run's eval directory (it exists and is"),
    (["bench", "train", "--device", "mps"], "--device: must be auto, cpu, cuda or cuda:N"),
    (["bench", "overhead", "--rounds", "0"], "--rounds: must be in [1"),
    (["quickstart", "--out", "{d}/afile"], "afile"),
]
if not __import__("torch").cuda.is_available():  # asking for a GPU where there is none
    CASES += [(TRAIN + ["--device", "cuda"], "no CUDA device"), (["evaluate", "{run}", "--device", "cuda:0"],
                                                                  "no CUDA device")]


@pytest.mark.parametrize("argv,message", CASES, ids=[" ".join(a)[:60] for a, _ in CASES])
def test_bad_input_is_one_line_and_exit_2(argv, message, ctx, capsys):
    args = [a.format(**ctx) for a in argv]
    capsys.readouterr()
    try:
        rc = main(args)
    except SystemExit as e:  # argparse's own refusals
        rc = e.code
    err = capsys.readouterr().err.strip()
    assert rc == 2, (rc, err)
    assert len(err.splitlines()) == 1 and message in err, err
    assert "Traceback" not in err
