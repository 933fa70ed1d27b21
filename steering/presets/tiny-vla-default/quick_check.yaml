# A one-minute look at the faster preset (README): two tasks, 10 paired episodes, beside a random
# direction of its norm at its site. heldout_speed.yaml is the full measurement (every task, 30 each).
name: quick_check
model: tiny-vla-default
tasks: [stove_on, bowl_on_plate]
episodes: 10
seed: 20000
max_steps: 300
gifs: 1
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: spec, file: faster.yaml}
  - {name: faster_random, type: random_vector, matched_to: faster, seed: 1}
