#!/usr/bin/env bash
# The world-model screen on Lift (issue 64; results/screen-lift/README.md): each screen is a preset's prefill and
# 1,000 warm-up updates, then the model's KL and per-view error on held-out prefill episodes (9-19 min on one core).
# A screen takes the prefill of a finished one whose settings differ only in agent.model.* (screen --prefill-from).
# A screen resumes where it stopped; a finished one's small files land in results/screen-lift/runs/NAME (a screen
# already there is skipped); then the table of every screen there, as ratios to the fixed front + side pair.
# Usage: scripts/screen-lift.sh [NAME...]   (default: every screen below; RUNS=DIR puts the screens elsewhere)
set -euo pipefail
V=.venv/bin/viewimag; OUT=results/screen-lift; RUNS=${RUNS:-runs/screen}
V22="--preset lift-vi-learn-22-oracle-cpu"
declare -A SCREEN=(
  [single]="--preset lift-single-front-cpu"
  [pair]="--preset lift-multi-front-side-cpu"
  [v22]="$V22"
  [v3]="--preset lift-vi-learn-3-cpu synthesis.name=oracle agent.viewpoint.candidates=v22_00,v22_14,v22_15"
  [v22-prior-pose]="$V22 agent.model.prior_pose=true"
  [v22-hold5]="$V22 agent.viewpoint.hold=5"
  [v22-view-dropout]="$V22 agent.model.view_dropout=0.5"
  [v22-view-dropout75]="$V22 agent.model.view_dropout=0.75"
  [v22-prior-pose-view-dropout]="$V22 agent.model.prior_pose=true agent.model.view_dropout=0.5"
  [v22-prior-pose-hold5]="$V22 agent.model.prior_pose=true agent.viewpoint.hold=5"
  [v22-decoder-film]="$V22 agent.model.pose_film=decoder"
  [v22-film]="$V22 agent.model.pose_film=both"
  [pair-decoder-film]="--preset lift-multi-front-side-cpu agent.model.pose_film=decoder"
  [v22-decoder-film-prior-pose-view-dropout]="$V22 agent.model.pose_film=decoder agent.model.prior_pose=true
    agent.model.view_dropout=0.5"
  [v22-film-prior-pose-view-dropout]="$V22 agent.model.pose_film=both agent.model.prior_pose=true
    agent.model.view_dropout=0.5"
  [v22-decoder-film-view-dropout]="$V22 agent.model.pose_film=decoder agent.model.view_dropout=0.5"
  # LiftOccluded (the front view never sees the cube): does the information score pick views that see it?
  [occluded-v22]="--preset liftoccluded-vi-learn-22-cpu"
  # ... and with the posed world model, whose prior predicts what a pose alone shows (the arm), so that the KL is left
  # with what the view adds beyond it
  [occluded-v22-posed]="--preset liftoccluded-vi-learn-22-posed-cpu"
  # ... and with the proprioception in every candidate's posterior (an every-arm input), which tells the arm's state
  # without a view, so that what a view adds beyond it is the rest of the scene: the cube
  [occluded-v22-proprio]="--preset liftoccluded-vi-learn-22-cpu agent.proprio=true"
  [occluded-v22-posed-proprio]="--preset liftoccluded-vi-learn-22-posed-cpu agent.proprio=true"
)
NAMES=("$@"); [ ${#NAMES[@]} -gt 0 ] || NAMES=(single pair v22 v3 v22-prior-pose v22-hold5 v22-view-dropout
  v22-view-dropout75 v22-prior-pose-view-dropout v22-prior-pose-hold5 v22-decoder-film v22-film pair-decoder-film
  v22-decoder-film-prior-pose-view-dropout v22-film-prior-pose-view-dropout v22-decoder-film-view-dropout
  occluded-v22 occluded-v22-posed occluded-v22-proprio occluded-v22-posed-proprio)
for name in "${NAMES[@]}"; do
  [ -n "${SCREEN[$name]+set}" ] || { echo "screen-lift: unknown screen '$name'; screens: ${!SCREEN[*]}" >&2; exit 2; }
  [ -e "$OUT/runs/$name/screen.json" ] && continue
  # shellcheck disable=SC2086  # the preset and settings are separate words
  $V screen --run "$RUNS/$name" --prefill-from "$RUNS" ${SCREEN[$name]} agent.compile=false
  for f in config.yaml metrics.jsonl provenance.jsonl screen.json; do
    install -D -m644 "$RUNS/$name/$f" "$OUT/runs/$name/$f"
  done
done
$V screen-table --screens "$OUT"/runs/* --reference pair --out "$OUT"
