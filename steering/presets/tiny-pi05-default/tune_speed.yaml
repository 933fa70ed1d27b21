# Alpha sweep of the speed directions on the derivation tasks (build.sh step 3); the grid is the
# second one tried (the first, 0.5 / 1 / 1.5 / 2 for both: PROVENANCE.md).
name: tune_speed
model: tiny-pi05-default
tasks: [close_drawer, stove_off, bowl_front_of_plate]
episodes: 8
seed: 7000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: vector, vectors: faster.safetensors, expert: action, layer: 1, steps: all, alpha: [1.5, 2.0, 2.5, 3.0]}
  - {name: slower, type: vector, vectors: slower.safetensors, expert: action, layer: 1, steps: all, alpha: [0.5, 0.625, 0.75, 0.875]}
