"""A small soak test (issue 14): ``tcmrl train`` and ``tcmrl sweep`` killed with SIGKILL at random
moments and restarted end with exactly the weights and logs of an uninterrupted run, and no worker
outlives a killed sweep."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from tcmrl.data import collect

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    return collect("point-robot", "quick", out_dir=str(tmp_path_factory.mktemp("d")), progress=False)


def _train_cmd(data, out, resume=False):
    return [sys.executable, "-m", "tcmrl", "train", "--family", "point-robot", "--method", "tcmrl", "--data", data,
            "--out", out, "--steps", "80", "--preset", "tiny", "--quiet", "--set", "checkpoint_every=10",
            "--set", "torch_threads=1"] + (["--resume"] if resume else [])


def _same_run(a, b):
    sa = torch.load(os.path.join(a, "checkpoint.pt"), weights_only=True)
    sb = torch.load(os.path.join(b, "checkpoint.pt"), weights_only=True)
    assert sa["step"] == sb["step"] == 80
    for part in ("encoder", "ac", "method"):
        for k in sa[part]:
            assert torch.equal(sa[part][k], sb[part][k]), (part, k)
    rows = lambda p: [json.loads(x) for x in open(os.path.join(p, "metrics.jsonl"))]  # noqa: E731
    ra, rb = rows(a), rows(b)
    assert [r["step"] for r in ra] == [r["step"] for r in rb]
    assert [r["loss_q"] for r in ra] == [r["loss_q"] for r in rb]


def test_train_killed_twice_resumes_bit_identically(data_file, tmp_path):
    ref = str(tmp_path / "ref")
    assert subprocess.run(_train_cmd(data_file, ref), env=ENV, capture_output=True).returncode == 0
    run = str(tmp_path / "killed")
    rng = np.random.default_rng(0)
    started = False
    for _ in range(2):
        p = subprocess.Popen(_train_cmd(data_file, run, resume=started), env=ENV, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        t0 = time.time()
        while not os.path.exists(os.path.join(run, "checkpoint.pt")) and time.time() - t0 < 120:
            time.sleep(0.05)
        time.sleep(float(rng.uniform(0.0, 1.5)))  # somewhere after a checkpoint, maybe during one
        p.send_signal(signal.SIGKILL)
        p.wait()
        started = os.path.exists(os.path.join(run, "checkpoint.pt"))
    r = subprocess.run(_train_cmd(data_file, run, resume=started), env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    _same_run(ref, run)


def test_killed_sweep_leaves_no_worker_and_resumes(data_file, tmp_path):
    grid = {"out": str(tmp_path / "runs"), "families": ["point-robot"], "methods": ["focal", "tcmrl"], "seeds": [0],
            "steps": 40, "data": {"point-robot": data_file}, "overrides": {"meta_batch": 4, "rl_batch": 32,
            "hidden": 16, "n_hidden": 1, "latent": 4, "eval_every": 0, "checkpoint_every": 10, "log_every": 10}}
    path = tmp_path / "grid.json"
    path.write_text(json.dumps(grid))
    cmd = [sys.executable, "-m", "tcmrl", "sweep", str(path), "--workers", "2"]
    p = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = tmp_path / "runs" / "point-robot" / "focal-full" / "seed0" / "checkpoint.pt"
    t0 = time.time()
    while not ckpt.exists() and time.time() - t0 < 180:
        time.sleep(0.05)
    children = subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True, text=True).stdout.split()
    p.send_signal(signal.SIGKILL)
    p.wait()
    time.sleep(2.0)
    alive = [c for c in children if os.path.exists(f"/proc/{c}") and
             "zombie" not in open(f"/proc/{c}/status").read().lower()]
    assert not alive, f"pool workers outlived the killed sweep: {alive}"
    r = subprocess.run(cmd, env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for m in ("focal", "tcmrl"):
        res = json.load(open(tmp_path / "runs" / "point-robot" / f"{m}-full" / "seed0" / "eval" / "results.json"))
        assert res["step"] == 40
