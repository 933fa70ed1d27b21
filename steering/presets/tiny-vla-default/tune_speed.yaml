# Alpha sweep of the speed directions on the derivation tasks (build.sh step 3).
name: tune_speed
model: tiny-vla-default
tasks: [close_drawer, stove_off, bowl_front_of_plate]
episodes: 8
seed: 7000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: vector, vectors: faster.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: [2.0, 3.0, 4.0, 5.0, 6.0]}
  - {name: slower, type: vector, vectors: slower.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: [1.0, 2.0, 3.0, 4.0]}
