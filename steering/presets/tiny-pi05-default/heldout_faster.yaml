# Held-out measurement of faster.yaml (PROVENANCE.md): every task on seeds that neither derived the
# direction nor chose its alpha (tune_faster.yaml chose it on seeds 20000..), beside a random
# direction of its norm at its site and the height direction at its site and norm.
name: heldout_faster
model: tiny-pi05-default
tasks: [open_drawer, close_drawer, stove_on, stove_off, bowl_on_plate, bowl_front_of_plate, bowl_behind_plate]
episodes: 30
seed: 50000
max_steps: 300
gifs: 0
family: {metrics: [displacement_per_step, success], baselines: [unsteered], correction: holm}
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: spec, file: faster.yaml}
  - {name: faster_random, type: random_vector, matched_to: faster, seed: 1}
  - {name: faster_height, type: other_vector, vectors: higher_L1.safetensors, matched_to: faster}
