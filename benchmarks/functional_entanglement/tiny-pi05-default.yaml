# Functional entanglement on the tiny pi0.5 (benchmarks/functional_entanglement/build.sh copies this
# beside the directions it derives). Five concept directions at one site (the action expert's residual
# after block 1 at every denoising step and chunk position: where the speed presets act): faster
# (quickly - default) and higher (high - default) as prompt contrasts on the same frames (the presets'
# own directions), open (open_drawer - close_drawer), on (stove_on - stove_off) and front
# (bowl_front_of_plate - bowl_behind_plate) as demo contrasts (seed 100). Each is steered at 0.5, 1
# and 2 times its own mean difference (faster's preset: 1) on close_drawer, stove_off and
# bowl_behind_plate, default-style instructions, seeds no direction was derived on; every episode
# records every concept's read-out. A random direction of each one's norm at alpha 1 is the null. The
# family of tests (every concept steered x every concept's read-out x alpha, Holm) is declared in
# steering/experiment/functional.py.
name: functional_entanglement
model: tiny-pi05-default
tasks: [close_drawer, stove_off, bowl_behind_plate]
episodes: 30
seed: 50000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: vector, vectors: vectors/faster.safetensors, layer: 1, expert: action, steps: all, positions: all, phase: every_step, alpha: [0.5, 1, 2]}
  - {name: higher, type: vector, vectors: vectors/higher.safetensors, layer: 1, expert: action, steps: all, positions: all, phase: every_step, alpha: [0.5, 1, 2]}
  - {name: open, type: vector, vectors: vectors/open.safetensors, layer: 1, expert: action, steps: all, positions: all, phase: every_step, alpha: [0.5, 1, 2]}
  - {name: "on", type: vector, vectors: vectors/on.safetensors, layer: 1, expert: action, steps: all, positions: all, phase: every_step, alpha: [0.5, 1, 2]}
  - {name: front, type: vector, vectors: vectors/front.safetensors, layer: 1, expert: action, steps: all, positions: all, phase: every_step, alpha: [0.5, 1, 2]}
  - {name: faster_random, type: random_vector, vectors: vectors/faster.safetensors, layer: 1, expert: action, steps: all, positions: all, phase: every_step, alpha: 1, seed: 1}
  - {name: higher_random, type: random_vector, vectors: vectors/higher.safetensors, layer: 1, expert: action, steps: all, positions: all, phase: every_step, alpha: 1, seed: 1}
  - {name: open_random, type: random_vector, vectors: vectors/open.safetensors, layer: 1, expert: action, steps: all, positions: all, phase: every_step, alpha: 1, seed: 1}
  - {name: on_random, type: random_vector, vectors: vectors/on.safetensors, layer: 1, expert: action, steps: all, positions: all, phase: every_step, alpha: 1, seed: 1}
  - {name: front_random, type: random_vector, vectors: vectors/front.safetensors, layer: 1, expert: action, steps: all, positions: all, phase: every_step, alpha: 1, seed: 1}
