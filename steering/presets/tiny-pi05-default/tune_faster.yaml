# The faster alpha: the two candidates of the finer grid and the feedback frontier
# (tune_speed_fine.yaml, feedback_frontier.yaml: seeds 40000..) on every task, seeds 20000.., beside
# the controls at each; steer-spec picks from it. heldout_faster.yaml reports the pick on seeds 50000..
name: tune_faster
model: tiny-pi05-default
tasks: [open_drawer, close_drawer, stove_on, stove_off, bowl_on_plate, bowl_front_of_plate, bowl_behind_plate]
episodes: 30
seed: 20000
max_steps: 300
gifs: 0
family: {metrics: [displacement_per_step, success], baselines: [unsteered], correction: holm}
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: spec, file: faster.yaml, alpha: [1.0, 1.5]}
  - {name: faster_random, type: random_vector, matched_to: faster, seed: 1}
  - {name: faster_height, type: other_vector, vectors: higher_L1.safetensors, matched_to: faster}
