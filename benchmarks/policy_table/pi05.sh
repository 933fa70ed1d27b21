#!/usr/bin/env bash
# The tiny pi0.5's 13-cell closed-loop table, from the repository root:
#   bash benchmarks/policy_table/pi05.sh MODEL [WORK_DIR] [SEED] [EPISODES]   # defaults runs/pi05_table 720000 20
# Every task in the default style, stove_on / bowl_on_plate / open_drawer also quickly and slowly;
# two queues of cells side by side, one thread each (`--threads 1`: two processes with torch's
# default threads on 2 cores spin against each other and run far slower). Then it prints the table
# (benchmarks/policy_table/table.py). Seeds: the suite's are 10000-270099; 700000 and 710000 were
# used to choose the acting knobs (RESULTS.md), 720000 for nothing else.
set -euo pipefail
main() {
M=$1; W=${2:-runs/pi05_table}; SEED=${3:-720000}; N=${4:-20}
VS=${VLA_STEER:-.venv/bin/vla-steer}
label=$(basename "$M")
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
queue() {
  for cell in "$@"; do
    task=${cell%%:*}; style=${cell#*:}
    $VS evaluate --model "$M" --task "$task" --style "$style" --episodes "$N" --seed "$SEED" \
      --max-steps 400 --batch 8 --threads 1 --quiet --out "$W/$label/${task}_${style:-default}"
  done
}
mkdir -p "$W"
queue stove_off: open_drawer: bowl_front_of_plate: stove_on: bowl_on_plate:slowly open_drawer:slowly stove_on:slowly \
  > "$W/$label.queue1.log" 2>&1 &
queue bowl_on_plate: bowl_behind_plate: close_drawer: bowl_on_plate:quickly open_drawer:quickly stove_on:quickly \
  > "$W/$label.queue2.log" 2>&1 &
wait
.venv/bin/python benchmarks/policy_table/table.py "$W" "$label"
}
# the body runs from a function, so that an edit to this file while it runs cannot change what runs
main "$@"
