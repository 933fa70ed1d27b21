# A finer alpha grid for the faster direction, on the feedback frontier's tasks and seeds
# (feedback_frontier.yaml: open_drawer, stove_on, bowl_on_plate, seeds 40000..), where alpha 1 and
# 1.5 kept more success than the shipped alpha 2. These seeds choose the alpha, so the held-out
# report of the chosen alpha runs on heldout_speed.yaml's seeds (20000..), which chose nothing.
name: tune_speed_fine
model: tiny-pi05-default
tasks: [open_drawer, stove_on, bowl_on_plate]
episodes: 30
seed: 40000
max_steps: 300
gifs: 0
family: {metrics: [displacement_per_step, success], baselines: [unsteered], correction: holm}
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: spec, file: faster.yaml, alpha: [1.0, 1.25, 1.5]}
