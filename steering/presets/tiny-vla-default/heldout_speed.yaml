# Held-out measurement of faster / slower (PROVENANCE.md): every task, on seeds the directions were
# neither derived nor tuned on (close_drawer, stove_off and bowl_front_of_plate were the derivation
# tasks), default-style instructions, each preset beside a random direction of its own norm at its
# own site and the height direction at its own site and norm. Seeds 50000..: the first presets'
# held-out seeds (20000..) showed where those failed, which chose the block-1 site of these.
name: heldout_speed
model: tiny-vla-default
tasks: [open_drawer, close_drawer, stove_on, stove_off, bowl_on_plate, bowl_front_of_plate, bowl_behind_plate]
episodes: 30
seed: 50000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: spec, file: faster.yaml}
  - {name: faster_random, type: random_vector, matched_to: faster, seed: 1}
  - {name: faster_height, type: other_vector, vectors: higher_L1_instruction.safetensors, matched_to: faster}
  - {name: slower, type: spec, file: slower.yaml}
  - {name: slower_random, type: random_vector, matched_to: slower, seed: 1}
  - {name: slower_height, type: other_vector, vectors: higher_L1_instruction.safetensors, matched_to: slower}
