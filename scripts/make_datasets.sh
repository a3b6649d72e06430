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
run() {  # family profile [out-dir [--set K=V ...]]
  local fam=$1 prof=$2 out=${3:-$OUT} log="logs/collect-$1-$2${3:+-${3##*/}}.log"
  shift $(( $# < 3 ? $# : 3 ))
  echo "== $(date -u +%FT%TZ) start $fam/$prof" >> "$log"
  /usr/bin/time -f "== wall %e s, max RSS %M KB" .venv/bin/tcmrl collect --family "$fam" --profile "$prof" \
      --out "$out" --quiet --wait "$@" >> "$log" 2>&1  # --wait: another lane making this file is waited for
}
# Each family is one resumable call; pass family names to make only those (default: all, in this order).
ALL="point-robot sparse-point-robot sparse-point-robot-pearl point-robot-wind cheetah-vel hopper-rand-params
     walker-rand-params ant-goal humanoid-dir"
# Not in the default list: cheetah-vel-n50-12-15k, the fast schedule's behaviour checkpoints 12k and 15k with the
# paper's 50 trajectories per checkpoint and task (Appendix H.1; fast keeps 10), in OUT/n50-12-15k/ (session 19);
# cheetah-vel-n90, the fast schedule with 90 trajectories per checkpoint and task: the paper's 900 per task (18
# checkpoints x 50), in OUT/n90/ (session 20); humanoid-dir-pearl, Humanoid-Dir with the reference code's progress
# weight (5x ours; docs/families.md), the fast profile (session 35).
for fam in ${FAMILIES:-$ALL}; do
  case $fam in
    cheetah-vel-n50-12-15k) run cheetah-vel fast "$OUT/n50-12-15k" --set n_traj=50 --set total_steps=15000 \
        --set keep_from=12000 --set keep_to=15000 ;;
    cheetah-vel-n90) run cheetah-vel fast "$OUT/n90" --set n_traj=90 ;;
    *point-robot*) run "$fam" paper ;;
    *) run "$fam" fast ;;
  esac
done
