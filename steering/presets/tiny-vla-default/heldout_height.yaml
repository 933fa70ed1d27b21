# Held-out measurement of higher (PROVENANCE.md): the three bowl tasks (bowl_front_of_plate was its
# derivation task) on seeds it was neither derived nor tuned on, default-style instructions, beside a
# random direction of its norm at its site and the speed direction at its site and norm.
name: heldout_height
model: tiny-vla-default
tasks: [bowl_on_plate, bowl_front_of_plate, bowl_behind_plate]
episodes: 30
seed: 20000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: higher, type: spec, file: higher.yaml}
  - {name: higher_random, type: random_vector, matched_to: higher, seed: 1}
  - {name: higher_speed, type: other_vector, vectors: faster_L1_state.safetensors, matched_to: higher}
