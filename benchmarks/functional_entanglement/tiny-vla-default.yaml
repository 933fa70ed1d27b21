# Functional entanglement on the tiny VLA (benchmarks/functional_entanglement/build.sh copies this
# beside the directions it derives). Five concept directions at one site (the residual after block 1,
# instruction positions, prefill: where the speed presets act), each the mean difference between its
# two poles' demos (seed 100): faster (quickly - default), higher (high - default), open
# (open_drawer - close_drawer), on (stove_on - stove_off), front (bowl_front_of_plate -
# bowl_behind_plate). Each is steered at 1, 2 and 4 times its own mean difference on the three tasks
# that hold the negative pole of a task concept (close_drawer, stove_off, bowl_behind_plate), with
# default-style instructions, on seeds no direction was derived on; every episode records every
# concept's read-out. A random direction of each one's norm at alpha 4 is the null. The family of
# tests (every concept steered x every concept's read-out x alpha, Holm) is declared in
# steering/experiment/functional.py.
name: functional_entanglement
model: tiny-vla-default
tasks: [close_drawer, stove_off, bowl_behind_plate]
episodes: 30
seed: 50000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: vector, vectors: vectors/faster.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: higher, type: vector, vectors: vectors/higher.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: open, type: vector, vectors: vectors/open.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "on", type: vector, vectors: vectors/on.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: front, type: vector, vectors: vectors/front.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: faster_random, type: random_vector, vectors: vectors/faster.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: 4, seed: 1}
  - {name: higher_random, type: random_vector, vectors: vectors/higher.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: 4, seed: 1}
  - {name: open_random, type: random_vector, vectors: vectors/open.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: 4, seed: 1}
  - {name: on_random, type: random_vector, vectors: vectors/on.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: 4, seed: 1}
  - {name: front_random, type: random_vector, vectors: vectors/front.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: 4, seed: 1}
