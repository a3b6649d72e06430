"""Per-window summary of a run's context metrics (read-only): the table of docs/results.md's probes.

For each window of ``--every`` steps of RUN/metrics.jsonl (each logged row a ``log_every``-step mean): the largest
L_Cm (Eq. 9's value: ``L_Cm_eq9`` where a bounded ``cm_form`` logged it, else ``L_Cm``), the rows with L_Cm above
``--burst``, the saturated tanh units (largest row and the window's last), the inter-task context distance at the
window's end and the encoder's gradient norm (mean and largest row). A markdown table per run.

    python scripts/window_table.py runs/probe/ant-goal/tcmrl-ctx-huber/seed0 [RUN ...] [--every 1000] [--burst 5]
"""

import json
import os
import sys

import numpy as np

from tcmrl.cli import POSITIVE, _Parser
from tcmrl.errors import TcmrlError

COLUMNS = ("steps", "L_Cm max", "rows with L_Cm > {burst}", "saturated units max / at the end",
           "inter-task distance at the end", "enc_grad_norm mean / max")


def read_rows(run: str) -> list[dict]:
    path = os.path.join(run, "metrics.jsonl")
    if not os.path.isfile(path):
        raise TcmrlError(f"{path}: no such file (is {run} a run directory?)")
    rows = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                raise TcmrlError(f"{path}: line {n} is not JSON") from None
    rows = [r for r in rows if "L_Cm" in r]
    if not rows:
        raise TcmrlError(f"{path}: no row logs L_Cm (not a TCMRL run?)")
    return rows


def window_rows(rows: list[dict], every: int, burst: float) -> list[list[str]]:
    """One row of cells per window (first step .. last step) that holds logged rows."""
    key = "L_Cm_eq9" if "L_Cm_eq9" in rows[0] else "L_Cm"
    out = []
    for lo in range(0, int(rows[-1]["step"]), every):
        w = [r for r in rows if lo < r["step"] <= lo + every]
        if not w:
            continue
        cm = [r[key] for r in w]
        sat = [r.get("ctx_saturated_dims", np.nan) for r in w]
        g = [r.get("enc_grad_norm", np.nan) for r in w]
        out.append([f"{lo + 1:,}-{lo + every:,}", f"{max(cm):.2f}", str(sum(v > burst for v in cm)),
                    f"{max(sat):.2f} / {sat[-1]:.2f}", f"{w[-1].get('ctx_dist_inter', np.nan):.3f}",
                    f"{np.mean(g):.1f} / {max(g):.1f}"])
    return out


def main() -> None:
    p = _Parser(prog=os.path.basename(__file__))  # the CLI's: usage errors are one line, exit 2
    p.add_argument("runs", nargs="+")
    p.add_argument("--every", type=POSITIVE, default=1000)
    p.add_argument("--burst", type=float, default=5.0)
    a = p.parse_args()
    for run in a.runs:
        rows = read_rows(run)
        print(f"\n{run} ({'L_Cm_eq9' if 'L_Cm_eq9' in rows[0] else 'L_Cm'}):\n")
        print("| " + " | ".join(c.format(burst=a.burst) for c in COLUMNS) + " |")
        print("|" + "---|" * len(COLUMNS))
        for cells in window_rows(rows, a.every, a.burst):
            print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    try:
        main()
    except TcmrlError as e:
        print(f"{os.path.basename(__file__)}: error: {e}", file=sys.stderr)
        sys.exit(2)
