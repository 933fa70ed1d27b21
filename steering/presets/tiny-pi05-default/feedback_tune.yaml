# Gains of the once-per-plan speed controller (feedback_speed.yaml), on the derivation tasks and
# tuning seeds 41000..; beside the fixed alpha of faster.yaml's first release (2.0) and the
# every-step controller of feedback_compare.yaml.
name: pi05_feedback_tune
model: tiny-pi05-default
tasks: [close_drawer, stove_off, bowl_front_of_plate]
episodes: 8
seed: 41000
max_steps: 300
gifs: 0
family: {metrics: [displacement_per_step, success], baselines: [unsteered], correction: holm}
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: spec, file: faster.yaml, alpha: 2.0}
  - {name: fb_step, type: feedback_vector, vectors: faster.safetensors, expert: action, layer: 1, steps: all, reference: 0.0096, target_ratio: 1.4, alpha_max: 2.0, kp: 5.0, ki: 1.25, window: 3, alpha_init: 1.0}
  - {name: fb_plan_k1, type: feedback_vector, vectors: faster.safetensors, expert: action, layer: 1, steps: all, reference: 0.0096, target_ratio: 1.4, alpha_max: 2.0, kp: 1.0, ki: 0.25, window: 4, every: plan, alpha_init: 1.0}
  - {name: fb_plan_k2, type: feedback_vector, vectors: faster.safetensors, expert: action, layer: 1, steps: all, reference: 0.0096, target_ratio: 1.4, alpha_max: 2.0, kp: 2.0, ki: 0.5, window: 4, every: plan, alpha_init: 1.0}
  - {name: fb_plan_k4, type: feedback_vector, vectors: faster.safetensors, expert: action, layer: 1, steps: all, reference: 0.0096, target_ratio: 1.4, alpha_max: 2.0, kp: 4.0, ki: 1.0, window: 4, every: plan, alpha_init: 1.0}
