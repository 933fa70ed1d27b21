#!/usr/bin/env bash
# Rebuilds the steering presets of tiny-vla-default with the toolkit's own pipeline (PROVENANCE.md).
# Run from the repository root: bash steering/presets/tiny-vla-default/build.sh [WORK_DIR]
# Derivation and tuning use only close_drawer, stove_off and bowl_front_of_plate (demo seeds 100..,
# tuning seeds 7000..); the held-out measurement (PROVENANCE.md) uses other tasks and seeds.
set -euo pipefail
main() {
P=steering/presets/tiny-vla-default
W=${1:-runs/presets-tiny-vla-default}
VS=${VLA_STEER:-.venv/bin/vla-steer}
mkdir -p "$W/demos"
# 1. demos with and without the style words, on the derivation tasks only
for task in close_drawer stove_off bowl_front_of_plate; do
  for style in default quickly slowly; do
    s=$style; [ "$s" = default ] && s=""
    $VS collect --task $task --style "$s" --episodes 8 --seed 100 --image-size 64 --quiet --out "$W/demos/${task}_${style}.hdf5"
  done
done
$VS collect --task bowl_front_of_plate --style high --episodes 8 --seed 100 --image-size 64 --quiet --out "$W/demos/bowl_front_of_plate_high.hdf5"
D=$W/demos
# 2. directions: mean difference of the residual at one site between styled and default demos; the
#    presets' at block 1 (faster.safetensors, slower.safetensors), and at block 0, the first presets'
#    site (faster_L0, slower_L0: the feedback specs' direction; at block 0 open_drawer breaks)
for layer in 1 0; do
  suffix=""; [ $layer = 0 ] && suffix=_L0
  for pair in faster:quickly slower:slowly; do
    concept=${pair%%:*}; style=${pair##*:}
    $VS site-vectors --model tiny-vla-default --concept $concept --layer $layer --positions instruction --phase prefill \
      --stride 4 --a $D/close_drawer_$style.hdf5 --a $D/stove_off_$style.hdf5 --a $D/bowl_front_of_plate_$style.hdf5 \
      --b $D/close_drawer_default.hdf5 --b $D/stove_off_default.hdf5 --b $D/bowl_front_of_plate_default.hdf5 \
      --out $P/$concept$suffix.safetensors --quiet
  done
done
$VS site-vectors --model tiny-vla-default --concept higher --layer 1 --positions state --phase prefill --stride 4 \
  --a $D/bowl_front_of_plate_high.hdf5 --b $D/bowl_front_of_plate_default.hdf5 --out $P/higher.safetensors --quiet
# 3. alpha sweeps on the derivation tasks (tuning seeds), default-style instructions
$VS experiment run $P/tune_speed.yaml --out "$W/tune_speed" --batch 16 --workers 1 --quiet
$VS experiment run $P/tune_height.yaml --out "$W/tune_height" --batch 16 --workers 1 --quiet
# 4. the spec files: alpha read off the sweeps by steer-spec's rule
$VS steer-spec --vectors $P/faster.safetensors --model tiny-vla-default --phase prefill --out $P/faster.yaml \
  --tuning "$W/tune_speed" --condition faster --metric displacement_per_step --goal 0.4
$VS steer-spec --vectors $P/slower.safetensors --model tiny-vla-default --phase prefill --out $P/slower.yaml \
  --tuning "$W/tune_speed" --condition slower --metric displacement_per_step --goal -0.3
$VS steer-spec --vectors $P/higher.safetensors --model tiny-vla-default --phase prefill --out $P/higher.yaml \
  --tuning "$W/tune_height" --condition higher --metric peak_height --goal 0.05
# 5. the other-concept controls of the held-out runs: each concept's direction at the other's site
for layer in 1 0; do  # higher_L0: the first presets' control, kept for the runs that used it
  name=higher_L1_instruction; [ $layer = 0 ] && name=higher_L0
  $VS site-vectors --model tiny-vla-default --concept higher_at_speed_site --layer $layer --positions instruction \
    --phase prefill --stride 4 --a $D/bowl_front_of_plate_high.hdf5 --b $D/bowl_front_of_plate_default.hdf5 \
    --out $P/$name.safetensors --quiet
done
$VS site-vectors --model tiny-vla-default --concept faster_at_height_site --layer 1 --positions state --phase prefill --stride 4 \
  --a $D/close_drawer_quickly.hdf5 --a $D/stove_off_quickly.hdf5 --a $D/bowl_front_of_plate_quickly.hdf5 \
  --b $D/close_drawer_default.hdf5 --b $D/stove_off_default.hdf5 --b $D/bowl_front_of_plate_default.hdf5 \
  --out $P/faster_L1_state.safetensors --quiet
}
# the body runs from a function, so that an edit to this file while it runs cannot change what runs
main "$@"
