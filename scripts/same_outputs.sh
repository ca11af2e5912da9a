#!/usr/bin/env bash
# Behaviour check for refactors: run sync (offline, online, paper), detect (+ report) and eval with the code of
# two git revisions on the same simulated datasets, then compare the outputs (scripts/compare_outputs.py).
#   bash scripts/same_outputs.sh BASE_REV [NEW_REV] [WORK_DIR]      (NEW_REV default: the working tree)
# G-ICP runs with 2 threads by default and is not bit-reproducible that way (two runs of the same code differ by
# up to 0.2 ms in offset), so both sides run with OMP_THREAD_LIMIT=1, one after the other: run side by side, one
# playground run of the same code once came out different (15 instead of 13 frames ok), so some library still
# schedules work on threads that the limit does not cover.
set -euo pipefail
cd "$(dirname "$0")/.."
BASE=$1 NEW=${2:-} WORK=${3:-/tmp/lidar_fg_same_outputs}
PY="$PWD/.venv/bin/python"
rm -rf "$WORK" && mkdir -p "$WORK"
git worktree add -f --detach "$WORK/base" "$BASE" >/dev/null
if [ -n "$NEW" ]; then git worktree add -f --detach "$WORK/new" "$NEW" >/dev/null; NEWDIR="$WORK/new"; else NEWDIR="$PWD"; fi
export OMP_THREAD_LIMIT=1
run() {  # run CODE_DIR OUT_DIR
  local code=$1 out=$2
  for sc in rooftop playground street; do
    local d="$WORK/data/$sc" a="$WORK/data/${sc}_tree" o="$out/$sc"
    mkdir -p "$o"
    (cd "$WORK" && PYTHONPATH="$code" "$PY" -m lidar_fg.cli sync "$d" --out "$o/sync_offline" --quiet \
      && PYTHONPATH="$code" "$PY" -m lidar_fg.cli sync "$d" --out "$o/sync_online" --mode online --quiet \
      && PYTHONPATH="$code" "$PY" -m lidar_fg.cli sync "$d" --out "$o/sync_paper" --method paper --quiet \
      && PYTHONPATH="$code" "$PY" -m lidar_fg.cli detect "$a" --out "$o/detect_tree" --report --quiet \
      && for r in sync_offline sync_online sync_paper; do PYTHONPATH="$code" "$PY" -m lidar_fg.cli eval "$d" "$o/$r"; done \
      && PYTHONPATH="$code" "$PY" -m lidar_fg.cli eval "$a" "$o/detect_tree") > "$o.log" 2>&1
    echo "[same_outputs] $(basename "$out") $sc done"
  done
}
for sc in rooftop playground street; do  # the datasets come from the base code, 60 frames, seed 1
  (cd "$WORK" && PYTHONPATH="$WORK/base" "$PY" -m lidar_fg.cli simulate $sc --frames 60 --seed 1 --out "data/$sc" --quiet \
    && PYTHONPATH="$WORK/base" "$PY" -m lidar_fg.cli attack "data/$sc" --out "data/${sc}_tree" \
       --attack tree:start=20,end=40 --quiet) >/dev/null
done
run "$WORK/base" "$WORK/before"
run "$NEWDIR" "$WORK/after"
"$PY" scripts/compare_outputs.py "$WORK/before" "$WORK/after"
git worktree remove --force "$WORK/base"; [ -n "$NEW" ] && git worktree remove --force "$WORK/new"; true
