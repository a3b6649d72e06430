#!/usr/bin/env bash
# The evidence runs of docs/results.md, as resumable sweeps (rerun to continue after an interruption).
# Two lanes run side by side, one core each:  bash scripts/run_evidence.sh A  and  ... B
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
mkdir -p logs
lane=${1:-A}
if [ "$lane" = A ]; then grids="point-robot-tcmrl point-robot-ablations cheetah-vel"; else grids="point-robot-focal sparse-wind"; fi
for g in $grids; do
  echo "== $(date -u +%FT%TZ) sweep $g" >> "logs/evidence-$lane.log"
  .venv/bin/tcmrl sweep "grids/$g.json" --workers 1 >> "logs/evidence-$lane.log" 2>&1
done
