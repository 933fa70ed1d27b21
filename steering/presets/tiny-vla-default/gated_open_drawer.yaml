# Does switching the push off in the policy's slow phases keep open_drawer, which the block-0 faster
# direction breaks at alpha 8 (benchmarks/RESULTS.md, "Strength set by feedback on the frontier")?
# The feedback frontier's seeds and steps; the gate that gated most on the derivation tasks
# (gated_tune.yaml).
name: gated_open_drawer
model: tiny-vla-default
tasks: [open_drawer]
episodes: 30
seed: 40000
max_steps: 300
gifs: 0
family: {metrics: [displacement_per_step, success], baselines: [unsteered], correction: holm}
conditions:
  - {name: unsteered, type: unsteered}
  - {name: fixed, type: vector, vectors: faster_L0.safetensors, layer: 0, positions: instruction, phase: prefill, alpha: 8.0}
  - {name: gated, type: feedback_vector, vectors: faster_L0.safetensors, layer: 0, positions: instruction, phase: prefill, reference: 0.01035, target_ratio: 1.0, alpha_max: 8.0, kp: 0.0, ki: 0.0, window: 3, alpha_init: 8.0, gate: 1.0}
