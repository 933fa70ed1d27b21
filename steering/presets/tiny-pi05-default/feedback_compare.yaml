# Feedback-set strength beside the fixed faster preset on the tasks where the fixed alpha loses
# most successes (benchmarks/RESULTS.md, "Strength set by feedback"): the faster direction with
# alpha set each step so the end effector moves at 1.4x the unsteered speed (reference: close_drawer's
# and open_drawer's unsteered displacement per step in the held-out run, about 9.6 mm), never above
# the alpha faster.yaml first shipped with (2.0). Gains scaled from the tiny VLA's by the ratio of the two presets' alphas.
name: feedback_compare
model: tiny-pi05-default
tasks: [close_drawer, open_drawer]
episodes: 30
seed: 40000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: spec, file: faster.yaml, alpha: 2.0}
  - {name: feedback, type: feedback_vector, vectors: faster.safetensors, expert: action, layer: 1, steps: all, reference: 0.0096, target_ratio: 1.4, alpha_max: 2.0, kp: 5.0, ki: 1.25, window: 3, alpha_init: 1.0}
