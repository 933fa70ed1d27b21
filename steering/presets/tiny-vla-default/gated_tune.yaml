# A fixed push switched off in the policy's own slow phases (feedback_vector with kp and ki 0 and a
# gate; benchmarks/RESULTS.md, "A push only in free motion"), on the derivation tasks and tuning
# seeds: the block-0 faster direction (faster_L0, the feedback frontier's) at alpha 10 always and gated
# at three speeds; the block-1 direction (faster.yaml's) at alphas 4 and 6 always and 6 gated at two.
name: gated_tune
model: tiny-vla-default
tasks: [close_drawer, stove_off, bowl_front_of_plate]
episodes: 8
seed: 7000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: fixed, type: vector, vectors: faster_L0.safetensors, layer: 0, positions: instruction, phase: prefill, alpha: 10.0}
  - {name: gated_0.5, type: feedback_vector, vectors: faster_L0.safetensors, layer: 0, positions: instruction, phase: prefill, reference: 0.01035, target_ratio: 1.0, alpha_max: 10.0, kp: 0.0, ki: 0.0, window: 3, alpha_init: 10.0, gate: 0.5}
  - {name: gated_0.8, type: feedback_vector, vectors: faster_L0.safetensors, layer: 0, positions: instruction, phase: prefill, reference: 0.01035, target_ratio: 1.0, alpha_max: 10.0, kp: 0.0, ki: 0.0, window: 3, alpha_init: 10.0, gate: 0.8}
  - {name: gated_1.0, type: feedback_vector, vectors: faster_L0.safetensors, layer: 0, positions: instruction, phase: prefill, reference: 0.01035, target_ratio: 1.0, alpha_max: 10.0, kp: 0.0, ki: 0.0, window: 3, alpha_init: 10.0, gate: 1.0}
  - {name: fixed_L1, type: vector, vectors: faster.safetensors, layer: 1, positions: instruction, phase: prefill, alpha: [4.0, 6.0]}
  - {name: gated_L1_0.8, type: feedback_vector, vectors: faster.safetensors, layer: 1, positions: instruction, phase: prefill, reference: 0.01035, target_ratio: 1.0, alpha_max: 6.0, kp: 0.0, ki: 0.0, window: 3, alpha_init: 6.0, gate: 0.8}
  - {name: gated_L1_1.0, type: feedback_vector, vectors: faster.safetensors, layer: 1, positions: instruction, phase: prefill, reference: 0.01035, target_ratio: 1.0, alpha_max: 6.0, kp: 0.0, ki: 0.0, window: 3, alpha_init: 6.0, gate: 1.0}
