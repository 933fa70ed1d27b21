# The alpha tune_slower.yaml chose (0.75, on seeds 20000..), held out: every task on seeds that chose
# nothing, beside a random direction of its norm at its site and the height direction at its site
# and norm. Not shipped: here it loses a third of the successes, about what the height direction
# loses at its norm (PROVENANCE.md); slower.yaml keeps 0.625.
name: heldout_slower
model: tiny-pi05-default
tasks: [open_drawer, close_drawer, stove_on, stove_off, bowl_on_plate, bowl_front_of_plate, bowl_behind_plate]
episodes: 30
seed: 50000
max_steps: 300
gifs: 0
family: {metrics: [displacement_per_step, success], baselines: [unsteered], correction: holm}
conditions:
  - {name: unsteered, type: unsteered}
  - {name: slower, type: spec, file: slower.yaml, alpha: 0.75}
  - {name: slower_random, type: random_vector, matched_to: slower, seed: 1}
  - {name: slower_height, type: other_vector, vectors: higher_L1.safetensors, matched_to: slower}
