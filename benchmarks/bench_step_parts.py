"""Where a training step's time goes, each part measured in one run (2 threads unless --threads).

    python benchmarks/bench_step_parts.py [--family point-robot] [--steps 20] [--threads 2] [--json]

1. Matmul roofline: the 2048³ sgemm peak next to the step's own layer shapes (forward x @ W and the
   weight-gradient g^T @ x of a 256-wide hidden layer at several row counts: 640 = the point-robot
   context batch, 4096 = the RL batch, 16640 = the peer-equivalent context batch).
2. TCMRL's terms: step time of FOCAL and of TCMRL with terms switched off (all trainers in one
   process, timed in alternating blocks, fastest block of each), so each term's cost is a difference.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from tcmrl.bench import alternating_step_times, sgemm_peak


def _best(fn, reps: int = 20, trials: int = 5) -> float:
    fn()
    best = float("inf")
    for _ in range(trials):
        t = time.perf_counter()
        for _ in range(reps):
            fn()
        best = min(best, (time.perf_counter() - t) / reps)
    return best


def matmul_shapes(rows=(640, 4096, 16640), width: int = 256) -> dict:
    out = {"sgemm_2048": sgemm_peak(torch.get_num_threads())}
    for m in rows:
        x, w, g = torch.randn(m, width), torch.randn(width, width), torch.randn(m, width)
        flops = 2 * m * width * width
        out[f"fwd_{m}"] = flops / _best(lambda: torch.mm(x, w))
        out[f"wgrad_{m}"] = flops / _best(lambda: torch.mm(g.t(), x))
    return out


TERMS = {"focal": ("focal", {}), "tcmrl": ("tcmrl", {}), "tcmrl without L_Cm": ("tcmrl", {"w_cm": 0.0}),
         "tcmrl without L_Cycl": ("tcmrl", {"w_cycl": 0.0}),
         "tcmrl, estimators only (no L_Cm, no L_Cycl)": ("tcmrl", {"w_cm": 0.0, "w_cycl": 0.0})}


def term_costs(family: str, steps: int, rounds: int = 3) -> dict:
    return alternating_step_times(family, TERMS, steps, rounds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--family", default="point-robot")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    res = {"threads": args.threads, "matmul_flops": matmul_shapes(), "step_s": term_costs(args.family, args.steps)}
    if args.json:
        print(json.dumps(res, indent=1))
        return
    mm = res["matmul_flops"]
    peak = mm.pop("sgemm_2048")
    print(f"sgemm 2048^3: {peak / 1e9:.1f} GFLOP/s")
    for k, v in mm.items():
        kind, m = k.split("_")
        shape = f"{m}x256 @ 256x256" if kind == "fwd" else f"256x{m} @ {m}x256"
        print(f"  {shape:22s} {v / 1e9:6.1f} GFLOP/s ({100 * v / peak:.0f}% of the 2048^3 peak)")
    base = res["step_s"]["focal"]
    print(f"{args.family} step time ({args.threads} threads, fastest block of {args.steps} steps):")
    for k, v in res["step_s"].items():
        print(f"  {k:45s} {1e3 * v:7.1f} ms  ({100 * (v / base - 1):+.1f}% over FOCAL)")


if __name__ == "__main__":
    main()
