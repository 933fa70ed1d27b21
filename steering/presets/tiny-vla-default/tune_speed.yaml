# Alpha sweep of the speed directions on the derivation tasks (build.sh step 3).
name: tune_speed
model: tiny-vla-default
tasks: [close_drawer, stove_off, bowl_front_of_plate]
episodes: 6
seed: 7000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: vector, vectors: faster.safetensors, layer: 0, positions: instruction, phase: prefill, alpha: [4.0, 6.0, 8.0]}
  - {name: slower, type: vector, vectors: slower.safetensors, layer: 0, positions: instruction, phase: prefill, alpha: [4.0, 6.0, 8.0]}
