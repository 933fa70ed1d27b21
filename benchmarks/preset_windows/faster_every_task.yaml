# The shipped faster direction (after block 1, instruction positions, prefill) at three alphas on
# every task, tuning seeds (benchmarks/preset_windows/build.sh replaces PRESETS/ with the presets' folder).
name: faster_every_task
model: tiny-vla-default
tasks: [open_drawer, close_drawer, stove_on, stove_off, bowl_on_plate, bowl_front_of_plate, bowl_behind_plate]
episodes: 30
seed: 20000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: vector, vectors: PRESETS/faster.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: [3.0, 4.0, 5.0]}
