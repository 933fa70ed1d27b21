# Held-out measurement of faster / slower (PROVENANCE.md): tasks and seeds the directions were
# neither derived nor tuned on, default-style instructions, each preset beside a random direction
# of its own norm at its own site.
name: heldout_speed
model: tiny-vla-default
tasks: [stove_on, bowl_on_plate]
episodes: 30
seed: 20000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: spec, file: faster.yaml}
  - {name: faster_random, type: random_vector, matched_to: faster, seed: 1}
  - {name: slower, type: spec, file: slower.yaml}
  - {name: slower_random, type: random_vector, matched_to: slower, seed: 1}
