#!/usr/bin/env bash
# Put the finished runs that scripts/keep-results.sh kept back into a sweep directory on a fresh machine,
# so that the sweep skips them (it skips a run with done.json): SRC/runs/<sweep>/<preset>/seed<k>/ ->
# SWEEP_DIR/<preset>/seed<k>/ for every run with done.json, and the sweep's sweep.json. A run already in
# SWEEP_DIR is left as it is (it may hold a checkpoint). Restored runs have no checkpoint or episodes.
# Usage: scripts/restore-results.sh SRC SWEEP_DIR
set -euo pipefail
src=$1/runs/$(basename "$2"); sweep=$2
[ -d "$src" ] || exit 0  # nothing kept yet
[ -e "$sweep/sweep.json" ] || install -D -m644 "$src/sweep.json" "$sweep/sweep.json"
for done in "$src"/*/seed*/done.json; do
  [ -e "$done" ] || continue
  run=${done%/done.json}; to=$sweep/${run#"$src"/}
  if [ ! -e "$to" ]; then mkdir -p "$to" && cp "$run"/* "$to"/ && echo "restored $to"; fi
done
