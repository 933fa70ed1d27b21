#!/usr/bin/env bash
# The speed frontier, from the repository root:
#   bash benchmarks/frontier/build.sh [WORK_DIR]        # default runs/frontier
# Directions from the presets' derivation demos only (close_drawer, stove_off, bowl_front_of_plate,
# seed 100; steering/presets/tiny-vla-default/build.sh step 1 collects them), measured on
# stove_on, bowl_on_plate and open_drawer, seeds 40000.. (benchmarks/frontier/speed_frontier.yaml).
set -euo pipefail
main() {
W=${1:-runs/frontier}
VS=${VLA_STEER:-.venv/bin/vla-steer}
D=${DEMOS:-runs/presets-tiny-vla-default/demos}
SAE=interp/models/checkpoints/tiny-vla-default-saes/l2-instruction-topk32
mkdir -p "$W"
[ -d "$D" ] || { echo "$D: no demos; run steering/presets/tiny-vla-default/build.sh first (step 1 collects them)" >&2; exit 2; }
cp benchmarks/frontier/speed_frontier.yaml "$W/"
cp steering/presets/tiny-vla-default/faster_L0.safetensors "$W/faster_l0.safetensors"   # the first faster preset's direction
ln -sfn "$(pwd)/$SAE" "$W/sae_l2"
# token space: the demo's "fast" cluster (steering/demo/stages.py: knn, 20 neurons, its synonyms)
$VS clusters --model tiny-vla-default --concept fast,quickly,rapidly,swiftly --method knn --size 20 --no-figure --quiet --out "$W/fast.yaml"
# probe: speed style, every layer and position kind; its direction file is the most selective site
$VS probe --model tiny-vla-default --demos "$D" --labels speed --out "$W/probe" --quiet
# residual mean difference and the SAE's contrastive feature ranking at the SAE's site
$VS site-vectors --model tiny-vla-default --concept faster_l2 --layer 2 --positions instruction --phase prefill --stride 4 \
  --a $D/close_drawer_quickly.hdf5 --a $D/stove_off_quickly.hdf5 --a $D/bowl_front_of_plate_quickly.hdf5 \
  --b $D/close_drawer_default.hdf5 --b $D/stove_off_default.hdf5 --b $D/bowl_front_of_plate_default.hdf5 \
  --sae $SAE --out "$W/faster_l2.safetensors" --quiet          # prints the top features: 254 first
$VS experiment run "$W/speed_frontier.yaml" --out "$W/speed" --workers 2 --batch 32
$VS frontier "$W/speed" --out "$W/speed"
$VS report "$W/speed"
}
# the body runs from a function, so that an edit to this file while it runs cannot change what runs
main "$@"
