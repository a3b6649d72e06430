#!/usr/bin/env bash
# Keep the runs still training across a machine restart: copy what a resume needs (checkpoint.pt, config.json,
# split.json, run.json, metrics.jsonl/.csv) of every run under RUNS_DIR that has a checkpoint but no final
# meta-test into evidence/inflight/ (committed), and drop the copy of a run that has finished (its results are
# in evidence/ by scripts/archive_runs.sh). runs/ and datasets/ are git-ignored and a restart removes them: in
# session 12 one took the Hopper and Walker runs of session 11 (4.4k and 0.8k steps) with it.
# On a fresh machine: remake the datasets (same command, same seed: the same content, which a resume checks by
# fingerprint), then `cp -rn evidence/inflight/v2 runs/` and start the lanes: the runs go on from these
# checkpoints, bit for bit. TensorBoard files are not kept (metrics.jsonl/.csv hold the same scalars).
# KEEP_FINISHED=1 keeps a finished run's copy too (its last checkpoint, ~16 MB on MuJoCo, committed once): a grid
# with more steps then extends it (`steps` may differ on resume) instead of training from step 0, which is what the
# seed-1 cheetah 10k runs, dropped, cost the 40k plan (2 x 12.6 h). Default 0: a finished run is dropped.
# Usage: bash scripts/keep_inflight.sh [RUNS_DIR=runs/v2] [EVIDENCE_DIR=evidence]   (idempotent)
set -euo pipefail
cd "$(dirname "$0")/.."
src=${1:-runs/v2}
src=${src%/}
dst="${2:-evidence}/inflight/$(basename "$src")"
[ -d "$src" ] || { echo "keep_inflight: no run directory $src" >&2; exit 2; }
mkdir -p "$dst" 2>/dev/null && [ -w "$dst" ] || { echo "keep_inflight: cannot write to $dst" >&2; exit 2; }
keep_finished=${KEEP_FINISHED:-0}
[[ $keep_finished =~ ^[01]$ ]] || { echo "keep_inflight: KEEP_FINISHED must be 0 or 1, got '$keep_finished'" >&2; exit 2; }
kept=0 dropped=0 finished=0
while IFS= read -r ck; do
  run=$(dirname "$ck")
  out="$dst/${run#"$src"/}"
  if python3 -c 'import json, sys; r, c = (json.load(open(f)) for f in sys.argv[1:]); sys.exit(r["step"] < c["steps"])' \
      "$run/eval/results.json" "$run/config.json" 2>/dev/null; then  # finished: meta-tested at its full steps
    if [ "$keep_finished" = 0 ]; then
      [ -d "$out" ] && rm -r "$out" && dropped=$((dropped + 1))
      continue
    fi
    finished=$((finished + 1))
  else
    kept=$((kept + 1))
  fi
  mkdir -p "$out"
  # the checkpoint first: metrics written after it are dropped on resume (and a torn last line too)
  for f in checkpoint.pt config.json split.json run.json metrics.jsonl metrics.csv; do
    [ -f "$run/$f" ] && cp -p "$run/$f" "$out/$f.tmp.$$" && mv "$out/$f.tmp.$$" "$out/$f"
  done
done < <(find "$src" -name checkpoint.pt | sort)
# a copy whose run has gone from RUNS_DIR (or finished on another machine) is left alone: it is the only one
msg="keep_inflight: $kept run(s) in training copied to $dst, $dropped finished one(s) dropped"
[ "$keep_finished" = 1 ] && msg="$msg, $finished finished one(s) kept (KEEP_FINISHED=1)"
echo "$msg"
