#!/usr/bin/env bash
# Rebuilds the steering presets of tiny-pi05-default with the toolkit's own pipeline (PROVENANCE.md).
# Run from the repository root: bash steering/presets/tiny-pi05-default/build.sh [WORK_DIR]
# Derivation and the first tuning use only close_drawer, stove_off and bowl_front_of_plate (demo seeds
# 100.., tuning seeds 7000..); faster's alpha is then chosen on every task on seeds 20000.. (step 5);
# the held-out measurements (PROVENANCE.md) use every task on seeds 20000.. (slower) and 50000..
# (faster).
set -euo pipefail
main() {
P=steering/presets/tiny-pi05-default
W=${1:-runs/presets-tiny-pi05-default}
VS=${VLA_STEER:-.venv/bin/vla-steer}
M=tiny-pi05-default
mkdir -p "$W/demos"
D=$W/demos
# 1. demos of the derivation tasks (the expert's default style: the contrasts below are prompt contrasts)
for task in close_drawer stove_off bowl_front_of_plate; do
  $VS collect --task $task --episodes 8 --seed 100 --image-size 64 --quiet --out "$D/$task.hdf5" --overwrite
done
SPEED_DEMOS=(--a "$D/close_drawer.hdf5" --a "$D/stove_off.hdf5" --a "$D/bowl_front_of_plate.hdf5")
# 2. directions where the action expert reads speed (patching: its layer 1, over all denoising steps):
#    the action expert's mean residual during denoising, the same frames and flow noise under two
#    instructions (styled minus default); and the height direction at that site (the held-out
#    runs' other-concept control)
site() {  # file concept layer a-style demo options...
  local file=$1 concept=$2 layer=$3 style=$4; shift 4
  $VS site-vectors --model $M --expert action --layer "$layer" --concept "$concept" --a-style "$style" \
    --b-style default --stride 10 "$@" --out "$P/$file.safetensors" --quiet
}
site faster faster 1 quickly "${SPEED_DEMOS[@]}"
site slower slower 1 slowly "${SPEED_DEMOS[@]}"
site higher_L1 higher_at_speed_site 1 high --a "$D/bowl_front_of_plate.hdf5"
# 3. alpha sweep on the derivation tasks (tuning seeds), default-style instructions
$VS experiment run $P/tune_speed.yaml --out "$W/tune_speed" --batch 16 --workers 2 --quiet --overwrite
# 4. the spec files: alpha read off the sweep by steer-spec's rule; success kept >= 75 % of
#    unsteered's (the instruction "quickly" itself keeps 84 % on these tasks: PROVENANCE.md)
$VS steer-spec --vectors $P/faster.safetensors --model $M --out $P/faster.yaml --min-success 0.75 \
  --tuning "$W/tune_speed" --condition faster --metric displacement_per_step --goal 0.4
$VS steer-spec --vectors $P/slower.safetensors --model $M --out $P/slower.yaml --min-success 0.75 \
  --tuning "$W/tune_speed" --condition slower --metric displacement_per_step --goal -0.3
# 5. faster's alpha again, on every task: alpha 2 of step 4 kept too few successes on two held-out
#    tasks, and the feedback frontier (feedback_frontier.yaml) and a finer grid (tune_speed_fine.yaml),
#    on seeds 40000.., put alphas 1 and 1.5 on its edge; those two on every task, seeds 20000..,
#    then steer-spec's rule at the goals of every task (success kept >= 80 %). heldout_faster.yaml
#    reports the pick on seeds 50000.., which chose nothing.
$VS experiment run $P/tune_faster.yaml --out "$W/tune_faster" --batch 16 --workers 2 --quiet --overwrite
$VS steer-spec --vectors $P/faster.safetensors --model $M --out $P/faster.yaml --min-success 0.8 \
  --tuning "$W/tune_faster" --condition faster --metric displacement_per_step --goal 0.4
}
# the body runs from a function, so that an edit to this file while it runs cannot change what runs
main "$@"
