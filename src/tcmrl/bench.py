"""``tcmrl bench train`` / ``tcmrl bench eval``: speed and memory, measured in one run.

bench train: for each requested config, in a fresh subprocess (so peak memory is its own), time
gradient steps and report steps/s, peak RSS, the FLOPs of one step (counted by
``torch.utils.flop_counter`` from the matmul shapes, forward and backward) and the achieved FLOP/s,
next to a torch sgemm peak (2048³ float32, the best of one measured right before the subprocess
starts and one in it right after the timed steps), with the same thread count. Configs ending in
``-bf16`` run their float32 matmuls on the CPU's bf16 units (``matmul_precision``); for them the
gemm peak at that precision is printed too.

bench overhead: TCMRL's step time over FOCAL's, both in one process, in alternating blocks.

bench eval: meta-test all test tasks as one batch versus a per-task sequential loop (the same code
with one task per call), both measured here.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import torch

from tcmrl.methods import FLAGSHIP, METHODS, REFERENCE

CACHE = os.environ.get("TCMRL_BENCH_DATA", os.path.join(os.path.expanduser("~"), ".cache", "tcmrl", "bench"))


def bench_data(family: str, data: str | None) -> str:
    """The given dataset, or the family's quick dataset cached under a key of its exact config."""
    import dataclasses
    import hashlib

    from tcmrl.data import collect, make_config

    if data:
        return data
    key = hashlib.sha256(json.dumps(dataclasses.asdict(make_config(family, "quick")), sort_keys=True).encode())
    return collect(family, "quick", out_dir=os.path.join(CACHE, key.hexdigest()[:12]), progress=False)


def synchronize(device) -> None:
    """Wait for the device's queued work (CUDA runs asynchronously: a timer must not stop before it)."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def sgemm_peak(threads: int, n: int = 2048, reps: int = 5, trials: int = 5, shape: tuple | None = None,
               device: str = "cpu") -> float:
    """Best of ``trials`` timings of ``reps`` float32 matmuls: n x n by default (the machine's practical
    peak), or ``shape`` = (m, k, n) for one layer's (m, k) @ (k, n); on ``device``."""
    torch.set_num_threads(threads)
    m, k, n = shape or (n, n, n)
    a, b = torch.randn(m, k, device=device), torch.randn(k, n, device=device)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(trials):
        synchronize(device)
        t = time.perf_counter()
        for _ in range(reps):
            torch.mm(a, b)
        synchronize(device)
        best = min(best, time.perf_counter() - t)
    return 2 * m * k * n * reps / best


# The hidden-layer matmul of the RL batch at the default config (16 tasks x 256 transitions, width 256):
# the shape most of a step's FLOPs run in, timed alone, as a roofline for the whole step.
LAYER_SHAPE = (4096, 256, 256)


def _worker(spec: dict) -> dict:
    """Runs inside the subprocess: build a trainer from ``spec`` and time it."""
    import tempfile

    from torch.utils.flop_counter import FlopCounterMode

    from tcmrl.config import make_train_config
    from tcmrl.train import Trainer, peak_rss_gib

    # The sgemm peak after the timed steps; bench_train takes another right before this subprocess
    # starts and uses the best of both: this machine's speed drifts by tens of percent over minutes (other
    # tenants), so one peak per run misstates the share. None is taken here before the steps: the 2048^2
    # buffers would stay in this process's heap and add ~30 MB to the training's peak RSS (measured).
    cfg = make_train_config(spec["family"], spec["method"], preset=spec.get("preset", ""), data=spec["data"],
                            eval_every=0, device=spec.get("device", "cpu"), **spec.get("overrides", {}))
    with tempfile.TemporaryDirectory() as d:
        tr = Trainer(cfg, d)
        dev = tr.device
        for _ in range(spec["warmup"]):
            tr.train_step(sync=False)
        n = spec["steps"]
        synchronize(dev)
        t = time.perf_counter()
        for _ in range(n):
            tr.train_step(sync=False)  # as Trainer.fit steps: logs stay on the device
        synchronize(dev)
        dt = time.perf_counter() - t
        # peak RSS of the training itself, read before the FLOP counter (which keeps its own records) runs
        rss = peak_rss_gib()
        gpu = torch.cuda.max_memory_allocated(dev) / 2 ** 30 if dev.type == "cuda" else None
        peak = sgemm_peak(spec["threads"], device=dev)
        with FlopCounterMode(display=False) as fc:
            tr.train_step()
        flops = fc.get_total_flops()
    out = {"steps_per_s": n / dt, "flops_per_step": flops, "achieved_flops": flops * n / dt, "peak_rss_gib": rss,
           "sgemm_peak_flops": peak, "device": str(dev)}
    if gpu is not None:
        out["peak_gpu_memory_gib"] = gpu
        out["gpu"] = torch.cuda.get_device_name(dev)
    if cfg.matmul_precision != "ieee":  # the peak of the matmuls as this config runs them, too
        from tcmrl.nets import matmul_precision

        with matmul_precision(cfg.matmul_precision):
            out["gemm_peak_flops_at_precision"] = sgemm_peak(spec["threads"], device=dev)
    return out


def shape_dataset(family: str, trajectories_per_task: int = 2, seed: int = 0):
    """A dataset of ``family``'s shapes (tasks, split, horizon, observation and action sizes) holding random
    numbers: ``trajectories_per_task`` full-horizon trajectories per task. A training step's FLOPs depend on
    the shapes alone, so ``step_flops`` counts them on this for a family whose data is not made yet."""
    import numpy as np

    from tcmrl.data import storage
    from tcmrl.envs import get_family

    fam = get_family(family)
    rng = np.random.default_rng(seed)
    n, h = fam.n_tasks * trajectories_per_task, fam.horizon
    tr = {"observations": rng.standard_normal((n, h, fam.obs_dim), np.float32),
          "next_observations": rng.standard_normal((n, h, fam.obs_dim), np.float32),
          "actions": rng.uniform(-1, 1, (n, h, fam.act_dim)).astype(np.float32),
          "rewards": rng.standard_normal((n, h), np.float32), "terminated": np.zeros((n, h), bool),
          "truncated": np.zeros((n, h), bool), "lengths": np.full(n, h, np.int64),
          "task_id": np.repeat(np.arange(fam.n_tasks, dtype=np.int64), trajectories_per_task),
          "checkpoint_id": np.zeros(n, np.int64)}
    if fam.has_dense_reward:
        tr["dense_rewards"] = rng.standard_normal((n, h), np.float32)
    return storage.Dataset(family, "shapes", fam.obs_dim, fam.act_dim, h, fam.all_task_params(),
                           np.isin(np.arange(fam.n_tasks), fam.test_tasks), tr, split=fam.split_dict())


def step_flops(cfg) -> int:
    """The FLOPs of one training step at ``cfg`` (forward and backward, ``torch.utils.flop_counter``),
    counted on ``shape_dataset`` (no data file is read; the config's data selection is dropped, as it
    changes which rows are drawn, not how many), on the CPU in float32 (a bf16 run's matmuls are the same
    FLOPs), with no evaluation."""
    import dataclasses
    import tempfile

    from torch.utils.flop_counter import FlopCounterMode

    from tcmrl.train import Trainer

    cfg = dataclasses.replace(cfg, data="", eval_every=0, device="cpu", matmul_precision="ieee",
                              data_first_checkpoint=0, data_last_checkpoint=0, data_traj_per_checkpoint=0)
    with tempfile.TemporaryDirectory() as d:
        tr = Trainer(cfg, d, dataset=shape_dataset(cfg.family))
        with FlopCounterMode(display=False) as fc:
            tr.train_step()
    return int(fc.get_total_flops())


_M, _R = FLAGSHIP, REFERENCE  # the paper's method and the baseline it is compared against (tcmrl.methods)
BENCH_CONFIGS = {
    # name: (family, method, preset, overrides); "-focal": the reference baseline
    "point-paper": ("point-robot", _M, "", {}),
    "point-paper-focal": ("point-robot", _R, "", {}),
    "point-peer-equivalent": ("point-robot", _M, "peer-equivalent", {}),
    "cheetah-paper": ("cheetah-vel", _M, "", {}),
    "cheetah-paper-focal": ("cheetah-vel", _R, "", {}),
    # glibc's mmap threshold pinned at 16 MiB (less peak RSS, slower; TrainConfig.malloc_mmap_threshold_mib)
    "point-peer-equivalent-pin16": ("point-robot", _M, "peer-equivalent", {"malloc_mmap_threshold_mib": 16}),
    # the same with float32 matmuls on the CPU's bf16 units (TrainConfig.matmul_precision, opt-in)
    "point-paper-bf16": ("point-robot", _M, "", {"matmul_precision": "bf16"}),
    "point-peer-equivalent-bf16": ("point-robot", _M, "peer-equivalent", {"matmul_precision": "bf16"}),
    "cheetah-paper-bf16": ("cheetah-vel", _M, "", {"matmul_precision": "bf16"}),
    "cheetah-paper-focal-bf16": ("cheetah-vel", _R, "", {"matmul_precision": "bf16"}),
    # the other MuJoCo families at their defaults (issue 10's grids): a family's FLOPs per step are exact
    # whatever else runs on the machine, so they time a family that has no run yet against one that has
    **{f"{short}-paper{tag}": (family, method, "", {})
       for short, family in (("hopper", "hopper-rand-params"), ("walker", "walker-rand-params"),
                             ("ant", "ant-goal"), ("humanoid", "humanoid-dir"))
       for tag, method in (("", _M), ("-focal", _R))},
}


def bench_train(names: list[str], threads: int, steps: int, warmup: int, data: dict | None = None,
                device: str = "auto") -> dict:
    """``device``: where the steps run (``tcmrl.device``); the sgemm peaks are measured there too."""
    from tcmrl.device import resolve_device

    dev = str(resolve_device(device, "--device"))
    res = {"threads": threads, "device": dev, "sgemm_peak_flops": sgemm_peak(threads, device=dev),
           "layer_sgemm_flops": sgemm_peak(threads, reps=20, shape=LAYER_SHAPE, device=dev), "configs": {}}
    for name in names:
        family, method, preset, overrides = BENCH_CONFIGS[name]
        spec = {"family": family, "method": method, "preset": preset, "overrides": overrides, "threads": threads,
                "steps": steps, "warmup": warmup, "data": bench_data(family, (data or {}).get(family)), "device": dev}
        before = sgemm_peak(threads, device=dev)
        out = subprocess.run([sys.executable, "-m", "tcmrl.bench", "_worker", json.dumps(spec)], check=True,
                             capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": str(threads)})
        r = json.loads(out.stdout.strip().splitlines()[-1])
        r["sgemm_peak_flops"] = max(before, r["sgemm_peak_flops"])
        r["fraction_of_sgemm_peak"] = r["achieved_flops"] / r["sgemm_peak_flops"]
        res["configs"][name] = r
    return res


def alternating_step_times(family: str, trainers: dict[str, tuple[str, dict]], steps: int, rounds: int,
                           data: str | None = None, device: str = "cpu") -> dict[str, float]:
    """Seconds per step of each named (method, config overrides), all trainers in one process and timed
    in alternating blocks of ``steps`` steps, so that drift of the machine's speed hits all alike; the
    fastest block of each."""
    import tempfile

    from tcmrl.config import make_train_config
    from tcmrl.train import Trainer

    path = bench_data(family, data)
    best: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as d:
        trs = {name: Trainer(make_train_config(family, m, data=path, eval_every=0, device=device, **over),
                             os.path.join(d, str(i)))
               for i, (name, (m, over)) in enumerate(trainers.items())}
        for tr in trs.values():
            for _ in range(3):
                tr.train_step(sync=False)
        for _ in range(rounds):
            for name, tr in trs.items():
                synchronize(tr.device)
                t = time.perf_counter()
                for _ in range(steps):
                    tr.train_step(sync=False)
                synchronize(tr.device)
                best[name] = min(best.get(name, float("inf")), (time.perf_counter() - t) / steps)
    return best


def bench_overhead(family: str, threads: int, steps: int, rounds: int = 5, data: str | None = None,
                   precision: str = "ieee", device: str = "auto") -> dict:
    """The flagship's step time over the reference baseline's at the same config (``alternating_step_times``)."""
    from tcmrl.device import resolve_device

    torch.set_num_threads(threads)
    device = str(resolve_device(device, "--device"))
    over = {"matmul_precision": precision}
    best = alternating_step_times(family, {_M: (_M, over), _R: (_R, over)}, steps, rounds, data, device)
    return {"family": family, "threads": threads, "matmul_precision": precision, "step_s": best,
            "methods": [_M, _R], "overhead": best[_M] / best[_R] - 1, "device": device}


def format_overhead(res: dict) -> str:
    b, (m, r) = res["step_s"], res["methods"]
    pm, pr = METHODS[m].paper_name, METHODS[r].paper_name
    return (f"{res['family']} ({res['matmul_precision']} matmuls): {pm} {1e3 * b[m]:.1f} ms/step, "
            f"{pr} {1e3 * b[r]:.1f} ms/step -> {pm} costs {100 * res['overhead']:+.1f}% over {pr}")


def bench_eval(family: str, threads: int, data: str | None = None, splits=("test", "all"),
               device: str = "auto") -> dict:
    import tempfile

    from tcmrl.config import make_train_config
    from tcmrl.evaluation import meta_test
    from tcmrl.train import Trainer

    torch.set_num_threads(threads)
    cfg = make_train_config(family, _M, data=bench_data(family, data), eval_every=0, device=device)
    with tempfile.TemporaryDirectory() as d:
        tr = Trainer(cfg, d)
    fam = tr.family
    out = {"family": family, "threads": threads, "adapt_episodes": cfg.adapt_episodes, "device": str(tr.device)}
    for split in splits:
        ids = fam.test_tasks if split == "test" else list(range(fam.n_tasks))
        t = time.perf_counter()
        meta_test(tr.agent, fam, ids, cfg.adapt_episodes, cfg.explore_steps)
        batched = time.perf_counter() - t
        t = time.perf_counter()
        for i in ids:
            meta_test(tr.agent, fam, [i], cfg.adapt_episodes, cfg.explore_steps)
        loop = time.perf_counter() - t
        out[split] = {"tasks": len(ids), "batched_s": batched, "per_task_loop_s": loop, "speedup": loop / batched}
    return out


def format_train(res: dict) -> str:
    m, k, n = LAYER_SHAPE
    where = res.get("device", "cpu")
    where = f"{res['threads']} threads" if where == "cpu" else where
    lines = [f"torch sgemm peak ({where}, 2048^3): {res['sgemm_peak_flops'] / 1e9:.1f} GFLOP/s; "
             f"one {m}x{k} @ {k}x{n} layer matmul alone: {res['layer_sgemm_flops'] / 1e9:.1f} GFLOP/s"]
    for name, r in res["configs"].items():
        at_prec = ""
        if "gemm_peak_flops_at_precision" in r:
            p = r["gemm_peak_flops_at_precision"]
            at_prec = f"; {100 * r['achieved_flops'] / p:.0f}% of the bf16-input gemm peak {p / 1e9:.0f}"
        gpu = f"  peak GPU memory {r['peak_gpu_memory_gib']:.2f} GiB" if "peak_gpu_memory_gib" in r else ""
        lines.append(f"{name:24s} {r['steps_per_s']:6.2f} steps/s  peak RSS {r['peak_rss_gib']:.2f} GiB{gpu}  "
                     f"{r['flops_per_step'] / 1e9:7.2f} GFLOP/step  {r['achieved_flops'] / 1e9:6.1f} GFLOP/s "
                     f"({100 * r['fraction_of_sgemm_peak']:.0f}% of the sgemm peak {r['sgemm_peak_flops'] / 1e9:.0f} "
                     f"measured around it{at_prec})")
    return "\n".join(lines)


def format_eval(res: dict) -> str:
    lines = []
    for split in ("test", "all"):
        if split in res:
            r = res[split]
            lines.append(f"{res['family']} meta-test, {r['tasks']} tasks ({split}): one batch {r['batched_s']:.2f} s, "
                         f"per-task loop {r['per_task_loop_s']:.2f} s -> {r['speedup']:.1f}x")
    return "\n".join(lines)


if __name__ == "__main__" and len(sys.argv) > 2 and sys.argv[1] == "_worker":
    print(json.dumps(_worker(json.loads(sys.argv[2]))))
