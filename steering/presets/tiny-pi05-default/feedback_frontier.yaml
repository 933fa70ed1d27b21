# Feedback-set strength on the frontier beside fixed alphas (benchmarks/RESULTS.md, "Strength set by
# feedback on the frontier"): the faster direction at five fixed alphas and under the once-per-plan
# controller of feedback_speed.yaml at four targets, on three tasks that derived nothing.
name: pi05_feedback_frontier
model: tiny-pi05-default
tasks: [open_drawer, stove_on, bowl_on_plate]
episodes: 30
seed: 40000
max_steps: 300
gifs: 0
family: {metrics: [displacement_per_step, success], baselines: [unsteered], correction: holm}
conditions:
  - {name: unsteered, type: unsteered}
  - {name: fixed, type: spec, file: faster.yaml, alpha: [1.0, 1.5, 2.0, 2.5, 3.0]}
  - {name: feedback_1.4_max2, type: feedback_vector, vectors: faster.safetensors, expert: action, layer: 1, steps: all, reference: 0.0096, kp: 2.0, ki: 0.5, window: 4, every: plan, alpha_init: 1.0, target_ratio: 1.4, alpha_max: 2.0}
  - {name: feedback_1.2, type: feedback_vector, vectors: faster.safetensors, expert: action, layer: 1, steps: all, reference: 0.0096, kp: 2.0, ki: 0.5, window: 4, every: plan, alpha_init: 1.0, target_ratio: 1.2, alpha_max: 3.0}
  - {name: feedback_1.4, type: feedback_vector, vectors: faster.safetensors, expert: action, layer: 1, steps: all, reference: 0.0096, kp: 2.0, ki: 0.5, window: 4, every: plan, alpha_init: 1.0, target_ratio: 1.4, alpha_max: 3.0}
  - {name: feedback_1.6, type: feedback_vector, vectors: faster.safetensors, expert: action, layer: 1, steps: all, reference: 0.0096, kp: 2.0, ki: 0.5, window: 4, every: plan, alpha_init: 1.0, target_ratio: 1.6, alpha_max: 3.0}
  - {name: feedback_1.8, type: feedback_vector, vectors: faster.safetensors, expert: action, layer: 1, steps: all, reference: 0.0096, kp: 2.0, ki: 0.5, window: 4, every: plan, alpha_init: 1.0, target_ratio: 1.8, alpha_max: 3.0}
