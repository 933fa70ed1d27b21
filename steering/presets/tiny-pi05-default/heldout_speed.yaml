# Held-out measurement of faster / slower (PROVENANCE.md): every task on seeds the directions were
# neither derived nor tuned on (close_drawer, stove_off and bowl_front_of_plate were the derivation
# tasks), default-style instructions, each preset beside a random direction of its own norm at its
# own site and the height direction at its own site and norm. faster at alpha 2.0 and slower at
# 0.625, the alphas they were first shipped and reported at (slower still ships at 0.625); faster's
# alpha now is measured by heldout_faster.yaml.
name: heldout_speed
model: tiny-pi05-default
tasks: [open_drawer, close_drawer, stove_on, stove_off, bowl_on_plate, bowl_front_of_plate, bowl_behind_plate]
episodes: 30
seed: 20000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: spec, file: faster.yaml, alpha: 2.0}
  - {name: faster_random, type: random_vector, matched_to: faster, seed: 1}
  - {name: faster_height, type: other_vector, vectors: higher_L1.safetensors, matched_to: faster}
  - {name: slower, type: spec, file: slower.yaml, alpha: 0.625}
  - {name: slower_random, type: random_vector, matched_to: slower, seed: 1}
  - {name: slower_height, type: other_vector, vectors: higher_L1.safetensors, matched_to: slower}
