"""Offline datasets: collection, storage round-trip, resume after a kill, validation, sampling."""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import torch

from tcmrl.config import make_train_config
from tcmrl.data import TaskData, collect, load, make_config, save
from tcmrl.data.storage import Dataset, fingerprint
from tcmrl.envs import get_family
from tcmrl.errors import ConfigError, DataError

TINY = dict(total_steps=400, random_steps=200, update_after=100, checkpoint_every=100, keep_from=200,
            keep_to=400, n_traj=2, hidden=16, batch_size=32)


@pytest.fixture(scope="module")
def quick_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    return collect("sparse-point-robot", "quick", out_dir=str(out), progress=False, **TINY)


def test_collect_writes_complete_dataset(quick_file):
    ds = load(quick_file, family="sparse-point-robot")
    tr = ds.trajectories
    n_ckpt = len(range(200, 401, 100))
    assert ds.n_trajectories == 100 * n_ckpt * 2
    assert sorted(np.unique(tr["checkpoint_id"]).tolist()) == [200, 300, 400]
    assert np.bincount(tr["task_id"]).tolist() == [n_ckpt * 2] * 100  # train AND test tasks
    assert ds.is_test.sum() == 20 and ds.has_dense_rewards
    assert np.all(tr["lengths"] == 20) and np.all(tr["truncated"][:, -1]) and not tr["terminated"].any()
    # Stored transitions are consistent with the environment: s' = s + 0.1 a, next obs chains on.
    np.testing.assert_allclose(tr["next_observations"], tr["observations"] + 0.1 * tr["actions"], atol=1e-5)
    np.testing.assert_allclose(tr["observations"][:, 1:], tr["next_observations"][:, :-1])
    # Sparse and dense rewards recomputed from the stored states and the task's goal.
    goal = ds.task_params["goal"][tr["task_id"]][:, None, :]
    d = np.linalg.norm(tr["next_observations"] - goal, axis=-1)
    np.testing.assert_allclose(tr["dense_rewards"], -d, atol=1e-5)
    np.testing.assert_allclose(tr["rewards"], np.where(d <= 0.2, 1 - d / 0.2, 0), atol=1e-5)
    assert ds.config["n_traj"] == 2 and ds.split["test_tasks"] == np.flatnonzero(ds.is_test).tolist()


def test_collect_is_deterministic_and_seed_matters(tmp_path, quick_file):
    again = collect("sparse-point-robot", "quick", out_dir=str(tmp_path / "a"), progress=False, **TINY)
    other = collect("sparse-point-robot", "quick", out_dir=str(tmp_path / "b"), progress=False, seed=1, **TINY)
    a, b, c = load(quick_file), load(again), load(other)
    for k in a.trajectories:
        np.testing.assert_array_equal(a.trajectories[k], b.trajectories[k], err_msg=k)
    assert not np.array_equal(a.trajectories["actions"], c.trajectories["actions"])


def test_collect_again_is_a_no_op_and_config_mismatch_is_refused(quick_file):
    out = os.path.dirname(quick_file)
    before = os.stat(quick_file).st_mtime_ns
    assert collect("sparse-point-robot", "quick", out_dir=out, progress=False, **TINY) == quick_file
    assert os.stat(quick_file).st_mtime_ns == before
    with pytest.raises(ConfigError, match="different config"):
        collect("sparse-point-robot", "quick", out_dir=out, progress=False, **{**TINY, "n_traj": 3})


def test_behaviour_improves_along_checkpoints(tmp_path):
    path = collect("point-robot", "quick", out_dir=str(tmp_path), progress=False)
    ds = load(path)
    ret, ck = ds.returns(), ds.trajectories["checkpoint_id"]
    first, last = ret[ck == ck.min()].mean(), ret[ck == ck.max()].mean()
    assert last > first + 0.5, (first, last)  # mixed-quality data along a learning curve


def test_resume_after_kill_gives_identical_data(tmp_path):
    args = ["--family", "point-robot", "--profile", "quick", "--quiet", "--set", "tasks_per_chunk=20",
            "--set", "total_steps=600", "--set", "checkpoint_every=200", "--set", "keep_from=200",
            "--set", "keep_to=600", "--set", "n_traj=2"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    ref_dir, kill_dir = tmp_path / "ref", tmp_path / "kill"
    cmd = [sys.executable, "-m", "tcmrl.cli", "collect", *args]
    subprocess.run([*cmd, "--out", str(ref_dir)], check=True, env=env, capture_output=True)
    proc = subprocess.Popen([*cmd, "--out", str(kill_dir)], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    parts = kill_dir / ".point-robot-quick.parts"
    deadline = time.time() + 120
    # Kill once the first chunk is finished and the second has a mid-chunk learner state.
    while time.time() < deadline and not ((parts / "chunk000.h5").exists() and (parts / "chunk001.state.pt").exists()):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (parts / "chunk000.h5").exists() and not (kill_dir / "point-robot-quick.h5").exists()
    r = subprocess.run([*cmd, "--out", str(kill_dir)], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    a, b = load(str(ref_dir / "point-robot-quick.h5")), load(str(kill_dir / "point-robot-quick.h5"))
    for k in a.trajectories:
        np.testing.assert_array_equal(a.trajectories[k], b.trajectories[k], err_msg=k)
    assert not parts.exists()
    _same_content(str(ref_dir / "point-robot-quick.h5"), str(kill_dir / "point-robot-quick.h5"))


# -- validation ---------------------------------------------------------------------------------


def _copy(ds: Dataset, **traj_changes) -> Dataset:
    tr = {k: v.copy() for k, v in ds.trajectories.items()}
    tr.update(traj_changes)
    return Dataset(ds.family, ds.profile, ds.obs_dim, ds.act_dim, ds.horizon,
                   {k: v.copy() for k, v in ds.task_params.items()}, ds.is_test.copy(), tr, ds.config,
                   ds.split, ds.seeds, dict(ds.meta))


def test_round_trip(tmp_path, quick_file):
    ds = load(quick_file)
    p = str(tmp_path / "copy.h5")
    save(ds, p)
    back = load(p)
    for k in ds.trajectories:
        np.testing.assert_array_equal(ds.trajectories[k], back.trajectories[k])
    for k in ds.task_params:
        np.testing.assert_array_equal(ds.task_params[k], back.task_params[k])
    assert back.config == ds.config and back.split == ds.split and back.family == ds.family


def test_bad_files_give_clear_errors(tmp_path, quick_file):
    ds = load(quick_file)
    with pytest.raises(DataError, match="no such dataset file"):
        load(str(tmp_path / "missing.h5"))
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes(open(quick_file, "rb").read()[:5000])
    with pytest.raises(DataError, match=r"trunc\.h5: not a readable HDF5 file"):
        load(str(trunc))
    with pytest.raises(DataError, match="attribute 'family' is 'sparse-point-robot', expected 'point-robot'"):
        load(quick_file, family="point-robot")
    p = str(tmp_path / "v.h5")
    save(ds, p)
    with h5py.File(p, "a") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(DataError, match="'schema_version' is 99"):
        load(p)
    save(ds, p)
    with h5py.File(p, "a") as f:  # a relabelled file: 2-D point-robot arrays named as cheetah-vel
        f.attrs["family"] = "cheetah-vel"
    with pytest.raises(DataError, match="attribute 'obs_dim' = 2 does not fit family 'cheetah-vel' \\(20\\)"):
        load(p)
    save(ds, p)
    with h5py.File(p, "a") as f:  # flip data without updating the checksum
        f["trajectories/rewards"][0, 0] += 1.0
    with pytest.raises(DataError, match="'trajectories/rewards' fails its checksum"):
        load(p)
    obs = ds.trajectories["observations"].copy()
    obs[3, 4, 0] = np.nan
    with pytest.raises(DataError, match="'trajectories/observations' contains NaN"):
        save(_copy(ds, observations=obs), p)
    with pytest.raises(DataError, match=r"'trajectories/actions' has shape \(\d+, 20, 3\)"):
        save(_copy(ds, actions=np.zeros((ds.n_trajectories, 20, 3), np.float32)), p)
    keep = ds.trajectories["task_id"] != 7
    sub = {k: v[keep] for k, v in ds.trajectories.items()}
    with pytest.raises(DataError, match=r"no trajectories for tasks \[7\]"):
        save(_copy(ds, **sub), p)
    with h5py.File(p, "a") as f:
        del f["trajectories/actions"]
    with pytest.raises(DataError, match="missing field 'trajectories/actions'"):
        load(p)


def test_failed_write_leaves_existing_file_intact(tmp_path, quick_file):
    ds = load(quick_file)
    p = str(tmp_path / "keep.h5")
    save(ds, p)
    before = open(p, "rb").read()
    acts = ds.trajectories["actions"].copy()
    acts[0, 0, 0] = np.inf
    with pytest.raises(DataError):
        save(_copy(ds, actions=acts), p)
    assert open(p, "rb").read() == before and os.listdir(tmp_path) == ["keep.h5"]


def test_cli_bad_input_exit_2(tmp_path, capsys):
    from tcmrl.cli import main

    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5 at all")
    assert main(["data", "info", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.h5: not a readable HDF5 file" in err[0]
    assert main(["collect", "--family", "point-robot", "--profile", "huge", "--out", str(tmp_path)]) == 2
    assert "unknown profile 'huge'" in capsys.readouterr().err
    assert main(["collect", "--family", "point-robot", "--set", "nope=1", "--out", str(tmp_path)]) == 2
    assert "--set: unknown field 'nope'" in capsys.readouterr().err


def test_profiles_are_visible_configs():
    paper = make_config("cheetah-vel", "paper")
    assert (paper.total_steps, paper.random_steps, paper.checkpoint_every, paper.n_traj) == (1_000_000, 50_000,
                                                                                              50_000, 50)
    assert paper.kept_checkpoints()[0] == 100_000 and paper.kept_checkpoints()[-1] == 950_000
    pr = make_config("point-robot")
    assert pr.profile == "paper" and pr.kept_checkpoints() == list(range(2200, 4801, 200))
    assert make_config("cheetah-vel").profile == "fast" and make_config("cheetah-vel").mode == "conditioned"


def test_info_and_minari_export(tmp_path, quick_file):
    from tcmrl.data.info import export_minari, format_summary, summary

    s = summary(load(quick_file))
    assert s["tasks"] == {"train": 80, "test": 20} and s["paper_table9_avg_return"] == 7.24
    assert set(s["avg_return_per_checkpoint"]) == {200, 300, 400}
    assert "paper Table 9: 7.24" in format_summary(s)
    # the fields set by --set are named beside the profile's note (which describes the profile, not them)
    prof = dataclasses.asdict(make_config("sparse-point-robot", "quick"))
    assert s["overridden"] == {k: v for k, v in TINY.items() if prof[k] != v} and s["overridden"]
    assert f"fields unlike the profile's: {s['overridden']}" in format_summary(s)
    plain = load(quick_file)
    plain.config = {**prof}
    assert summary(plain)["overridden"] == {} and "unlike" not in format_summary(summary(plain))
    # the CPU kind that wrote it: a float32 collection's bits depend on it (docs/data.md)
    assert s["written_on"]["capability"] == torch.backends.cpu.get_cpu_capability()
    assert f"({s['written_on']['capability']} kernels)" in format_summary(s)
    pytest.importorskip("minari")
    before = os.environ.get("MINARI_DATASETS_PATH")
    ids = export_minari(load(quick_file), str(tmp_path / "m"), tasks=[4])
    assert os.environ.get("MINARI_DATASETS_PATH") == before  # set only while writing
    # a Minari user, in a fresh process: load, read the metadata, rebuild the env
    code = f"""
import json, minari
md = minari.load_dataset({ids[0]!r})
m = md.storage.metadata
env = md.recover_environment()
ep = next(md.iterate_episodes())
ns = minari.namespace.get_namespace_metadata({ids[0].rsplit("/", 1)[0]!r})
print(json.dumps({{"episodes": md.total_episodes, "steps": md.total_steps, "goal": m["task_params"]["goal"],
                  "split": m["task_split"], "ckpts": m["episode_checkpoint_ids"], "min": m["ref_min_score"],
                  "max": m["ref_max_score"], "req": m["requirements"], "env": env.spec.id,
                  "ns_family": ns["family"], "ns_tasks": len(ns["tasks"]),
                  "dense": len(ep.infos.get("dense_reward", []))}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "MINARI_DATASETS_PATH": str(tmp_path / "m")})
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.strip().splitlines()[-1])
    ds = load(quick_file)
    assert r["episodes"] == 6 and r["steps"] == 120 and r["goal"] == ds.task_params["goal"][4].tolist()
    assert r["split"] == ("test" if ds.is_test[4] else "train") and len(r["ckpts"]) == 6
    assert r["dense"] == (21 if "dense_rewards" in ds.trajectories else 0)  # sparse: the dense reward per step
    assert r["min"] <= r["max"] and r["req"][0].startswith("tcmrl==") and r["ns_family"] == ds.family
    assert r["ns_tasks"] == 100 and r["env"] == get_family(ds.family).env_id
    with pytest.raises(DataError, match="--task 100"):
        export_minari(ds, str(tmp_path / "m2"), tasks=[100])


# -- sampler ---------------------------------------------------------------------------------------


def test_sampler_shapes_and_validity(quick_file):
    ds = load(quick_file)
    data = TaskData.from_dataset(ds, split="train")
    assert data.n_tasks == 80 and set(data.task_ids.tolist()) == set(ds.task_ids("train").tolist())
    g = np.random.default_rng(0)
    rows = np.array([0, 5, 7, 5])
    tr = data.sample_transitions(rows, 256, g)
    assert tr["obs"].shape == (4, 256, 2) and tr["act"].shape == (4, 256, 2) and tr["rew"].shape == (4, 256, 1)
    # Every sampled transition belongs to the right task: recompute its dense reward from the goal.
    goal = torch.as_tensor(ds.task_params["goal"][data.task_ids[rows]], dtype=torch.float32)
    d = (tr["next_obs"] - goal[:, None]).norm(dim=-1)
    torch.testing.assert_close(tr["rew"][..., 0], -d, atol=1e-5, rtol=0)
    torch.testing.assert_close(tr["ctx_rew"][..., 0], torch.where(d <= 0.2, 1 - d / 0.2, 0), atol=1e-5, rtol=0)
    w = data.sample_windows(rows, 3, 8, g)
    assert w["obs"].shape == (4, 3, 8, 2) and w["mask"].all()
    torch.testing.assert_close(w["obs"][:, :, 1:], w["next_obs"][:, :, :-1])  # consecutive steps
    whole = data.sample_windows(rows, 2, None, g)
    assert whole["obs"].shape == (4, 2, 20, 2)
    assert torch.all(whole["obs"][:, :, 0] == 0)  # whole trajectories start at the origin


def test_a_checkpoint_range_keeps_exactly_those_trajectories(quick_file):
    ds = load(quick_file)
    ck, tid = ds.trajectories["checkpoint_id"], ds.trajectories["task_id"]
    assert set(np.unique(ck).tolist()) == {200, 300, 400}
    assert ds.with_checkpoints() is ds
    for first, last in [(300, 0), (0, 300), (300, 300), (250, 400)]:
        sub = ds.with_checkpoints(first, last)
        rows = [n for n in range(ds.n_trajectories) if ck[n] >= first and (not last or ck[n] <= last)]  # slow loop
        assert 0 < len(rows) < ds.n_trajectories
        for k, v in ds.trajectories.items():
            np.testing.assert_array_equal(sub.trajectories[k], v[rows])
        data = TaskData.from_dataset(sub, "train")
        assert data.counts.tolist() == [sum(int(tid[n] == t) for n in rows) for t in data.task_ids]
    assert ds.n_trajectories == len(ck)  # the original is untouched
    # per_checkpoint: the first n trajectories (file order) of each (task, checkpoint), as a loop counts them
    for first, per in [(0, 1), (300, 1), (0, 2), (0, 5)]:
        sub = ds.with_checkpoints(first, 0, per)
        seen, rows = {}, []
        for n in range(ds.n_trajectories):
            if ck[n] >= first:
                key = (int(tid[n]), int(ck[n]))
                seen[key] = seen.get(key, 0) + 1
                if seen[key] <= per:
                    rows.append(n)
        assert 0 < len(rows) and (len(rows) < ds.n_trajectories) == (per < 2 or first > 0)  # n_traj is 2 here
        for k, v in ds.trajectories.items():
            np.testing.assert_array_equal(sub.trajectories[k], v[rows])
    assert ds.with_checkpoints(0, 0, 1).n_trajectories == len(set(zip(tid.tolist(), ck.tolist()))) < len(ck)
    with pytest.raises(ConfigError, match="'data_traj_per_checkpoint' must be >= 0"):
        make_train_config("point-robot", data_traj_per_checkpoint=-1)
    with pytest.raises(ConfigError, match=r"'data_first_checkpoint' = 500.* leave 100 of 100 tasks.*200, 300, 400"):
        ds.with_checkpoints(500)
    with pytest.raises(ConfigError, match="'data_last_checkpoint' = 300 is below 'data_first_checkpoint' = 400"):
        make_train_config("point-robot", data_first_checkpoint=400, data_last_checkpoint=300)
    with pytest.raises(ConfigError, match="must be >= 0"):
        make_train_config("point-robot", data_first_checkpoint=-1)


def test_windows_mask_short_trajectories(tmp_path):
    path = collect("hopper-rand-params", "quick", out_dir=str(tmp_path), progress=False,
                   total_steps=300, random_steps=300, update_after=300, checkpoint_every=100, keep_from=300,
                   keep_to=300, n_traj=1, hidden=8)
    ds = load(path)
    lengths = ds.trajectories["lengths"]
    assert lengths.min() < 200  # random hoppers fall
    data = TaskData.from_dataset(ds, split="all")
    g = np.random.default_rng(0)
    w = data.sample_windows(np.arange(data.n_tasks), 1, 200, g)
    np.testing.assert_array_equal(w["mask"].sum(-1)[:, 0].numpy(), data.lengths[:, 0])
    tr = data.sample_transitions(np.arange(data.n_tasks), 64, g)
    assert torch.all(tr["obs"].abs().sum(-1) > 0)  # never the zero padding


# -- scaling out: shards, Ray, bounded rollouts ---------------------------------------------------

SHARDED = dict(TINY, tasks_per_chunk=25)


def _same_content(a_path, b_path):
    """Equal arrays and equal checksum attributes, field by field (the files' creation times differ)."""
    with h5py.File(a_path, "r") as a, h5py.File(b_path, "r") as b:
        names = []
        a.visit(names.append)
        assert sorted(names) == sorted(_names(b))
        for k in names:
            if isinstance(a[k], h5py.Dataset):
                np.testing.assert_array_equal(a[k][()], b[k][()], err_msg=k)
                assert a[k].attrs["sha256"] == b[k].attrs["sha256"], k
        assert a.attrs["config"] == b.attrs["config"]
    assert fingerprint(a_path) == fingerprint(b_path)  # what resuming a run on a remade dataset checks


def _names(f):
    out = []
    f.visit(out.append)
    return out


@pytest.fixture(scope="module")
def unsharded(tmp_path_factory):
    return collect("point-robot", "quick", out_dir=str(tmp_path_factory.mktemp("u")), progress=False, **SHARDED)


def test_shards_in_separate_processes_merge_to_the_unsharded_dataset(tmp_path, unsharded):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    sets = [x for k, v in SHARDED.items() for x in ("--set", f"{k}={v}")]
    cmd = [sys.executable, "-m", "tcmrl.cli", "collect", "--family", "point-robot", "--profile", "quick", "--quiet",
           "--out", str(tmp_path), *sets]
    procs = [subprocess.Popen([*cmd, "--shard", f"{i}/2"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
        assert "--merge" in out
    parts = tmp_path / ".point-robot-quick.parts"
    assert sorted(f.name for f in parts.glob("chunk*.h5")) == [f"chunk{k:03d}.h5" for k in range(4)]
    assert not (tmp_path / "point-robot-quick.h5").exists()  # shards never merge
    r = subprocess.run([*cmd, "--merge"], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    _same_content(unsharded, str(tmp_path / "point-robot-quick.h5"))
    assert not parts.exists()


def test_merge_refuses_missing_shards_and_bad_shard_specs(tmp_path):
    from tcmrl.data import merge_shards

    collect("point-robot", "quick", out_dir=str(tmp_path), progress=False, shard=(1, 4), **SHARDED)
    with pytest.raises(DataError, match=r"chunks \[0, 2, 3\] are not finished"):
        merge_shards("point-robot", "quick", out_dir=str(tmp_path), **SHARDED)
    with pytest.raises(ConfigError, match="shard"):
        collect("point-robot", "quick", out_dir=str(tmp_path), progress=False, shard=(4, 4), **SHARDED)
    with pytest.raises(ConfigError, match="different config"):  # a shard of another config may not mix in
        collect("point-robot", "quick", out_dir=str(tmp_path), progress=False, shard=(0, 4), **{**SHARDED, "seed": 5})


def test_a_chunk_being_collected_is_refused_to_a_second_collector(tmp_path):
    """Two evidence lanes (or a shard started twice) that collect the same file: the second is refused at once,
    one clear error, instead of racing the first one's part files; the chunks another process finished are
    taken as they are."""
    from tcmrl.files import RunLock

    out = str(tmp_path)
    collect("point-robot", "quick", out_dir=out, progress=False, shard=(1, 4), **SHARDED)  # chunk 1 done
    parts = os.path.join(out, ".point-robot-quick.parts")
    with RunLock(parts, "dataset chunk", name=".lock-chunk000"):  # as if another process collects chunk 0
        with pytest.raises(ConfigError, match="another process is writing this dataset chunk"):
            collect("point-robot", "quick", out_dir=out, progress=False, **SHARDED)
    assert sorted(f for f in os.listdir(parts) if f.endswith(".h5")) == ["chunk001.h5"]  # nothing destroyed


def test_ray_backend_on_a_local_instance_gives_the_same_dataset(tmp_path, unsharded):
    ray = pytest.importorskip("ray")
    try:
        path = collect("point-robot", "quick", out_dir=str(tmp_path), progress=False, backend="ray", workers=2,
                       **SHARDED)
    finally:
        ray.shutdown()
    _same_content(unsharded, path)


def test_rollout_blocks_bound_the_envs_and_keep_every_trajectory(tmp_path):
    kw = dict(total_steps=120, random_steps=60, update_after=40, checkpoint_every=40, keep_from=80, keep_to=120,
              n_traj=3, hidden=16, batch_size=4)
    whole = load(collect("cheetah-vel", "quick", out_dir=str(tmp_path / "a"), progress=False, rollout_envs=0, **kw))
    blocks = load(collect("cheetah-vel", "quick", out_dir=str(tmp_path / "b"), progress=False, rollout_envs=70, **kw))
    for ds in (whole, blocks):  # 100 tasks x 3 trajectories x 2 kept checkpoints, in (checkpoint, repeat, task) order
        assert ds.n_trajectories == 600
        np.testing.assert_array_equal(ds.trajectories["task_id"], np.tile(np.arange(100), 6))
        np.testing.assert_array_equal(ds.trajectories["checkpoint_id"], np.repeat([80, 120], 300))
    # the same behaviour policy, other rollout seeds per block: same states at t = 0, other actions
    np.testing.assert_allclose(whole.trajectories["observations"][:, 0].std(0),
                               blocks.trajectories["observations"][:, 0].std(0), rtol=0.5)
    assert not np.array_equal(whole.trajectories["actions"], blocks.trajectories["actions"])


def test_per_task_rollout_blocks_round_to_whole_repeats(tmp_path):
    # per-task agents act as one ensemble over the chunk's tasks: 70 envs round down to 50 (two repeats of the
    # chunk's 25 tasks) and 7 grow to one repeat (25), instead of failing mid-collection
    kw = dict(total_steps=60, random_steps=30, update_after=20, checkpoint_every=30, keep_from=60, keep_to=60,
              n_traj=3, hidden=8, batch_size=4, tasks_per_chunk=25)
    for envs in (70, 7):
        ds = load(collect("point-robot", "quick", out_dir=str(tmp_path / str(envs)), progress=False,
                          rollout_envs=envs, **kw))
        assert ds.n_trajectories == 300


def test_streamed_save_equals_save_and_validates_each_part(tmp_path, quick_file):
    from tcmrl.data.collect import _save_part
    from tcmrl.data.storage import save_streamed

    ds = load(quick_file)
    cuts = [0, 7, 150, ds.n_trajectories]
    parts = []
    for k, (a, b) in enumerate(zip(cuts, cuts[1:])):
        parts.append(str(tmp_path / f"p{k}.h5"))
        _save_part(parts[-1], {f: v[a:b] for f, v in ds.trajectories.items()})
    header = _copy(ds)
    header.trajectories = {f: np.zeros(0) for f in ds.trajectories}
    save_streamed(header, parts, str(tmp_path / "streamed.h5"))
    save(ds, str(tmp_path / "whole.h5"))
    _same_content(str(tmp_path / "whole.h5"), str(tmp_path / "streamed.h5"))
    bad = {f: v[:5].copy() for f, v in ds.trajectories.items()}
    bad["rewards"][0, 0] = np.nan
    _save_part(str(tmp_path / "bad.h5"), bad)
    with pytest.raises(DataError, match=r"part bad.h5\): field 'trajectories/rewards' contains NaN"):
        save_streamed(header, [parts[0], str(tmp_path / "bad.h5")], str(tmp_path / "x.h5"))
    with pytest.raises(DataError, match="no trajectories for tasks"):  # coverage over all parts
        save_streamed(header, parts[:1], str(tmp_path / "y.h5"))
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "y.h5").exists()


def test_stale_temporaries_of_a_killed_call_are_removed(tmp_path):
    from tcmrl.data.collect import _remove_stale_temporaries

    path = str(tmp_path / "point-robot-quick.h5")
    parts = tmp_path / ".point-robot-quick.parts"
    parts.mkdir()
    dead, alive = 2 ** 22 + 12345, os.getpid()  # a PID above Linux's pid_max does not exist
    stale = [tmp_path / f"point-robot-quick.h5.tmp-{dead}", parts / f"chunk000.state.pt.tmp-{dead}"]
    live = tmp_path / f"point-robot-quick.h5.tmp-{alive}"
    for f in (*stale, live):
        f.write_text("x")
    _remove_stale_temporaries(path)
    assert not any(f.exists() for f in stale) and live.exists()


def test_flipped_bits_in_metadata_are_refused_quickly(tmp_path):
    """Files are written in HDF5's newest format, whose metadata carries checksums: a flipped bit in the
    first 12 KB is refused with a DataError (or is harmless), never read as another value, never a hang."""
    from tcmrl.errors import DataError

    path = collect("point-robot", "quick", out_dir=str(tmp_path), progress=False, n_traj=1)
    raw = open(path, "rb").read()
    rng = np.random.default_rng(0)
    outcomes = {"refused": 0, "same": 0}
    for _ in range(40):
        b = bytearray(raw)
        b[int(rng.integers(min(len(raw), 12000)))] ^= 1 << int(rng.integers(8))
        p = str(tmp_path / "flip.h5")
        open(p, "wb").write(b)
        pid = os.fork()
        if pid == 0:  # a child: a hang in HDF5's C code cannot be interrupted in-process
            try:
                ds = load(p)
                ok = ds.trajectories["observations"].shape[0] > 0
                os._exit(0 if ok else 4)
            except DataError:
                os._exit(2)
            except BaseException:
                os._exit(3)
        t0 = time.time()
        while time.time() - t0 < 20:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            time.sleep(0.02)
        else:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            pytest.fail("load() hung on a flipped bit")
        code = os.waitstatus_to_exitcode(status)
        assert code in (0, 2), code  # 3: an exception other than DataError
        outcomes["refused" if code == 2 else "same"] += 1
    assert outcomes["refused"] > 10


def test_a_collection_that_made_nothing_does_not_block_the_corrected_command(tmp_path):
    from tcmrl.data.collect import _claim_parts_dir

    parts = tmp_path / ".point-robot-quick.parts"
    parts.mkdir()
    _claim_parts_dir(str(parts), make_config("point-robot", "quick", n_traj=2))  # then it crashed at once
    _claim_parts_dir(str(parts), make_config("point-robot", "quick", n_traj=3))  # the corrected command
    assert '"n_traj": 3' in (parts / "config.json").read_text()
    (parts / "chunk000.state.pt").write_bytes(b"x")  # once something exists, another config is refused
    with pytest.raises(ConfigError, match="different config"):
        _claim_parts_dir(str(parts), make_config("point-robot", "quick", n_traj=4))



def test_a_waiting_collector_takes_over_a_chunk_or_the_file_another_process_made(tmp_path, monkeypatch, unsharded):
    """``collect(wait=True)`` (``tcmrl collect --wait``, which scripts/make_datasets.sh uses): a second lane that
    needs the file another lane is collecting waits for that chunk instead of failing, then collects what is left
    (the file is an unsharded run's); if the other process wrote the whole file meanwhile, it returns that file and
    collects nothing."""
    import importlib
    import threading

    from tcmrl.files import RunLock

    collect_mod = importlib.import_module("tcmrl.data.collect")  # the module (tcmrl.data.collect is the function)

    def waiting(out):
        got = {}
        t = threading.Thread(target=lambda: got.update(path=collect("point-robot", "quick", out_dir=out,
                                                                     progress=False, wait=True, **SHARDED)))
        t.start()
        time.sleep(1.0)
        assert t.is_alive() and not got  # waiting, not refused
        return t, got

    for case in ("takes over", "finds the file"):
        out = str(tmp_path / case.replace(" ", "-"))
        collect("point-robot", "quick", out_dir=out, progress=False, shard=(1, 4), **SHARDED)
        parts, path = os.path.join(out, ".point-robot-quick.parts"), os.path.join(out, "point-robot-quick.h5")
        with RunLock(parts, "dataset chunk", name=".lock-chunk000"):  # another process collects chunk 0
            t, got = waiting(out)
            if case == "finds the file":  # ... and writes the whole file before it lets go
                shutil.copyfile(unsharded, path)
                monkeypatch.setattr(collect_mod, "Collector", None)  # a collection from here on would fail
        t.join(timeout=120)
        assert got["path"] == path, case
        _same_content(unsharded, path)
        if case == "takes over":
            assert not os.path.exists(parts)
