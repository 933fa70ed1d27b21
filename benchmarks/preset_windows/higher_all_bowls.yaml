# A height direction derived on all three bowl tasks, at two sites after block 1, beside the shipped
# higher preset (derived on bowl_front_of_plate alone), tuning seeds (build.sh derives the directions
# beside this file and replaces PRESETS/ with the presets' folder).
name: higher_all_bowls
model: tiny-vla-default
tasks: [bowl_on_plate, bowl_front_of_plate, bowl_behind_plate]
episodes: 8
seed: 7000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: higher_state, type: vector, vectors: higher_state.safetensors, layer: 1, positions: state, phase: prefill, alpha: [1.0, 2.0, 3.0, 4.0]}
  - {name: higher_instruction, type: vector, vectors: higher_instruction.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: [1.0, 2.0, 3.0, 4.0]}
  - {name: shipped_higher, type: spec, file: PRESETS/higher.yaml}
