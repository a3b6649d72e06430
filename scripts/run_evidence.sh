#!/usr/bin/env bash
# The evidence runs of docs/results.md, as resumable sweeps (rerun to continue after an interruption).
# Two lanes run side by side, one core each:  bash scripts/run_evidence.sh A  and  ... B
# Lane C: the same point-robot / cheetah runs with matmul_precision=bf16 (parity with the float32 runs).
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
mkdir -p logs
lane=${1:-A}
case "$lane" in
  A) grids="point-robot-tcmrl point-robot-ablations cheetah-vel" ;;
  B) grids="point-robot-focal sparse-wind" ;;
  C) grids="point-robot-bf16 cheetah-vel-bf16" ;;
  *) echo "lane must be A, B or C" >&2; exit 2 ;;
esac
for g in $grids; do
  echo "== $(date -u +%FT%TZ) sweep $g" >> "logs/evidence-$lane.log"
  .venv/bin/tcmrl sweep "grids/$g.json" --workers 1 >> "logs/evidence-$lane.log" 2>&1
done
