# Feedback-set strength on the frontier beside fixed alphas (benchmarks/RESULTS.md, "Strength set by
# feedback on the frontier"): the block-0 faster direction (faster_L0.safetensors, the first faster
# preset's) at six fixed alphas and under feedback_speed.yaml's controller at four targets, on three
# tasks that derived nothing.
name: vla_feedback_frontier
model: tiny-vla-default
tasks: [open_drawer, stove_on, bowl_on_plate]
episodes: 30
seed: 40000
max_steps: 300
gifs: 0
family: {metrics: [displacement_per_step, success], baselines: [unsteered], correction: holm}
conditions:
  - {name: unsteered, type: unsteered}
  - {name: fixed, type: vector, vectors: faster_L0.safetensors, layer: 0, positions: instruction, phase: prefill, alpha: [2.0, 4.0, 6.0, 8.0, 10.0, 12.0]}
  - {name: feedback_1.2, type: spec, file: feedback_speed.yaml, reference: 0.0105, target_ratio: 1.2}
  - {name: feedback_1.4, type: spec, file: feedback_speed.yaml, reference: 0.0105, target_ratio: 1.4}
  - {name: feedback_1.6, type: spec, file: feedback_speed.yaml, reference: 0.0105, target_ratio: 1.6}
  - {name: feedback_1.8, type: spec, file: feedback_speed.yaml, reference: 0.0105, target_ratio: 1.8}
