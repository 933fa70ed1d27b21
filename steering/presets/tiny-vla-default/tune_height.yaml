# Alpha sweep of the height direction on the derivation task (build.sh step 3).
name: tune_height
model: tiny-vla-default
tasks: [bowl_front_of_plate]
episodes: 8
seed: 7000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: higher, type: vector, vectors: higher.safetensors, layer: 1, positions: state, phase: prefill, alpha: [2.0, 3.0, 4.0, 6.0]}
