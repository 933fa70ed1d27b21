#!/usr/bin/env bash
# The paper's open question: does its encoder-only SAE (a dictionary pretrained on the base LM,
# decoder frozen, encoder fine-tuned on VLA residuals) steer more cleanly than the raw residual
# direction, a fully fine-tuned SAE and one trained from scratch, at the site where the speed word
# is read (benchmarks/RESULTS.md, activation patching: the tiny VLA after block 1, the tiny pi0.5's
# knowledge expert after block 0, instruction positions)? And, on the tiny pi0.5, at the site its
# speed presets act on: the action expert after block 1, every denoising step, where no base-LM
# dictionary exists (an SAE trained from scratch on its residuals only). From the repository root:
#   bash benchmarks/paper_question/build.sh STUDY [WORK_DIR]   # tiny-vla-default | tiny-pi05-default | tiny-pi05-action
# SIZE=micro runs every step at sizes a test can run in minutes (tests/test_paper_question.py): its
# numbers mean nothing.
# MODEL=DIR runs a study's recipe on other weights of the same kind (a replication: the tiny VLA
# retrained with another seed), e.g. MODEL=runs/tiny-vla-seed1 build.sh tiny-vla-default runs/paper-question/seed1
# Every direction comes from the presets' derivation demos (close_drawer, stove_off,
# bowl_front_of_plate, seed 100, every style; steering/presets/tiny-vla-default/build.sh step 1
# collects them: scripted-expert data, the same for both models); the comparison runs on stove_on,
# bowl_on_plate and open_drawer, seeds 50000.. (held out).
set -euo pipefail
main() {
STUDY=${1:?"usage: build.sh tiny-vla-default|tiny-pi05-default|tiny-pi05-action [WORK_DIR]"}
W=${2:-runs/paper-question/$STUDY}
VS=${VLA_STEER:-.venv/bin/vla-steer}
PY=${PYTHON:-.venv/bin/python}
D=${DEMOS:-runs/presets-tiny-vla-default/demos}
SEEDS=${SAE_SEEDS:-"0 1 2"}
M=$STUDY
case ${SIZE:=full} in
  full) HELD=2; SENTENCES=1500; BASE_EPOCHS=4; EPOCHS=10; D_SAE=256; FRAMES=200 ;;
  micro) HELD=1; SENTENCES=60; BASE_EPOCHS=1; EPOCHS=1; D_SAE=64; FRAMES=6 ;;
  *) echo "SIZE=$SIZE: expected full or micro" >&2; exit 2 ;;
esac
case $STUDY in
  tiny-vla-default) L=1; BASE=base-lm ;;
  tiny-pi05-default) L=0; BASE=interp/models/checkpoints/tiny-pi05-default/base_lm ;;
  tiny-pi05-action) M=tiny-pi05-default; L=1 ;;
  *) echo "$STUDY: expected tiny-vla-default, tiny-pi05-default or tiny-pi05-action" >&2; exit 2 ;;
esac
M=${MODEL:-$M}
[ -d "$D" ] || { echo "$D: no demos; run steering/presets/tiny-vla-default/build.sh first (step 1 collects them)" >&2; exit 2; }
# the stores and the probe read the whole directory: it must hold the derivation demos and nothing else
EXPECTED="bowl_front_of_plate_default.hdf5 bowl_front_of_plate_high.hdf5 bowl_front_of_plate_quickly.hdf5
bowl_front_of_plate_slowly.hdf5 close_drawer_default.hdf5 close_drawer_quickly.hdf5 close_drawer_slowly.hdf5
stove_off_default.hdf5 stove_off_quickly.hdf5 stove_off_slowly.hdf5"
FOUND=$(cd "$D" && LC_ALL=C ls -A | tr '\n' ' ')
[ "$FOUND" = "$(echo $EXPECTED) " ] || {
  echo "$D holds: $FOUND" >&2
  echo "expected exactly the derivation demos (steering/presets/tiny-vla-default/build.sh step 1): $(echo $EXPECTED)" >&2
  exit 2
}
mkdir -p "$W/acts" "$W/saes" "$W/eval"
# collect --suite resumes: a file collected with these settings is kept, a missing or partial one redone
$VS collect --suite default --episodes $HELD --seed 5000 --image-size 64 --quiet --out "$W/heldout_demos"
# the two runs every study ends with: the pre-registered comparison and the prompt reference, then the page
finish() {
  $VS experiment run "$W/comparison.yaml" --out "$W/comparison" --workers 2 --batch 32 --quiet
  $VS experiment run "$W/prompt.yaml" --out "$W/prompt" --workers 2 --batch 32 --quiet
  $VS frontier "$W/comparison" --out "$W/comparison" > "$W/comparison/frontier.md"
  $VS findings "$W" --out "$W/findings.md"   # docs/findings.md: vla-steer findings STUDY... --out docs/findings.md
}
if [ "$STUDY" = tiny-pi05-action ]; then
  # 1. the action expert's residual during denoising (every step and chunk position, each frame's
  #    chunk from the noise its rollout would draw): the derivation demos, and the held-out store
  A=(--model $M --layer $L --expert action --positions all --dtype float32 --quiet)
  $VS activations "${A[@]}" --demos "$D" --stride 16 --out "$W/acts/vla.h5"
  $VS activations "${A[@]}" --demos "$W/heldout_demos" --stride 16 --out "$W/acts/heldout.h5"
  # 2. three seeds of a TopK SAE (k 32, 256 latents) trained from scratch on those residuals
  for s in $SEEDS; do
    [ -f "$W/saes/scratch_s$s/cfg.json" ] || $VS sae pretrain --acts "$W/acts/vla.h5" --out "$W/saes/scratch_s$s" \
      --d-sae $D_SAE --architecture topk --k 32 --epochs $EPOCHS --seed $s --quiet
    [ -f "$W/eval/scratch_s$s.json" ] || $VS sae eval --sae "$W/saes/scratch_s$s" --acts "$W/acts/heldout.h5" \
      --out "$W/eval/scratch_s$s.json" --quiet
  done
  # 3. the presets' directions (the same frames and noise under "quickly" / "high" and the default
  #    instruction), with the seed-0 SAE's latent difference (its top feature, one and five decoder rows)
  DEFAULT=(--a "$D/close_drawer_default.hdf5" --a "$D/stove_off_default.hdf5" --a "$D/bowl_front_of_plate_default.hdf5")
  S=(--model $M --layer $L --expert action --b-style default --stride 10 --quiet)
  $VS site-vectors "${S[@]}" --concept faster --a-style quickly "${DEFAULT[@]}" --sae "$W/saes/scratch_s0" --sae-top-k 5 --out "$W/faster.safetensors"
  $VS site-vectors "${S[@]}" --concept higher --a-style high --a "$D/bowl_front_of_plate_default.hdf5" --out "$W/higher.safetensors"
  # 4. the pre-registered spec, the runs, the page
  $PY benchmarks/paper_question/write_spec.py "$W" $STUDY "$M" --size $SIZE
  finish
  exit 0
fi
# 1. residuals: the base LM on its text corpus (every position), the VLA on the derivation demos
#    (instruction positions), and a held-out store for the evaluation (two demos of every task)
[ -f "$W/corpus.txt" ] || $PY -c "from interp.models import build_corpus; print('\n'.join(build_corpus(seed=1, n_sentences=$SENTENCES)))" > "$W/corpus.txt"
$VS activations --model $BASE --text "$W/corpus.txt" --layer $L --positions all --dtype float32 --out "$W/acts/base.h5" --quiet
$VS activations --model $M --demos "$D" --layer $L --positions instruction --stride 8 --dtype float32 --out "$W/acts/vla.h5" --quiet
$VS activations --model $M --demos "$W/heldout_demos" --layer $L --positions instruction --stride 8 --dtype float32 --out "$W/acts/heldout.h5" --quiet
# 2. three SAE seeds: a TopK SAE (k 32, 256 latents) pretrained on the base LM, then fine-tuned
#    three ways on the VLA's residuals: encoder only (the paper's), every parameter, from scratch
for s in $SEEDS; do
  [ -f "$W/saes/base_s$s/cfg.json" ] || $VS sae pretrain --acts "$W/acts/base.h5" --out "$W/saes/base_s$s" \
    --d-sae $D_SAE --architecture topk --k 32 --epochs $BASE_EPOCHS --seed $s --quiet
  for mode in encoder full scratch; do
    [ -f "$W/saes/${mode}_s$s/cfg.json" ] || $VS sae finetune --sae "$W/saes/base_s$s" --acts "$W/acts/vla.h5" \
      --out "$W/saes/${mode}_s$s" --mode $mode --k 32 --lr 1e-3 --epochs $EPOCHS --batch-size 256 --dead-feature-window 20 --seed $s --quiet
    [ -f "$W/eval/${mode}_s$s.json" ] || $VS sae eval --sae "$W/saes/${mode}_s$s" --acts "$W/acts/heldout.h5" \
      --model $M --demos "$W/heldout_demos" --frames $FRAMES --stride 5 --out "$W/eval/${mode}_s$s.json" --quiet
  done
done
# 3. directions at the site, quickly - default on the derivation demos: the residual mean
#    difference, and each seed-0 SAE's latent difference (its top feature; its top feature's and
#    its top five features' decoder rows added)
SPEED=(--a "$D/close_drawer_quickly.hdf5" --a "$D/stove_off_quickly.hdf5" --a "$D/bowl_front_of_plate_quickly.hdf5"
       --b "$D/close_drawer_default.hdf5" --b "$D/stove_off_default.hdf5" --b "$D/bowl_front_of_plate_default.hdf5")
$VS site-vectors --model $M --concept faster --layer $L --positions instruction --phase prefill --stride 4 "${SPEED[@]}" \
  --sae "$W/saes/encoder_s0" --sae "$W/saes/full_s0" --sae "$W/saes/scratch_s0" --sae-top-k 5 --out "$W/faster.safetensors" --quiet
# the other concept at the same site: the height direction (high - default), the off-target control
$VS site-vectors --model $M --concept higher --layer $L --positions instruction --phase prefill --stride 4 \
  --a "$D/bowl_front_of_plate_high.hdf5" --b "$D/bowl_front_of_plate_default.hdf5" --out "$W/higher.safetensors" --quiet
# the token-space baseline (Häon et al.): the "fast" cluster of FFN neurons by their top tokens; and
# the speed-style probe's direction at the site's layer (its most selective position kind there)
$VS clusters --model $M --concept fast,quickly,rapidly,swiftly --method knn --size 20 --no-figure --quiet --out "$W/fast.yaml"
$VS probe --model $M --demos "$D" --labels speed --layers $L --out "$W/probe" --quiet
# 4. the pre-registered spec (methods, alphas and the family of tests, written before any episode)
$PY benchmarks/paper_question/write_spec.py "$W" $STUDY "$M" --size $SIZE
finish
}
# the body runs from a function, so that an edit to this file while it runs cannot change what runs
main "$@"
