"""Does a context-only probe (``--set backbone=context_only``) replay the context learning of a full run?

Compares the two runs' ``metrics.jsonl`` at every step both logged, on every key both have (the context terms,
``ctx_dist_*``; timings are left out): a bit-identical replay logs the same float64 means. Prints the last step
through which they agree exactly and, where they part, the first step and key with both values. Exit 0 when
every shared step agrees, 1 otherwise; a missing or unreadable file is one line, exit 2.

    python scripts/same_contexts.py evidence/v2/ant-goal/tcmrl-full/seed0 runs/probe/ant-goal/tcmrl-ctx/seed0
"""

import json
import os
import sys

from tcmrl.cli import _Parser
from tcmrl.errors import TcmrlError

SKIP = {"step", "steps_per_s", "time"}


def read(run: str) -> dict[int, dict]:
    path = os.path.join(run, "metrics.jsonl")
    try:
        with open(path) as fh:
            rows = [json.loads(line) for line in fh if line.strip()]
    except (OSError, ValueError) as e:
        raise TcmrlError(f"{path}: cannot read ({type(e).__name__}: {e})") from None
    return {int(r["step"]): r for r in rows if "loss_context" in r}  # (evaluation rows hold no terms)


def main() -> int:
    p = _Parser(prog=os.path.basename(__file__))  # the CLI's: usage errors are one line, exit 2
    p.add_argument("full")
    p.add_argument("probe")
    a = p.parse_args()
    try:
        full, probe = read(a.full), read(a.probe)
    except TcmrlError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    steps = sorted(set(full) & set(probe))
    if not steps:
        print(f"error: {a.full} and {a.probe} share no logged step", file=sys.stderr)
        return 2
    last = None
    for s in steps:
        keys = sorted((set(full[s]) & set(probe[s])) - SKIP)
        bad = [k for k in keys if full[s][k] != probe[s][k]]
        if bad:
            k = bad[0]
            print(f"identical through step {last} ({len(keys)} keys); at step {s} {len(bad)} differ, first {k}: "
                  f"{full[s][k]!r} (full) vs {probe[s][k]!r} (probe)")
            return 1
        last = s
    print(f"identical at all {len(steps)} shared logged steps ({steps[0]}-{last}; "
          f"{len(keys)} keys: {', '.join(keys)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
