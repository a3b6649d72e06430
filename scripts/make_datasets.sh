#!/usr/bin/env bash
# Produce the datasets reported in docs/results.md (resumable: rerun after an interruption).
# Usage: [FAMILIES="f1 f2"] bash scripts/make_datasets.sh [OUT_DIR]   -- logs: logs/collect-<family>-<profile>.log
# (wall time and peak RSS of each call are appended to its log by /usr/bin/time)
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
      --out "$OUT" --quiet >> "$log" 2>&1
}
# Each family is one resumable call; pass family names to make only those (default: all, in this order).
ALL="point-robot sparse-point-robot sparse-point-robot-pearl point-robot-wind cheetah-vel hopper-rand-params
     walker-rand-params ant-goal humanoid-dir"
for fam in ${FAMILIES:-$ALL}; do
  case $fam in
    *point-robot*) run "$fam" paper ;;
    *) run "$fam" fast ;;
  esac
done
