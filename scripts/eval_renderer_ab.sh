#!/bin/sh
# Door renderer check: one checkpoint scored by eval-nerf with today's renderer (40 samples, coarse pass at 1/2 of the
# threshold) and with the renderer of commit 17796e5 (48 samples, coarse at 1/8), one thread each, in parallel.
# Run from anywhere; writes eval.* and eval_renderer_before.* into $RESULTS (relative to the repository root).
set -eu
RESULTS=results/nerf-door80e5-6k-proprio-rerun
ROOT=$(cd "$(dirname "$0")/.." && pwd)
OUT=$ROOT/$RESULTS
CK=$ROOT/runs/nerf-door80e5-6k-proprio/nerf.pt DATA=$ROOT/data/door_eval.h5
OLD=$(mktemp -d)/old
git -C "$ROOT" worktree add --detach "$OLD" 17796e5 >/dev/null
(cd "$ROOT" && OMP_NUM_THREADS=1 .venv/bin/viewimag eval-nerf --checkpoint "$CK" --data "$DATA" --stride 10 \
   --out "$OUT/eval.json" > "$OUT/eval.txt") &
(cd "$OLD" && OMP_NUM_THREADS=1 PYTHONPATH="$OLD" "$ROOT/.venv/bin/python" -m viewimag.cli eval-nerf \
   --checkpoint "$CK" --data "$DATA" --stride 10 --out "$OUT/eval_renderer_before.json" > "$OUT/eval_renderer_before.txt") &
wait
git -C "$ROOT" worktree remove --force "$OLD"
