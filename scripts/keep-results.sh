#!/usr/bin/env bash
# Copy the small outputs of sweeps into the repository: every run's metrics.jsonl, resolved config.yaml,
# provenance.jsonl (command, commit, CPU), done.json (wall time), returns.png, eval-*.json baselines and
# choice_visibility.json (viewimag visibility --run), as DEST/runs/<sweep>/<preset>/seed<k>/
# (no checkpoints, episodes or TensorBoard files).
# Usage: scripts/keep-results.sh DEST SWEEP_DIR...
set -euo pipefail
dest=$1; shift
for sweep in "$@"; do
  for f in "$sweep"/*/seed*/{metrics.jsonl,config.yaml,provenance.jsonl,done.json,returns.png,choice_visibility.json} \
           "$sweep"/*/seed*/eval-*.json "$sweep"/sweep.json; do
    if [ -e "$f" ]; then install -D -m644 "$f" "$dest/runs/$(basename "$sweep")/${f#"$sweep"/}"; fi
  done
done
