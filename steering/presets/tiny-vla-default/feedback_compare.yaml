# Feedback-set strength beside fixed alphas (benchmarks/RESULTS.md, "Strength set by feedback"):
# the block-0 faster direction (faster_L0.safetensors, the first faster preset's) at its fixed alpha,
# at twice it, and with alpha set each step by feedback_speed.yaml's controller (from that alpha, and
# from zero).
name: feedback_compare
model: tiny-vla-default
tasks: [stove_on]
episodes: 12
seed: 30000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: faster, type: vector, vectors: faster_L0.safetensors, layer: 0, positions: instruction, phase: prefill, alpha: 8.0}
  - {name: faster_2x, type: vector, vectors: faster_L0.safetensors, layer: 0, positions: instruction, phase: prefill, alpha: 16.0}
  - {name: feedback, type: spec, file: feedback_speed.yaml}
  - {name: feedback_from_zero, type: feedback_vector, vectors: faster_L0.safetensors, layer: 0, positions: instruction, phase: prefill, reference: 0.01035, target_ratio: 1.4, alpha_max: 16.0, kp: 20.0, ki: 5.0, window: 3}
