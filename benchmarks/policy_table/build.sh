#!/usr/bin/env bash
# The 15-cell closed-loop table at N = 50, from the repository root:
#   bash benchmarks/policy_table/build.sh [WORK_DIR] [MODEL ...]    # default runs/policy_table, tiny-vla-default random expert
# Every task in the default style, stove_on / bowl_on_plate / open_drawer also quickly and slowly,
# bowl_on_plate also high and low; 50 episodes per cell from seed 700000 (never used for training:
# the suite's seeds are 10000-270099; nor for tuning: 100, 5000, 40000, 60000). Then
#   .venv/bin/python benchmarks/policy_table/table.py WORK_DIR MODEL ...   prints the markdown table.
set -euo pipefail
main() {
W=${1:-runs/policy_table}
shift || true
MODELS=("$@")
[ ${#MODELS[@]} -gt 0 ] || MODELS=(tiny-vla-default random expert)
VS=${VLA_STEER:-.venv/bin/vla-steer}
CELLS="bowl_behind_plate: bowl_front_of_plate: bowl_on_plate: bowl_on_plate:high bowl_on_plate:low
bowl_on_plate:quickly bowl_on_plate:slowly close_drawer: open_drawer: open_drawer:quickly open_drawer:slowly
stove_off: stove_on: stove_on:quickly stove_on:slowly"
for model in "${MODELS[@]}"; do
  label=$(basename "$model")
  for cell in $CELLS; do
    task=${cell%%:*}; style=${cell#*:}
    $VS evaluate --model "$model" --task "$task" --style "$style" --episodes 50 --seed 700000 \
      --max-steps 400 --batch 16 --quiet --out "$W/$label/${task}_${style:-default}"
  done
done
.venv/bin/python benchmarks/policy_table/table.py "$W" "${MODELS[@]}"
}
# the body runs from a function, so that an edit to this file while it runs cannot change what runs
main "$@"
