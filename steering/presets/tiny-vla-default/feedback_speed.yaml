type: feedback_vector
vectors: faster_L0.safetensors
method: residual
layer: 0
positions: instruction
phase: prefill
reference: 0.01035
target_ratio: 1.4
alpha_max: 16.0
kp: 20.0
ki: 5.0
kd: 0.0
window: 3
alpha_init: 8.0
model: tiny-vla-default
weights_sha256: 495c7136e004424f872fc6178da468c91586bf0fde1eac07caa35b83b015299f
description: 'The faster direction at block 0 (faster_L0.safetensors, the site of the first faster preset) with its alpha set each step by a PID controller that holds the end
  effector at 1.4x the unsteered speed. reference: the unsteered displacement_per_step of stove_on
  (seeds 30000.., 12 episodes, max_steps 300); for another task measure its unsteered run and override
  it ({type: spec, file: feedback_speed.yaml, reference: ...}). alpha_init: the alpha of that preset (8).
  Gains and window chosen on stove_on seeds 31000.. (12 episodes each of four settings).'
