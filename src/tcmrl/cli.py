"""The ``tcmrl`` command line. Every subcommand has ``--help``; bad input prints one line, exit 2."""

from __future__ import annotations

import argparse
import sys
import time

from tcmrl.errors import TcmrlError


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


def _parse_overrides(items: list[str] | None) -> dict:
    """``--set key=value`` pairs; values parsed as JSON where possible (numbers, true/false)."""
    import json

    out = {}
    for item in items or []:
        if "=" not in item:
            raise TcmrlError(f"--set expects key=value, got '{item}'")
        k, v = item.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def cmd_collect(args) -> int:
    from tcmrl.data import collect, load
    from tcmrl.data.info import format_summary, summary

    t0 = time.time()
    path = collect(args.family, args.profile, out_dir=args.out, progress=not args.quiet,
                   **_parse_overrides(args.set))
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tcmrl", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=_version())
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    e = sub.add_parser("envs", help="list the task families with their sizes and measured speed")
    e.add_argument("--family", action="append", help="only this family (repeatable)")
    e.add_argument("--seed", type=int, default=0, help="task seed (default 0)")
    e.add_argument("--seconds", type=float, default=0.5, help="time spent measuring each speed")
    e.set_defaults(func=cmd_envs)

    c = sub.add_parser("collect", help="generate an offline dataset (behaviour SAC + rollouts); resumable")
    c.add_argument("--family", required=True)
    c.add_argument("--profile", default=None, help="paper | fast | quick (default: paper for point "
                   "robots, fast for MuJoCo)")
    c.add_argument("--out", default="datasets", help="output directory (default: datasets)")
    c.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a CollectConfig field")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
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
    dm.add_argument("--task", type=int, action="append", help="only this task id (repeatable)")
    d.set_defaults(func=cmd_data)

    for register in _LATER_COMMANDS:
        register(sub)
    return p


def _version() -> str:
    from tcmrl import __version__

    return f"tcmrl {__version__}"


# Subcommands defined in their own modules add themselves here (collect, data, train, ...).
_LATER_COMMANDS: list = []


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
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
