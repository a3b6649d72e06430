#!/usr/bin/env bash
# Meta-test the current checkpoint of a run that is still training, without touching the run, and keep the result
# files in evidence/midrun/ (committed): copy the run directory (its checkpoint is replaced atomically, so the copy
# holds one whole checkpoint), `tcmrl evaluate COPY --offline --threads 1` (5 evaluation seeds unless given), then
# `tcmrl report COPY --no-tsne` into the copy's report/, and archive config.json, split.json, run.json,
# metrics.csv, eval/ and report/report.md under evidence/midrun/<run without its runs/ prefix>/step-N/
# (MIDRUN_DIR overrides evidence/midrun).
# ~1 min for Half-Cheetah-Vel on a free core beside one lane (65-72 s, session 38); the lanes keep training beside it.
# CHECKPOINT=FILE meta-tests that checkpoint instead of the run's current one: a kept one, RUN/checkpoints/step-N.pt
# (`keep_every`), so that a finished run's course can be read after it. CHECKPOINT=kept meta-tests every kept
# checkpoint of RUN that has no step-N/ folder yet, by step (a folder already written is skipped, not redone).
# Usage: bash scripts/midrun_eval.sh RUN [EVAL_SEEDS=5]     e.g. bash scripts/midrun_eval.sh runs/v2/cheetah-vel/tcmrl-full/seed0
set -euo pipefail
cd "$(dirname "$0")/.."
run=${1:?usage: midrun_eval.sh RUN [EVAL_SEEDS]}
run=${run%/}
seeds=${2:-5}
[ -f "$run/checkpoint.pt" ] && [ -f "$run/config.json" ] || { echo "midrun_eval: $run: no checkpoint.pt/config.json" >&2; exit 2; }
case "$seeds" in ''|*[!0-9]*|0) echo "midrun_eval: EVAL_SEEDS must be a positive integer, got '$seeds'" >&2; exit 2 ;; esac
py=.venv/bin/python; [ -x "$py" ] || py=python3
case "$run" in  # the run's path below runs/ (runs/v2/F/M-V/seedS -> v2/F/M-V/seedS), else its last three parts
  runs/*|*/runs/*) rel=${run#*runs/} ;;
  *) rel=$(echo "$run" | awk -F/ '{print $(NF-2) "/" $(NF-1) "/" $NF}') ;;
esac
if [ "${CHECKPOINT:-}" = kept ]; then
  shopt -s nullglob
  kept=("$run"/checkpoints/step-*.pt)  # zero-padded step numbers: the glob's order is the steps'
  [ ${#kept[@]} -gt 0 ] || { echo "midrun_eval: CHECKPOINT=kept: $run/checkpoints/ holds no step-N.pt (keep_every)" >&2; exit 2; }
  for ck in "${kept[@]}"; do
    n=$(basename "$ck" .pt); n=$((10#${n#step-}))
    if [ -e "${MIDRUN_DIR:-evidence/midrun}/$rel/step-$n" ]; then echo "midrun_eval: step $n was read before, skipped"; continue; fi
    CHECKPOINT="$ck" bash "$PWD/scripts/midrun_eval.sh" "$run" "$seeds"
  done
  exit 0
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
copy="$tmp/run"
mkdir "$copy"
for f in checkpoint.pt config.json split.json run.json metrics.jsonl metrics.csv; do
  [ -f "$run/$f" ] && cp -p "$run/$f" "$copy/$f"
done
if [ -n "${CHECKPOINT:-}" ]; then
  [ -f "$CHECKPOINT" ] || { echo "midrun_eval: CHECKPOINT=$CHECKPOINT: no such file" >&2; exit 2; }
  cp -p "$CHECKPOINT" "$copy/checkpoint.pt"
fi
step=$("$py" -c 'import sys, torch; print(torch.load(sys.argv[1], weights_only=True, map_location="cpu")["step"])' "$copy/checkpoint.pt")
data=$("$py" -c 'import json, sys; print(json.load(open(sys.argv[1]))["data"])' "$copy/config.json")
out="${MIDRUN_DIR:-evidence/midrun}/$rel/step-$step"
[ -e "$out" ] && { echo "midrun_eval: $out exists already (step $step was read before)" >&2; exit 2; }
mkdir -p "$(dirname "$out")" 2>/dev/null && [ -w "$(dirname "$out")" ] \
  || { echo "midrun_eval: cannot write to $(dirname "$out")" >&2; exit 2; }  # before the minutes of meta-testing
echo "midrun_eval: $run at step $step -> $out"
"$py" -m tcmrl evaluate "$copy" --offline --threads 1 --eval-seeds "$seeds" --data "$data"
"$py" -m tcmrl report "$copy" --out "$copy/report" --no-tsne > /dev/null
mkdir -p "$out.tmp.$$/eval"
for f in config.json split.json run.json metrics.csv; do [ -f "$copy/$f" ] && cp -p "$copy/$f" "$out.tmp.$$/"; done
cp -p "$copy"/eval/* "$out.tmp.$$/eval/"
cp -p "$copy/report/report.md" "$out.tmp.$$/report.md"
mv "$out.tmp.$$" "$out"
echo "midrun_eval: wrote $out"
