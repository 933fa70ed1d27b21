# The slower alpha, on every task: slower.yaml's first alpha (0.625) moved speed by less than -30 %
# on five tasks on seeds 20000..; the two larger alphas of tune_speed.yaml on every task at those
# seeds, beside the first; steer-spec's rule picks 0.75 from it, which heldout_slower.yaml does not
# bear out on seeds 50000.. (not shipped).
name: tune_slower
model: tiny-pi05-default
tasks: [open_drawer, close_drawer, stove_on, stove_off, bowl_on_plate, bowl_front_of_plate, bowl_behind_plate]
episodes: 30
seed: 20000
max_steps: 300
gifs: 0
family: {metrics: [displacement_per_step, success], baselines: [unsteered], correction: holm}
conditions:
  - {name: unsteered, type: unsteered}
  - {name: slower, type: spec, file: slower.yaml, alpha: [0.625, 0.75, 0.875]}
