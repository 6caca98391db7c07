#!/bin/sh
# Door renderer check: the same 6k-iteration checkpoint scored with the renderer before (commit 17796e5: 48 samples,
# coarse pass at 1/8 of the threshold) and after (today's default: 40 samples, coarse at 1/2), one thread each, in parallel.
cd "$(dirname "$0")/../.."  # the project root (these lines name it /work/main, where it ran)
CK=runs/nerf-door80e5-6k-proprio/nerf.pt
(OMP_NUM_THREADS=1 .venv/bin/viewimag eval-nerf --checkpoint $CK --data data/door_eval.h5 --stride 10 \
   --out runs/door-check/eval_new.json > runs/door-check/eval_new.txt 2>&1) &
(cd /tmp/old && OMP_NUM_THREADS=1 PYTHONPATH=/tmp/old /work/main/.venv/bin/python -m viewimag.cli eval-nerf \
   --checkpoint /work/main/$CK --data /work/main/data/door_eval.h5 --stride 10 \
   --out /work/main/runs/door-check/eval_old.json > /work/main/runs/door-check/eval_old.txt 2>&1) &
wait
date
