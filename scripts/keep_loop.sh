#!/usr/bin/env bash
# Keep the session's runs in training committed, within the submission's size limits: every KEEP_EVERY seconds
# (default 3600), scripts/keep_inflight.sh copies every run still training under runs/*/ into evidence/inflight/,
# and those copies are committed (that folder alone; other staged work is left as it is) only while the session's
# submission, with them, stays within KEEP_BUDGET_MIB of diffs (default 200 of the workplace's 256;
# scripts/submission_size.py, against the session's landed commit in logs/landed-base). Over the budget the copies
# stay in the work tree, uncommitted, and the log says so.
# Why: a machine restart takes runs/ and uncommitted files with it (session 21 lost 3.6k cheetah steps), but a
# submission over the limits is refused whole: sessions 21 and 22 committed 16 MB checkpoints every 45 minutes and
# lost every commit. One run's checkpoint counts about 32 MB of diffs each time it is replaced (old + new).
# Usage (one per session, beside the lanes; logs/landed-base written at the session's start):
#   setsid nohup bash scripts/keep_loop.sh > logs/keep.out 2>&1 < /dev/null &
#   KEEP_ONCE=1 bash scripts/keep_loop.sh     (one round now, e.g. at the stop)
#   KEEP_FINISHED=1 (passed on to keep_inflight.sh) also keeps finished runs' last checkpoints, to extend them later
set -euo pipefail
cd "$(dirname "$0")/.."
every=${KEEP_EVERY:-3600}
budget=${KEEP_BUDGET_MIB:-200}
[[ $every =~ ^[0-9]+$ ]] && [ "$every" -ge 1 ] || { echo "keep_loop: KEEP_EVERY must be a whole number of seconds >= 1, got '$every'" >&2; exit 2; }
[[ $budget =~ ^[0-9]+$ ]] || { echo "keep_loop: KEEP_BUDGET_MIB must be a whole number of MiB, got '$budget'" >&2; exit 2; }
[ -f logs/landed-base ] || { echo "keep_loop: no logs/landed-base (git rev-parse HEAD > logs/landed-base at the session's start)" >&2; exit 2; }
round() {
  local root
  for root in runs/*/; do
    if [ -n "$(find "$root" -name checkpoint.pt -print -quit 2>/dev/null)" ]; then
      bash scripts/keep_inflight.sh "${root%/}" || echo "keep_loop: keep_inflight.sh failed for ${root%/} (the other roots are kept)"
    fi
  done
  if [ -z "$(git status --porcelain --untracked-files=all -- evidence/inflight)" ]; then
    echo "keep_loop: $(date -u +%FT%TZ) nothing new in evidence/inflight"
    return 0
  fi
  if ! python3 scripts/submission_size.py --with evidence/inflight --max-diff-mib "$budget"; then
    echo "keep_loop: $(date -u +%FT%TZ) not committed: the submission would pass KEEP_BUDGET_MIB=$budget"
    return 0
  fi
  local i
  for i in 1 2 3 4 5; do  # the index may be locked for a moment by a commit of the person working beside
    if git add -A -- evidence/inflight && git commit -q -m "evidence/inflight: runs in training at $(date -u +%H:%M) (keep_loop)" -- evidence/inflight; then
      echo "keep_loop: $(date -u +%FT%TZ) committed evidence/inflight"
      return 0
    fi
    sleep 5
  done
  echo "keep_loop: $(date -u +%FT%TZ) commit failed (see git's message above)"
}
if [ "${KEEP_ONCE:-0}" = 1 ]; then round; exit 0; fi
while sleep "$every"; do round; done
