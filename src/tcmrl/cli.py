"""tcmrl: context-based offline meta-RL (TCMRL, FOCAL). Each subcommand has --help; bad input: one line, exit 2."""

from __future__ import annotations

import argparse
import os
import sys
import time

from tcmrl.config import MATMUL_PRECISIONS
from tcmrl.errors import ConfigError, TcmrlError


def _measure_steps_per_s(fam, vector: bool, seconds: float = 0.5) -> float:
    """Random-action env steps per second (resetting at episode ends), timed for ~``seconds``."""
    import numpy as np

    rng = np.random.default_rng(0)
    if vector:
        env = fam.make_vector_env(fam.train_tasks)
        n = env.num_envs
    else:
        env = fam.make_env(fam.train_tasks[0])
        n = 1
    env.reset(seed=0)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a = rng.uniform(-1, 1, (n, fam.act_dim) if vector else fam.act_dim)
        _, _, term, trunc, _ = env.step(a)
        steps += n
        if not vector and (term or trunc):
            env.reset()
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def cmd_envs(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from tcmrl.envs import FAMILIES, get_family

    names = args.family or list(FAMILIES)
    table = Table(title="tcmrl task families (steps/s: random actions, this machine)")
    for col in ("family", "gym id", "obs", "act", "H", "tasks train/test", "steps/s (1 env)",
                "steps/s (vector, train tasks)", "task parameter"):
        table.add_column(col, justify="right" if col in ("obs", "act", "H") else "left")
    for name in names:
        fam = get_family(name, seed=args.seed)
        single = _measure_steps_per_s(fam, vector=False, seconds=args.seconds)
        vec = _measure_steps_per_s(fam, vector=True, seconds=args.seconds)
        table.add_row(name, fam.env_id, str(fam.obs_dim), str(fam.act_dim), str(fam.horizon),
                      f"{len(fam.train_tasks)}/{len(fam.test_tasks)}", f"{single:,.0f}", f"{vec:,.0f}",
                      fam.spec.description)
    Console(width=200).print(table)
    return 0


def _parse_overrides(items: list[str] | None, reserved: tuple[str, ...], cls=None) -> dict:
    """``--set key=value`` pairs, values kept as strings: the config parses each by its field's type
    (``tcmrl.config.coerce``), so ``use_for=False`` is a bool and ``K=abc`` a one-line error. Keys in
    ``reserved`` have their own option (``--family``, ``--data``, ...) and are refused."""
    from tcmrl.config import reject_reserved

    out = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got '{item}'")
        k, v = item.split("=", 1)
        out[k.strip()] = v
    reject_reserved(out, reserved, "--set")
    if cls is False:  # left as strings: the config parses them once it knows the method's fields
        return out
    if cls is None:
        from tcmrl.config import TrainConfig as cls
    from tcmrl.config import coerce_fields

    return coerce_fields(cls, out, "--set", text=True)


def cmd_collect(args) -> int:
    from tcmrl.data import collect, load, merge_shards
    from tcmrl.data.info import format_summary, summary

    t0 = time.time()
    from tcmrl.data import CollectConfig

    over = _parse_overrides(args.set, ("family", "profile"), CollectConfig)
    if args.merge:
        path = merge_shards(args.family, args.profile, out_dir=args.out, **over)
    else:
        shard = None
        if args.shard:
            try:
                i, n = (int(x) for x in args.shard.split("/"))
            except ValueError:
                raise ConfigError(f"--shard must be i/n (e.g. 0/4), got {args.shard!r}") from None
            shard = (i, n)
        path = collect(args.family, args.profile, out_dir=args.out, progress=not args.quiet, shard=shard,
                       backend=args.backend, workers=args.workers, wait=args.wait, **over)
        if path is None:
            print(f"shard {args.shard} of {args.family} finished ({time.time() - t0:.1f} s); when every shard "
                  f"has, write the dataset with: tcmrl collect --family {args.family} --out {args.out} --merge")
            return 0
    print(format_summary(summary(load(path))))
    print(f"wrote {path} ({time.time() - t0:.1f} s in this call)")
    return 0


def cmd_data(args) -> int:
    import json

    from tcmrl.data import load
    from tcmrl.data.info import export_minari, format_summary, summary

    ds = load(args.file, verify=not getattr(args, "no_verify", False))
    if args.data_command == "info":
        s = summary(ds)
        print(json.dumps(s, indent=1) if args.json else format_summary(s))
    elif args.data_command == "export-minari":
        ids = export_minari(ds, args.out, tasks=args.task)
        print(f"wrote {len(ids)} Minari datasets under {args.out} (e.g. {ids[0]})")
    return 0


def _variant_flags() -> dict[str, str]:
    """``--<variant>`` shortcuts for every registered method's named variants (TCMRL: --no-cm, ...)."""
    from tcmrl.methods import METHODS

    names = sorted({v for cls in METHODS.values() for v in cls.variants if v != "full"})
    return {v.replace("-", "_"): v for v in names}


def method_fields_help(method: str) -> str:
    """The fields of ``method`` with their defaults (``tcmrl train --method X --help``)."""
    import dataclasses

    from tcmrl.methods import METHODS

    cls = METHODS.get(method)
    if cls is None:
        return f"unknown method '{method}' (registered: {', '.join(sorted(METHODS))})"
    fields = ", ".join(f"{f.name}={f.default!r}" for f in dataclasses.fields(cls.Config)) or "none"
    fam = "; ".join(f"{f}: {d}" for f, d in cls.family_defaults.items()) or "none"
    return (f"method '{method}' ({cls.paper_name}): fields (set with --set KEY=VALUE) {fields}. Defaults "
            f"over the backbone's: {cls.defaults or 'none'}. Per family: {fam}. Variants: {', '.join(cls.variants)}.")


def cmd_train(args) -> int:
    from tcmrl.config import load_config, make_train_config, with_overrides
    from tcmrl.train import Trainer

    variant = args.variant
    for flag, name in _variant_flags().items():
        if getattr(args, flag):
            if variant not in ("full", name):
                raise TcmrlError(f"--{name} and --variant {variant}: choose one variant")
            variant = name
    items = _parse_overrides(args.set, ("family", "method", "preset", "variant", "data"), cls=False)
    for k in ("steps", "seed", "device"):
        if getattr(args, k) is not None:
            items[k] = str(getattr(args, k))
    if args.config:  # rerun or modify a saved run: its config, then --set (and --data, --steps, --seed)
        if args.method or args.family or args.preset or variant != "full":
            raise TcmrlError("--config: the method, family, preset and variant come from the file (start a new "
                             "run without --config to change them)")
        if args.data:
            items["data"] = args.data
        cfg = with_overrides(load_config(args.config), items, "--set", text=True)
    else:
        for k in ("family", "data"):
            if not getattr(args, k):
                raise TcmrlError(f"--{k} is required (or --config FILE of a saved run)")
        cfg = make_train_config(args.family, args.method or _default_method(), preset=args.preset or "",
                                variant=variant, data=args.data, text_overrides=items)
    if args.print_config:
        print(cfg.to_json())
        return 0
    if not args.out:
        raise TcmrlError("--out is required")
    trainer = Trainer(cfg, args.out, resume=args.resume)
    summary = trainer.fit(progress=not args.quiet)
    print(f"trained {cfg.method} on {cfg.family} ({cfg.variant}) to step {summary['step']}: "
          f"{summary['steps_per_s']:.2f} steps/s; run directory {args.out}")
    return 0


def _default_method() -> str:
    from tcmrl.methods import DEFAULT_METHOD

    return DEFAULT_METHOD


def cmd_evaluate(args) -> int:
    from tcmrl.evaluation import eval_dir_name, evaluate_run

    res = evaluate_run(args.run, seed=args.seed, offline=args.offline, data=args.data, device=args.device,
                       eval_seeds=args.eval_seeds, threads=args.threads, variant=args.variant)
    for tag, name in (("ood", "test tasks (out-of-distribution)"), ("id", "training tasks (in-distribution)")):
        r = res[tag]
        curve = ", ".join(f"{x:.2f}" for x in r["adaptation_curve"])
        extra = f"; offline-context protocol {r['offline_context_return']:.2f}" if "offline_context_return" in r else ""
        spread = ""
        if "return_per_eval_seed" in r:
            spread = " over eval seeds " + ", ".join(f"{x:.2f}" for x in r["return_per_eval_seed"])
        print(f"{name}: return {r['return']:.2f}{spread} (random policy {r['random_policy_return']:.2f}); "
              f"per-episode [{curve}]{extra}")
    print(f"wrote {os.path.join(args.run, eval_dir_name(args.variant))}/results.json and contexts.npz")
    return 0


def cmd_rollout(args) -> int:
    import numpy as np

    from tcmrl.agent import Agent, read_split
    from tcmrl.envs import get_family
    from tcmrl.evaluation import meta_test, record_gif, require_renderer
    from tcmrl.files import ensure_dir
    from tcmrl.nets import effective_matmul_precision, matmul_precision

    if args.episodes < 1:
        raise TcmrlError(f"--episodes must be >= 1, got {args.episodes}")
    agent = Agent.load(args.run, args.device)
    cfg = agent.cfg
    fam = get_family(cfg.family, **read_split(args.run, cfg))
    tasks = args.task if args.task else list(fam.test_tasks)
    for k in tasks:
        fam.task_params(k)  # an unknown task id is one clear error
    if args.gif:  # refused before the rollout, not after it
        ensure_dir(os.path.dirname(os.path.abspath(args.gif)), "--gif's folder")
        require_renderer(fam)
    with matmul_precision(effective_matmul_precision(cfg.matmul_precision, agent.device)):
        res = meta_test(agent, fam, tasks, args.episodes - 1, cfg.explore_steps, seed=args.seed)
    t_r = fam.horizon if cfg.explore_steps < 0 else cfg.explore_steps
    print(f"{cfg.method} ({cfg.variant}) on {cfg.family}, step {agent.step}: {args.episodes} episode(s) per task, "
          f"the first {t_r} steps random, the last deterministic on the adapted context (Algorithm 2)")
    for k, rets in zip(res["task_ids"], res["episode_returns"]):
        print(f"  task {int(k):3d} ({'test' if k in fam.test_tasks else 'train'}): "
              + "  ".join(f"{r:8.2f}" for r in rets))
    print(f"  mean of the last episode over {len(tasks)} task(s): {np.mean(res['final_return']):.2f}")
    if args.gif:
        import torch

        ctx = torch.as_tensor(res["adapted_context"][:1], device=agent.device)
        n = record_gif(agent, fam, tasks[0], ctx, args.gif, seed=args.seed)
        print(f"wrote {args.gif} ({n} frames, task {tasks[0]})")
    return 0


def cmd_bench(args) -> int:
    import json

    from tcmrl import bench

    threads = args.threads or os.cpu_count() or 1
    if args.bench_command == "train":
        names = args.config or ["point-paper", "point-paper-focal", "point-peer-equivalent"]
        bad = sorted(set(names) - set(bench.BENCH_CONFIGS))
        if bad:
            raise TcmrlError(f"unknown bench config(s) {bad}; choose from {sorted(bench.BENCH_CONFIGS)}")
        res = bench.bench_train(names, threads, args.steps, args.warmup, device=args.device)
        print(json.dumps(res, indent=1) if args.json else bench.format_train(res))
    elif args.bench_command == "overhead":
        res = bench.bench_overhead(args.family, threads, args.steps, args.rounds, args.data, args.matmul_precision,
                                   args.device)
        print(json.dumps(res, indent=1) if args.json else bench.format_overhead(res))
    else:
        res = bench.bench_eval(args.family, threads, args.data, device=args.device)
        print(json.dumps(res, indent=1) if args.json else bench.format_eval(res))
    return 0


def cmd_report(args) -> int:
    from tcmrl.analysis.report import report

    path = report(args.runs, args.out, tsne=not args.no_tsne)
    print(f"wrote {path}")
    return 0


def cmd_plot(args) -> int:
    from tcmrl.analysis.curves import format_midrun, plot_curves, plot_midrun
    from tcmrl.files import ensure_dir

    ensure_dir(os.path.dirname(os.path.abspath(args.out)), "--out's folder")  # before anything is read or drawn
    if args.since and not args.midrun:
        raise ConfigError("--since goes with --midrun (it picks the checkpoints that the summary line averages)")
    if args.midrun:
        for d, rows in plot_midrun(args.runs, args.out, since=args.since).items():
            print("\n".join(format_midrun(d, rows, since=args.since)) + "\n")
        print(f"wrote {args.out}")
        return 0
    summary = plot_curves(args.runs, args.out, metric=args.metric)
    for (family, method, variant), (steps, mean, _, n) in sorted(summary.items()):
        print(f"{family} {method} ({variant}), {n} seed(s): {args.metric} {mean[-1]:.2f} at step {steps[-1]}")
    print(f"wrote {args.out}")
    return 0


def cmd_sweep(args) -> int:
    from tcmrl.sweep import format_plan, load_grid, plan, sweep

    if args.plan:
        print("\n".join(format_plan(plan([load_grid(g) for g in args.grid]))))
        return 0
    if len(args.grid) > 1:
        raise ConfigError("sweep: one grid at a time (several only with --plan)")
    grid = load_grid(args.grid[0])
    runs = sweep(grid, backend=args.backend, workers=args.workers, say=print, status_every=args.status_every)
    print(f"{len(runs)} trials done; report in {grid['out']}/report/report.md" if runs else "no trial finished")
    for f in runs.failures:
        print(f"FAILED {f['run']}: {f['error']} (traceback: {f['log']})", file=sys.stderr)
    return 1 if runs.failures else 0


def cmd_quickstart(args) -> int:
    from tcmrl.quickstart import quickstart

    quickstart(args.out, seed=args.seed)
    return 0


def cmd_landscape(args) -> int:
    from tcmrl.analysis.landscape import landscape

    r = landscape(args.run, grid=args.grid, eps=args.eps, seed=args.seed, data=args.data, device=args.device)
    print(f"{r['method']} on {r['family']}: loss at centre {r['loss_center']:.4g}; sharpness({r['eps']}) "
          f"{r['sharpness']:.4g}; ring-mean dL {r['ring_mean_dL']}; in-plane Hessian condition number "
          f"{r['hessian_condition_number']:.4g}; low-loss area {r['low_loss_area_fraction']:.3f}")
    print(f"wrote {args.run}/landscape/landscape.json, .npz and .png")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse whose usage errors are one line (``tcmrl train: error: ...``) and exit 2, like every other
    refusal of the CLI."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _int_in(lo: int, hi: int | None = None):
    """An argparse type: an int in [lo, hi]."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be in [{lo}, {hi if hi is not None else '∞'}), got {v}")
        return v
    return parse


SEED = _int_in(0, 2**31 - 1)  # numpy / torch seeds; the same rule for every command
POSITIVE, NONNEG = _int_in(1), _int_in(0)


DEVICE_HELP = "auto | cpu | cuda | cuda:N: where the tensors live"


def _device(text: str) -> str:
    from tcmrl.device import DEVICE_NAME

    if not DEVICE_NAME.fullmatch(text):
        raise argparse.ArgumentTypeError(f"must be auto, cpu, cuda or cuda:N, got {text!r}")
    return text


def _float_from(lo: float, strict: bool):
    """An argparse type: a finite number > ``lo`` (``strict``) or >= ``lo``."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (v > lo if strict else v >= lo) or v == float("inf"):
            what = "a positive number" if strict and lo == 0 else f"a number {'>' if strict else '>='} {lo:g}"
            raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
        return v
    return parse


_nonneg_float, _positive_float = _float_from(0.0, False), _float_from(0.0, True)


def _method_in(argv: list[str] | None) -> str | None:
    """The value of --method in ``argv`` (so that ``train --method X --help`` describes X)."""
    argv = sys.argv[1:] if argv is None else argv
    for i, a in enumerate(argv):
        if a == "--method" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--method="):
            return a.split("=", 1)[1]
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    p = _Parser(prog="tcmrl", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=_version())
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    e = sub.add_parser("envs", help="list the task families with their sizes and measured speed")
    e.add_argument("--family", action="append", help="only this family (repeatable)")
    e.add_argument("--seed", type=SEED, default=0, help="task seed (default 0)")
    e.add_argument("--seconds", type=_positive_float, default=0.5, help="time spent measuring each speed")
    e.set_defaults(func=cmd_envs)

    c = sub.add_parser("collect", help="generate an offline dataset (behaviour SAC + rollouts); resumable")
    c.add_argument("--family", required=True)
    c.add_argument("--profile", default=None, help="paper | fast | quick (default: paper for point "
                   "robots, fast for MuJoCo)")
    c.add_argument("--out", default="datasets", help="output directory (default: datasets)")
    c.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a CollectConfig field")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.add_argument("--shard", metavar="I/N", help="only the chunks k with k %% N == I, no merge (one process or "
                   "machine per shard; chunks are --set tasks_per_chunk=... tasks)")
    c.add_argument("--merge", action="store_true", help="write the dataset from finished shards")
    c.add_argument("--backend", default="local", help="local | ray (one Ray task per chunk, then merge; "
                   "RAY_ADDRESS joins a cluster, which needs a shared file system for --out)")
    c.add_argument("--workers", type=NONNEG, default=0, help="CPUs of a new local Ray instance (0 = all)")
    c.add_argument("--wait", action="store_true", help="if another process is collecting the same file, wait "
                   "for it and take its result (default: refuse at once)")
    c.set_defaults(func=cmd_collect)

    d = sub.add_parser("data", help="inspect or export a dataset file")
    dsub = d.add_subparsers(dest="data_command", required=True, metavar="DATA_COMMAND")
    di = dsub.add_parser("info", help="summary: tasks, trajectories, returns vs the paper's Table 9")
    di.add_argument("file")
    di.add_argument("--json", action="store_true")
    di.add_argument("--no-verify", action="store_true", help="skip the checksum check")
    dm = dsub.add_parser("export-minari", help="one Minari dataset per task")
    dm.add_argument("file")
    dm.add_argument("--out", required=True, help="directory for the Minari datasets")
    dm.add_argument("--task", type=NONNEG, action="append", help="only this task id (repeatable)")
    d.set_defaults(func=cmd_data)

    from tcmrl.methods import DEFAULT_METHOD, METHODS

    method = _method_in(argv) or DEFAULT_METHOD
    t = sub.add_parser("train", help="meta-train a method on an offline dataset (resumable)",
                       epilog=method_fields_help(method))
    t.add_argument("--family")
    t.add_argument("--method", help=f"{' | '.join(sorted(METHODS))} (default {DEFAULT_METHOD}); "
                   "--method X --help lists X's fields")
    t.add_argument("--data", help="dataset file from tcmrl collect")
    t.add_argument("--out", help="run directory")
    t.add_argument("--config", help="a saved run's config.json: train it again (to --out), with --set changes")
    t.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    t.add_argument("--steps", type=POSITIVE, help="gradient steps (default: the family's paper budget)")
    t.add_argument("--seed", type=SEED)
    t.add_argument("--preset", help="peer-equivalent | quick | tiny")
    t.add_argument("--variant", default="full", help="the method's variant by name (TCMRL: no-cm, no-cycl, ...)")
    for flag, name in _variant_flags().items():
        t.add_argument(f"--{name}", dest=flag, action="store_true", help=f"--variant {name}")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a TrainConfig or method field")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    t.add_argument("--device", type=_device, help=DEVICE_HELP + " (default: the config's, auto)")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=cmd_train)

    ev = sub.add_parser("evaluate", help="meta-test a run (Algorithm 2) on test and training tasks")
    ev.add_argument("run", help="run directory")
    ev.add_argument("--seed", type=SEED, default=0)
    ev.add_argument("--eval-seeds", type=_int_in(1, 1000), metavar="K",
                    help="repeat every protocol with the seeds SEED..SEED+K-1 and report their mean "
                         "(default: the config's eval_seeds, 5)")
    ev.add_argument("--offline", action="store_true", help="also the offline-context protocol")
    ev.add_argument("--data", help="the run's dataset at another path (checked against run.json)")
    ev.add_argument("--device", type=_device, help=DEVICE_HELP + " (default: the run's)")
    ev.add_argument("--variant", metavar="V",
                    help="meta-test the (full) run as its method's test-time variant V (IDAQ: native, its own "
                         "exploration budget), into RUN/eval-V/; the report lists it as that variant")
    ev.add_argument("--threads", type=_int_in(1, 1024), metavar="N",
                    help="torch CPU threads (default: the config's torch_threads, else torch's); the test time "
                         "in results.json is measured with them and recorded beside it")
    ev.set_defaults(func=cmd_evaluate)

    ro = sub.add_parser("rollout", help="act with a trained run in chosen tasks and print each episode's return")
    ro.add_argument("run", help="run directory")
    ro.add_argument("--task", type=NONNEG, action="append", help="task id (repeatable; default: the test tasks)")
    ro.add_argument("--episodes", type=POSITIVE, default=3, help="episodes per task, the last deterministic")
    ro.add_argument("--seed", type=SEED, default=0)
    ro.add_argument("--gif", help="also write one deterministic episode of the first task as an animated GIF "
                    "(MuJoCo families; off-screen GL via MUJOCO_GL, default egl)")
    ro.add_argument("--device", type=_device, help=DEVICE_HELP + " (default: the run's)")
    ro.set_defaults(func=cmd_rollout)

    b = sub.add_parser("bench", help="speed/memory benchmarks (train step, meta-testing)")
    bsub = b.add_subparsers(dest="bench_command", required=True, metavar="BENCH_COMMAND")
    bt = bsub.add_parser("train", help="steps/s, peak memory, FLOPs/step and FLOP/s vs sgemm peak")
    bt.add_argument("--config", action="append", help="bench config name (repeatable)")
    bt.add_argument("--steps", type=POSITIVE, default=20)
    bt.add_argument("--warmup", type=NONNEG, default=3)
    bt.add_argument("--threads", type=NONNEG, default=0, help="torch threads (default: all cores)")
    bt.add_argument("--device", type=_device, default="auto", help=DEVICE_HELP + " (default auto)")
    bt.add_argument("--json", action="store_true")
    bo = bsub.add_parser("overhead", help="the flagship method's step time over the reference baseline's "
                         "(alternating blocks, one process)")
    bo.add_argument("--family", default="point-robot")
    bo.add_argument("--data", help="dataset file (default: a cached quick collection)")
    bo.add_argument("--steps", type=POSITIVE, default=20, help="steps per block")
    bo.add_argument("--rounds", type=POSITIVE, default=5)
    bo.add_argument("--threads", type=NONNEG, default=0)
    bo.add_argument("--matmul-precision", default="ieee", choices=MATMUL_PRECISIONS,
                    help="both trainers' matmul_precision (default ieee)")
    bo.add_argument("--device", type=_device, default="auto", help=DEVICE_HELP + " (default auto)")
    bo.add_argument("--json", action="store_true")
    be = bsub.add_parser("eval", help="batched meta-testing vs a per-task loop")
    be.add_argument("--family", default="point-robot")
    be.add_argument("--data", help="dataset file (default: a cached quick collection)")
    be.add_argument("--threads", type=NONNEG, default=0)
    be.add_argument("--device", type=_device, default="auto", help=DEVICE_HELP + " (default auto)")
    be.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench)

    rp = sub.add_parser("report", help="aggregate evaluated runs into the paper's tables and figures")
    rp.add_argument("runs", nargs="+", help="run directories (evaluated)")
    rp.add_argument("--out", required=True)
    rp.add_argument("--no-tsne", action="store_true")
    rp.set_defaults(func=cmd_report)

    pl = sub.add_parser("plot", help="training curves of runs (mean and band over seeds, one panel per family)")
    pl.add_argument("runs", nargs="+", help="run directories")
    pl.add_argument("--out", required=True, help="figure file (.png, .pdf, .svg)")
    pl.add_argument("--metric", default="eval/return_ood", help="a logged metric (default eval/return_ood)")
    pl.add_argument("--midrun", action="store_true", help="the arguments are folders of checkpoint meta-tests "
                    "(evidence/midrun/..., scripts/midrun_eval.sh): a table each and one panel each")
    pl.add_argument("--since", type=NONNEG, default=0, metavar="STEP", help="with --midrun: the summary line "
                    "averages the checkpoints from this step on (default: all), e.g. the last 10k of a 40k run")
    pl.set_defaults(func=cmd_plot)

    sw = sub.add_parser("sweep", help="run a grid (families x methods x variants x seeds) and report it")
    sw.add_argument("grid", nargs="+", help="grid file (JSON), see tcmrl.sweep; several only with --plan")
    sw.add_argument("--plan", action="store_true", help="run nothing: list every trial of the grids with its state "
                    "(done / running / partial at step k / not started) and the core-hours still to run")
    sw.add_argument("--backend", default="local", help="local (process pool) | ray")
    sw.add_argument("--workers", type=NONNEG, default=0, help="parallel trials (default: cores)")
    sw.add_argument("--status-every", type=_nonneg_float, default=60.0, metavar="SECONDS",
                    help="every trial's state (done/running/queued/failed, step, last metric): a live table on a "
                    "terminal, else a line every SECONDS (default 60; 0 = off)")
    sw.set_defaults(func=cmd_sweep)

    q = sub.add_parser("quickstart", help="the whole pipeline on Point-Robot in a few minutes")
    q.add_argument("--out", default="quickstart", help="output folder (default: quickstart)")
    q.add_argument("--seed", type=SEED, default=0)
    q.set_defaults(func=cmd_quickstart)

    la = sub.add_parser("landscape", help="encoder-loss landscape around a trained run (Table 7, Fig. 11)")
    la.add_argument("run")
    la.add_argument("--grid", type=_int_in(3, 201), default=21)
    la.add_argument("--eps", type=_positive_float, default=0.1)
    la.add_argument("--seed", type=SEED, default=0)
    la.add_argument("--data", help="the run's dataset at another path (checked against run.json)")
    la.add_argument("--device", type=_device, help=DEVICE_HELP + " (default: the run's)")
    la.set_defaults(func=cmd_landscape)

    for register in _LATER_COMMANDS:
        register(sub)
    return p


def _version() -> str:
    from tcmrl import __version__

    return f"tcmrl {__version__}"


_LATER_COMMANDS: list = []  # hook for plug-in subcommands: callables taking the subparsers object


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except TcmrlError as err:
        print(f"tcmrl {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tcmrl {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
