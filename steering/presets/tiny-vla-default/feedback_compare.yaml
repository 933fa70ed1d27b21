# Feedback-set strength beside fixed alphas (benchmarks/RESULTS.md, "Strength set by feedback"):
# the faster direction at a fixed alpha, at twice it, and with alpha set each step by
# feedback_speed.yaml's controller (from faster.yaml's alpha, and from zero).
name: feedback_compare
model: tiny-vla-default
tasks: [stove_on]
episodes: 12
seed: 30000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: spec, file: faster.yaml}
  - {name: faster_2x, type: spec, file: faster.yaml, alpha: 16.0}
  - {name: feedback, type: spec, file: feedback_speed.yaml}
  - {name: feedback_from_zero, type: feedback_vector, vectors: faster.safetensors, layer: 0, positions: instruction, phase: prefill, reference: 0.01035, target_ratio: 1.4, alpha_max: 16.0, kp: 20.0, ki: 5.0, window: 3}
