#!/usr/bin/env bash
# Door's levers against the loss of its early policy (issue 65; docs/agent.md, "Snapshots"): each arm is
# door-single-front-cpu with env.actions=position_yaw, snapshots=true and eager, seed 0 unless it says, changing one
# thing against results/door-diag. An arm resumes where it stopped; a finished one's small files land in
# results/door-levers/runs/ARM and its snapshots' measurements in results/door-levers/ARM-snapshots (an arm already
# there is skipped); then the learning table of every arm kept there beside the baseline.
# Usage: scripts/door-levers.sh [ARM...]   (default: every arm below; RUNS=DIR puts the runs elsewhere)
set -euo pipefail
V=.venv/bin/viewimag; OUT=results/door-levers; RUNS=${RUNS:-runs/door-levers}
B="--preset door-single-front-cpu --budget learn-cpu env.actions=position_yaw snapshots=true agent.compile=false"
declare -A SETTING=(
  [executed]="replay_action=executed"
  [slow-actor]="agent.behavior.actor_lr=2e-5"          # 4x slower than the presets' 8e-5
  [proprio]="agent.proprio=true"                       # the robot's proprioception beside the view
  [value-lr]="agent.behavior.value_lr=8e-5"            # DreamerV1's critic rate, not the -cpu presets' 3e-4
  [prefill-share]="prefill_share=0.25"
  [horizon5]="agent.behavior.horizon=5"                # imagine 5 steps, not 15: less room to exploit the model
)
ARMS=("$@"); [ ${#ARMS[@]} -gt 0 ] || ARMS=(executed slow-actor proprio value-lr prefill-share horizon5)
for arm in "${ARMS[@]}"; do
  [ -n "${SETTING[$arm]+set}" ] || { echo "door-levers: unknown arm '$arm'; arms: ${!SETTING[*]}" >&2; exit 2; }
  [ -e "$OUT/runs/$arm/done.json" ] && continue
  # shellcheck disable=SC2086  # the settings are separate key=value words
  $V train --run "$RUNS/$arm" $B ${SETTING[$arm]}
  $V snapshots --run "$RUNS/$arm" --out "$OUT/$arm-snapshots" --episodes 4
  for f in config.yaml metrics.jsonl provenance.jsonl returns.png done.json; do
    install -D -m644 "$RUNS/$arm/$f" "$OUT/runs/$arm/$f"
  done
done
# `learning` takes each directory under --runs as an arm: link each finished run as ARM/<preset>/seed0
cmp=$RUNS-cmp; rm -rf "$cmp"
mkdir -p "$cmp/diag/door-single-front-cpu"
ln -s "$PWD/results/door-diag/runs/position-yaw-seed0" "$cmp/diag/door-single-front-cpu/seed0"
for metrics in "$OUT"/runs/*/metrics.jsonl; do  # finished arms, and those kept unfinished (no done.json)
  run=$(dirname "$metrics"); mkdir -p "$cmp/$(basename "$run")/door-single-front-cpu"
  ln -s "$PWD/$run" "$cmp/$(basename "$run")/door-single-front-cpu/seed0"
done
$V learning --runs "$cmp"/* --out "$OUT"
