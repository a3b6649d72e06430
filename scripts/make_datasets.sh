#!/usr/bin/env bash
# Produce the datasets reported in docs/results.md (resumable: rerun after an interruption).
# Usage: bash scripts/make_datasets.sh [OUT_DIR]   -- logs go to logs/collect-<family>-<profile>.log
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-datasets}
mkdir -p logs "$OUT"
# One BLAS/OpenMP thread: leaves the second core free (two processes with 2 threads each thrash).
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
run() {  # family profile
  local log="logs/collect-$1-$2.log"
  echo "== $(date -u +%FT%TZ) start $1/$2" >> "$log"
  /usr/bin/time -f "== wall %e s, max RSS %M KB" .venv/bin/tcmrl collect --family "$1" --profile "$2" \
      --out "$OUT" >> "$log" 2>&1
}
run point-robot paper
run sparse-point-robot paper
run point-robot-wind paper
run cheetah-vel fast
