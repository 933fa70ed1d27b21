#!/usr/bin/env bash
# Functional entanglement: steer each of five concepts (faster, higher, open, on, front) at the site
# where a model's speed presets act and read every concept's behaviour, beside the directions' |cos|
# (steering/experiment/functional.py says what is measured and which tests are corrected together).
# From the repository root:
#   bash benchmarks/functional_entanglement/build.sh MODEL [WORK_DIR]   # tiny-vla-default | tiny-pi05-default
# MODEL_DIR=DIR runs the recipe on other weights of the same kind (a replication: the tiny VLA
# retrained with another seed). Every direction comes from scripted-expert demos on seed 100 (the
# presets' derivation seed): open, on and front from the demos of their two poles; faster and higher
# the way the presets' own were made (on the shipped tiny VLA they are those files bit for bit; on the
# tiny pi0.5 equal to within 2e-7, the float summation order of another thread count).
# The run uses seeds 50000.., on which no direction was derived.
# SAE=DIR (an SAELens directory trained at the same site: benchmarks/paper_question/build.sh makes
# them, the encoder-only fine-tune on the tiny VLA, one from scratch at the tiny pi0.5's action
# expert) steers the SAE's directions instead: each concept's top feature's decoder row, and its top
# five's, pushed as hard as the residual direction (benchmarks/functional_entanglement/<model>-sae.yaml);
# its default WORK_DIR is runs/functional-entanglement/<model>-sae.
# PROBE=1 (tiny-vla-default only) steers linear probes' directions instead: for each concept a probe
# of its label (speed, height, or the task for open, on, front) on its two poles' demos, the
# probe's direction towards the positive pole, pushed as hard as the residual direction
# (benchmarks/functional_entanglement/tiny-vla-default-probe.yaml; WORK_DIR runs/functional-entanglement/<model>-probe).
# CLUSTERS=1 (tiny-vla-default only) steers the token-space baseline (Häon et al.) instead: each
# concept's 20 FFN neurons nearest its words in token space, set to a constant
# (benchmarks/functional_entanglement/tiny-vla-default-clusters.yaml; WORK_DIR
# runs/functional-entanglement/<model>-clusters); it derives no demos or directions.
set -euo pipefail
main() {
M=${1:?"usage: build.sh tiny-vla-default|tiny-pi05-default [WORK_DIR]"}
VARIANT=${SAE:+-sae}; [ -n "${PROBE:-}" ] && VARIANT=-probe; [ -n "${CLUSTERS:-}" ] && VARIANT=-clusters
CHOSEN=0; for v in "${SAE:-}" "${PROBE:-}" "${CLUSTERS:-}"; do [ -n "$v" ] && CHOSEN=$((CHOSEN + 1)); done
[ $CHOSEN -le 1 ] || { echo "SAE, PROBE and CLUSTERS: choose one" >&2; exit 2; }
SPEC=benchmarks/functional_entanglement/$M$VARIANT.yaml
W=${2:-runs/functional-entanglement/$M$VARIANT}
SAE_OPTIONS=(); [ -n "${SAE:-}" ] && SAE_OPTIONS=(--sae "$SAE" --sae-top-k 5)
VS=${VLA_STEER:-.venv/bin/vla-steer}
WEIGHTS=${MODEL_DIR:-$M}
D=$W/demos
case $M in
  tiny-vla-default) SITE=(--layer 1 --positions instruction --phase prefill --stride 4) ;;
  tiny-pi05-default) SITE=(--expert action --layer 1 --stride 10) ;;
  *) echo "$M: expected tiny-vla-default or tiny-pi05-default" >&2; exit 2 ;;
esac
[ -f "$SPEC" ] || { echo "$SPEC: no such spec (PROBE=1 and CLUSTERS=1 run on tiny-vla-default only)" >&2; exit 2; }
if [ -n "${CLUSTERS:-}" ]; then  # each concept's cluster by its words, then the run
  mkdir -p "$W/clusters"
  for pair in faster:fast,quickly,rapidly,swiftly higher:high,up,lift,raise open:open,opened,ajar,pull \
              on:on,lit,burning,hot front:front,ahead,forward,before; do
    IFS=: read -r concept words <<< "$pair"
    [ -f "$W/clusters/$concept.yaml" ] || $VS clusters --model "$WEIGHTS" --concept "$words" --method knn --size 20 \
      --no-figure --quiet --out "$W/clusters/$concept.yaml"
  done
  run_and_read
  return
fi
mkdir -p "$D" "$W/vectors"
demo() {  # task style
  [ -f "$D/${1}_$2.hdf5" ] || { s=$2; [ "$s" = default ] && s=""
    $VS collect --task "$1" --style "$s" --episodes 8 --seed 100 --image-size 64 --quiet --out "$D/${1}_$2.hdf5"; }
}
vectors() {  # concept site-vectors options... (kept on a rerun)
  local concept=$1; shift
  [ -f "$W/vectors/$concept.safetensors" ] ||
    $VS site-vectors --model "$WEIGHTS" --concept "$concept" "${SITE[@]}" "$@" "${SAE_OPTIONS[@]}" --out "$W/vectors/$concept.safetensors" --quiet
}
# 1. demos: each pole of the three task concepts, and the presets' derivation demos
for task in open_drawer close_drawer stove_on stove_off bowl_front_of_plate bowl_behind_plate; do demo $task default; done
for task in close_drawer stove_off bowl_front_of_plate; do demo $task quickly; done
demo bowl_front_of_plate high
# 2. the directions at the site
SPEED=(close_drawer stove_off bowl_front_of_plate)
if [ "$M" = tiny-vla-default ]; then  # demo contrasts: styled minus default demos
  vectors faster $(printf -- "--a $D/%s_quickly.hdf5 " "${SPEED[@]}") $(printf -- "--b $D/%s_default.hdf5 " "${SPEED[@]}")
  vectors higher --a "$D/bowl_front_of_plate_high.hdf5" --b "$D/bowl_front_of_plate_default.hdf5"
else  # prompt contrasts: the same default demos under two instructions
  vectors faster --a-style quickly --b-style default $(printf -- "--a $D/%s_default.hdf5 " "${SPEED[@]}")
  vectors higher --a-style high --b-style default --a "$D/bowl_front_of_plate_default.hdf5"
fi
for pair in open:open_drawer:close_drawer on:stove_on:stove_off front:bowl_front_of_plate:bowl_behind_plate; do
  IFS=: read -r concept positive negative <<< "$pair"
  vectors $concept --a "$D/${positive}_default.hdf5" --b "$D/${negative}_default.hdf5"
done
# the probes (PROBE=1): each on a folder of its two poles' demos, at the site's layer
probe() {  # concept label demo...
  local concept=$1 label=$2; shift 2
  [ -f "$W/probes/$concept/$label.safetensors" ] && return
  mkdir -p "$W/probe_demos/$concept"
  for f in "$@"; do ln -sf "$(realpath "$D/$f.hdf5")" "$W/probe_demos/$concept/"; done
  $VS probe --model "$WEIGHTS" --demos "$W/probe_demos/$concept" --labels $label --layers 1 --stride 4 \
    --out "$W/probes/$concept" --quiet
}
if [ -n "${PROBE:-}" ]; then
  SPEED_DEMOS=(); for task in "${SPEED[@]}"; do SPEED_DEMOS+=("${task}_quickly" "${task}_default"); done
  probe faster speed "${SPEED_DEMOS[@]}"
  probe higher height bowl_front_of_plate_high bowl_front_of_plate_default
  probe open task open_drawer_default close_drawer_default
  probe on task stove_on_default stove_off_default
  probe front task bowl_front_of_plate_default bowl_behind_plate_default
fi
# 3. the run and its matrices
run_and_read
}
run_and_read() {  # the spec beside what it names, the run (it resumes where it stopped), its matrices
  sed "s|^model: .*|model: $WEIGHTS|" "$SPEC" > "$W/spec.yaml"
  $VS experiment run "$W/spec.yaml" --out "$W/run" --batch 16 --quiet
  $VS functional "$W/run"
}
# the body runs from a function, so that an edit to this file while it runs cannot change what runs
main "$@"
