"""Means of logged training metrics over blocks of steps, for runs side by side (a markdown table).

Each block (steps b*N+1 .. (b+1)*N, by ``--every N``) averages the logged rows of ``metrics.jsonl`` whose step
falls in it, per key; a key a run does not log is left blank. The rows of evaluations (no context terms) are
skipped. Usage errors and unreadable files are one line, exit 2.

    python scripts/metric_blocks.py evidence/v2/walker-rand-params/*-full/seed0 --keys alpha divergence_pi
"""

import math
import os
import sys

from same_contexts import read  # scripts/ is on sys.path when a script runs

from tcmrl.cli import _Parser
from tcmrl.errors import TcmrlError


def blocks(run: str, keys: list[str], every: int) -> dict[int, dict[str, float]]:
    """{last step of the block: {key: mean}} from ``run``/metrics.jsonl (its training rows, as same_contexts reads)."""
    sums: dict[int, dict[str, list[float]]] = {}
    for step, r in read(run).items():
        end = math.ceil(step / every) * every
        for k in keys:
            v = r.get(k)
            if isinstance(v, (int, float)) and math.isfinite(v):
                sums.setdefault(end, {}).setdefault(k, []).append(float(v))
    return {end: {k: sum(v) / len(v) for k, v in d.items()} for end, d in sorted(sums.items())}


def main() -> int:
    p = _Parser(prog=os.path.basename(__file__))
    p.add_argument("runs", nargs="+")
    p.add_argument("--keys", nargs="+", required=True)
    p.add_argument("--every", type=int, default=2500)
    a = p.parse_args()
    if a.every < 1:
        p.error("--every must be >= 1")
    try:
        table = {run: blocks(run, a.keys, a.every) for run in a.runs}
    except TcmrlError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cols = [(run, k) for run in a.runs for k in a.keys]
    short = {run: "/".join(run.rstrip("/").split("/")[-3:-1]) for run in a.runs}  # family/method-variant
    print("| steps | " + " | ".join(f"{short[r]} {k}" for r, k in cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for end in sorted({e for t in table.values() for e in t}):
        cells = [table[r].get(end, {}).get(k) for r, k in cols]
        print(f"| {end - a.every + 1:,}-{end:,} | " + " | ".join("" if v is None else f"{v:.4g}" for v in cells)
              + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
