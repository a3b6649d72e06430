#!/usr/bin/env bash
# The evidence runs of docs/results.md, as resumable sweeps (rerun to continue after an interruption).
# Two lanes run side by side, one core each:  bash scripts/run_evidence.sh A  and  ... B
# Lane C: the same point-robot / cheetah runs with matmul_precision=bf16 (parity with the float32 runs).
# Lanes D, E, F (session 4, the SPEC §7 defaults, bf16): point-robot seeds 0-2 (TCMRL, FOCAL, TCMRL no-cycl);
# Half-Cheetah-Vel TCMRL and FOCAL, seed 0, to the paper's 40k steps (resumable: rerun to continue).
# Lanes G, I, J (session 5, issue 11): CSRO, UNICORN and ER-TRL on Point-Robot, seeds 0-2, 10k steps, bf16
# (G: all in one lane; I and J: the same split over two cores); lane K: IDAQ. A run directory has one writer.
# Lanes Q, R, S (session 6): Q = the first seed of IDAQ, CORRO (both negative kinds) and GENTLE; R = what issue 11
# still lacks (CSRO seed 2, UNICORN and ER-TRL seeds 1-2); S = seeds 1-2 of ANOLE, CORRO (both) and GENTLE.
# Lanes T, U (session 7): lane R split over two cores -- T = CSRO seed 2, UNICORN seeds 1-2; U = ER-TRL seeds 1-2;
# V = ER-TRL seed 2 first, then UNICORN seeds 1-2 (ER-TRL runs 0.8-1.2 steps/s here: a 10k run is 2.3-3.3 h, so
# both ER-TRL seeds are started in one session and finished in the next).
# Lanes W-Z (issue 10's runs, written in session 7; each makes its missing datasets first, then its grids):
# W = Walker data, Hopper and Walker TCMRL/FOCAL 20k; X = Ant and Humanoid likewise; Y = Half-Cheetah-Vel TCMRL and
# FOCAL seed 0 to 40k, then seeds 1-2 at 10k; Z = one TCMRL run on each sparse reward, Point-Robot seeds 1-2.
# Session 8: a machine restart had removed runs/ and datasets/ (git-ignored), so issue 11's runs start again:
# lane 8a = ER-TRL seed 1, then CSRO seed 0; lane 8b = UNICORN seeds 1-2, then CSRO seed 1. Every lane now
# copies its evaluated runs into evidence/ (scripts/archive_runs.sh) after each grid: commit evidence/.
# Lane "queue FILE": grid names (or data:FAMILY), one job per line, taken first-come by every lane started on
# the same FILE (one per core) until it is empty; edit FILE to reorder or add work while they run. A line of
# several names is run in order by the lane that takes it (a dataset, then the grids that need it); a line that
# begins with cpu:AVX512 or cpu:AVX2 is run only on a machine of that kind (session 16: datasets differ by kind).
# grids/queue-next.txt is the plan of what is left: cp grids/queue-next.txt logs/queue.txt, then start
# SNAPSHOT=1 nohup bash scripts/run_evidence.sh queue logs/queue.txt & once per core.
# `tcmrl sweep --plan grids/*.json` lists what every lane has left, with its estimated core-hours.
# SNAPSHOT=1 runs the lane from a git worktree of HEAD (committed files only; datasets, runs, logs and .venv
# linked back), so that
# editing the checkout while it runs cannot change the code under it (a lane that imports a module lazily
# after an edit can crash, as one did in session 5). Bash reads this script as it runs it: change it by writing a
# new file and renaming it over this one (as git checkout does), never in place, while a lane runs.
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
mkdir -p logs
lane=${1:-A}
case "$lane" in
  A) grids="point-robot-tcmrl point-robot-ablations cheetah-vel" ;;
  B) grids="point-robot-focal sparse-wind" ;;
  C) grids="point-robot-bf16 cheetah-vel-bf16" ;;
  D) grids="point-robot-v2-s0 point-robot-v2-s1 point-robot-v2-s2" ;;
  E) grids="cheetah-vel-v2-tcmrl" ;;
  F) grids="cheetah-vel-v2-focal" ;;
  G) grids="point-robot-csro-s0 point-robot-unicorn-s0 point-robot-ertrl-s0 point-robot-csro-s1
            point-robot-unicorn-s1 point-robot-ertrl-s1 point-robot-csro-s2 point-robot-unicorn-s2 point-robot-ertrl-s2" ;;
  H) grids="point-robot-v2-s0" ;;  # session 5: finishes seed 0 of lane D with this session's code
  I) grids="point-robot-csro-s0 point-robot-csro-s1 point-robot-csro-s2" ;;
  J) grids="point-robot-unicorn-s0 point-robot-ertrl-s0 point-robot-unicorn-s1 point-robot-ertrl-s1
            point-robot-unicorn-s2 point-robot-ertrl-s2" ;;
  K) grids="point-robot-idaq-s0 point-robot-idaq-s1 point-robot-idaq-s2" ;;
  Q) grids="point-robot-corro-rr-s0 point-robot-corro-s0 point-robot-idaq-s0 point-robot-gentle-s0" ;;
  R) grids="point-robot-csro-s2 point-robot-unicorn-s1 point-robot-ertrl-s1 point-robot-unicorn-s2 point-robot-ertrl-s2" ;;
  S) grids="point-robot-anole-s1 point-robot-corro-s1 point-robot-corro-rr-s1 point-robot-gentle-s1
            point-robot-anole-s2 point-robot-corro-s2 point-robot-corro-rr-s2 point-robot-gentle-s2" ;;
  T) grids="point-robot-csro-s2 point-robot-unicorn-s1 point-robot-unicorn-s2" ;;
  U) grids="point-robot-ertrl-s1 point-robot-ertrl-s2" ;;
  V) grids="point-robot-ertrl-s2 point-robot-unicorn-s1 point-robot-unicorn-s2" ;;
  W) data="walker-rand-params"; grids="hopper-v2 walker-v2" ;;
  X) data="ant-goal humanoid-dir"; grids="ant-v2 humanoid-v2" ;;
  Y) grids="cheetah-vel-v2-tcmrl cheetah-vel-v2-focal cheetah-vel-v2-s12" ;;
  Z) grids="sparse-v2 point-robot-v2-s1 point-robot-v2-s2" ;;
  8a) grids="point-robot-ertrl-s1 point-robot-csro-s0" ;;
  8b) grids="point-robot-unicorn-s1 point-robot-unicorn-s2 point-robot-csro-s1" ;;
  queue) [ -f "${2:-}" ] || { echo "run_evidence.sh: queue FILE: no such file '${2:-}'" >&2; exit 2; }
         queue=$(realpath "$2"); grids="" ;;
  *) echo "lane must be one of A-K, Q-Z, 8a, 8b, queue FILE" >&2; exit 2 ;;
esac
root=$PWD
if [ "${SNAPSHOT:-0}" = 1 ]; then
  snap="$(mktemp -d)/tcmrl-lane-$lane"
  git worktree add -f --detach "$snap" HEAD -q
  mkdir -p datasets runs logs  # a link to a missing folder would refuse every write through it
  for p in datasets runs logs .venv; do ln -sfn "$root/$p" "$snap/$p"; done
  drop_snapshot() {  # the links first (rm of a link never follows it), then the worktree and its temp folder
    for p in datasets runs logs .venv; do rm -f "$snap/$p"; done
    git -C "$root" worktree remove --force "$snap" 2>/dev/null || true
    rmdir "$(dirname "$snap")" 2>/dev/null || true
  }
  trap drop_snapshot EXIT
  cd "$snap"
  export PYTHONPATH="$snap/src"
fi
log="logs/evidence-$lane${queue:+-$$}.log"
if [ -n "${data:-}" ]; then
  echo "== $(date -u +%FT%TZ) datasets $data" >> "$log"
  FAMILIES="$data" bash scripts/make_datasets.sh >> "$log" 2>&1
fi
run_grid() {  # one grid (or "data:FAMILY": make that dataset), then archive the grid's evaluated runs
  echo "== $(date -u +%FT%TZ) ${1/#data:/datasets } " >> "$log"
  case $1 in
    data:*)  # a failed collection ends the line's job, not the lane (another lane making that file is waited for)
      FAMILIES="${1#data:}" bash scripts/make_datasets.sh >> "$log" 2>&1 || echo "== datasets ${1#data:} failed" >> "$log"
      return ;;
  esac
  local grid="grids/$1.json"
  if [ ! -f "$grid" ] && [ -f "$root/$grid" ]; then  # a grid added to the queue after this lane's snapshot
    grid="$root/$grid"
    echo "== $1: the checkout's grid file (newer than this lane's code)" >> "$log"
  fi
  .venv/bin/tcmrl sweep "$grid" --workers 1 >> "$log" 2>&1 || echo "== sweep $1 failed" >> "$log"
  out=$(.venv/bin/python -c "import json,sys; print(json.load(open(sys.argv[1]))['out'])" "$grid" 2>/dev/null) || return 0
  bash "$root/scripts/archive_runs.sh" "$out" "$root/evidence" >> "$log" 2>&1
}
pop() {  # the queue's first entry, removed from it under a lock (so lanes sharing a queue never take the same)
  exec 9>>"$queue.lock"
  flock 9
  local first
  first=$(grep -m1 -v -e '^[[:space:]]*#' -e '^[[:space:]]*$' "$queue" || true)
  if [ -n "$first" ]; then
    grep -v -x -F -e "$first" "$queue" > "$queue.tmp" || true
    mv "$queue.tmp" "$queue"
  fi
  flock -u 9
  echo "$first"
}
for g in $grids; do run_grid "$g"; done
if [ -n "${queue:-}" ]; then  # edit the queue file at any time to reorder what the lanes take next
  # A line may begin with cpu:KIND (torch's kernel class, AVX512 or AVX2): only a machine of that kind runs it, as
  # its runs train on datasets that only that kind remakes bit for bit (docs/data.md); other machines drop it.
  kind=$(.venv/bin/python -c "import torch; print(torch.backends.cpu.get_cpu_capability())")
  while line=$(pop) && [ -n "$line" ]; do
    read -r first rest <<< "$line"
    if [[ $first == cpu:* ]]; then
      if [ "${first#cpu:}" != "$kind" ]; then
        echo "== $(date -u +%FT%TZ) skipped on this $kind machine: $line" >> "$log"
        continue
      fi
      line=$rest
    fi
    for g in $line; do run_grid "$g"; done  # one line, one lane: "data:F grid-on-F" keeps the order
  done
fi
