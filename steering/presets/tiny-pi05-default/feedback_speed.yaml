type: feedback_vector
vectors: faster.safetensors
method: residual
layer: 1
expert: action
steps: all
positions: all
phase: every_step
reference: 0.0096
target_ratio: 1.4
alpha_max: 2.0
kp: 2.0
ki: 0.5
kd: 0.0
window: 4
every: plan
alpha_init: 1.0
model: tiny-pi05-default
weights_sha256: e243c410ec636e66c0bd3ba426aff7b7d74a8cb190036b5ee3fb639ce25f1195
description: 'The faster direction in the action expert with its alpha set once per planned chunk
  (every: plan, 4 actions) by a PI controller that holds the end effector at 1.4x the unsteered
  speed, alpha in [-2, 2] (the alpha faster.yaml first shipped with). reference: the unsteered displacement_per_step of
  close_drawer and open_drawer (seeds 20000.., 30 episodes each, max_steps 300); for another task
  measure its unsteered run and override it ({type: spec, file: feedback_speed.yaml, reference: ...}).
  Gains chosen on close_drawer, stove_off and bowl_front_of_plate, seeds 41000.. (feedback_tune.yaml).
  On held-out tasks it lands on the fixed alphas'' frontier, not above it (feedback_frontier.yaml).'
