#!/usr/bin/env bash
# Copy the small, result-bearing files of every evaluated run under RUNS_DIR into evidence/ (committed), so
# that `tcmrl report evidence/...` and docs/results.md's numbers outlive the machine: runs/ and datasets/ are
# git-ignored, and in session 8 a machine restart took every run of sessions 4-7 with it.
# Kept: config.json, split.json, run.json, train_summary.json, metrics.csv/.jsonl, eval/, eval-*/, landscape/
# (what `tcmrl report` and the curves read). Left out: checkpoint.pt, tb/, wandb/, .lock (large or local).
# Usage: bash scripts/archive_runs.sh [RUNS_DIR=runs/v2] [EVIDENCE_DIR=evidence]   (idempotent; a relative
# RUNS_DIR is taken from the checkout's root)
set -euo pipefail
cd "$(dirname "$0")/.."
src=${1:-runs/v2}
src=${src%/}
dst=${2:-evidence}
[ -d "$src" ] || { echo "archive_runs: no run directory $src" >&2; exit 2; }
mkdir -p "$dst" 2>/dev/null && [ -w "$dst" ] || { echo "archive_runs: cannot write to $dst" >&2; exit 2; }
n=0
while IFS= read -r res; do
  run=$(dirname "$(dirname "$res")")
  out="$dst/$(basename "$src")/${run#"$src"/}"  # runs/v2/F/M/seedK -> evidence/v2/F/M/seedK
  mkdir -p "$out"
  for f in config.json split.json run.json train_summary.json metrics.csv metrics.jsonl; do
    [ -f "$run/$f" ] && cp -p "$run/$f" "$out/$f.tmp.$$" && mv "$out/$f.tmp.$$" "$out/$f"
  done
  for d in "$run"/eval "$run"/eval-* "$run"/landscape; do  # eval-V/: a test-time variant's meta-test
    [ -d "$d" ] && mkdir -p "$out/${d##*/}" && cp -pr "$d/." "$out/${d##*/}/"
  done
  n=$((n + 1))
done < <(find "$src" -path '*/eval/results.json' | sort)
echo "archive_runs: $n evaluated run(s) of $src in $dst"
