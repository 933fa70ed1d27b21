#!/usr/bin/env bash
# Whether one fixed alpha can make the tiny VLA's faster and higher presets hold on every task: the
# shipped faster direction at alphas 3, 4, 5 on all seven tasks, and a height direction derived on
# all three bowl tasks (high against default demos) at the state token and the instruction positions
# after block 1, alphas 1-4, beside the shipped higher preset. Tuning seeds only (20000.. for speed,
# 7000.. for height): nothing here is held out. From the repository root:
#   bash benchmarks/preset_windows/build.sh [WORK_DIR]
set -euo pipefail
main() {
W=${1:-runs/preset-windows}
VS=${VLA_STEER:-.venv/bin/vla-steer}
P=$PWD/steering/presets/tiny-vla-default
D=$W/demos
BOWLS=(bowl_on_plate bowl_front_of_plate bowl_behind_plate)
mkdir -p "$D"
for task in "${BOWLS[@]}"; do
  for style in default high; do
    s=$style; [ "$s" = default ] && s=""
    [ -f "$D/${task}_$style.hdf5" ] ||
      $VS collect --task "$task" --style "$s" --episodes 8 --seed 100 --image-size 64 --quiet --out "$D/${task}_$style.hdf5"
  done
done
for positions in state instruction; do
  [ -f "$W/higher_$positions.safetensors" ] ||
    $VS site-vectors --model tiny-vla-default --concept higher --layer 1 --positions $positions --phase prefill --stride 4 \
      $(printf -- "--a $D/%s_high.hdf5 " "${BOWLS[@]}") $(printf -- "--b $D/%s_default.hdf5 " "${BOWLS[@]}") \
      --out "$W/higher_$positions.safetensors" --quiet
done
for run in faster_every_task higher_all_bowls; do  # the specs name the shipped presets' files by PRESETS/
  sed "s|PRESETS/|$P/|" "benchmarks/preset_windows/$run.yaml" > "$W/$run.yaml"
  $VS experiment run "$W/$run.yaml" --out "$W/$run" --batch 16 --workers 2 --quiet
done
$VS report "$W/faster_every_task" --markdown --per-task displacement_per_step
$VS report "$W/higher_all_bowls" --markdown --per-task peak_carry_height
}
# the body runs from a function, so that an edit to this file while it runs cannot change what runs
main "$@"
