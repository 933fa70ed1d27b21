type: vector
vectors: faster.safetensors
method: residual
layer: 1
positions: instruction
phase: prefill
alpha: 4.0
model: tiny-vla-default
weights_sha256: 495c7136e004424f872fc6178da468c91586bf0fde1eac07caa35b83b015299f
description: 'Written by: vla-steer steer-spec --vectors steering/presets/tiny-vla-default/faster.safetensors
  --model tiny-vla-default --phase prefill --out steering/presets/tiny-vla-default/faster.yaml --tuning
  runs/presets-tiny-vla-default/tune_speed --condition faster --metric displacement_per_step --goal 0.4

  alpha: of the alphas reaching the goal, the one keeping the most success on runs/presets-tiny-vla-default/tune_speed
  (displacement_per_step +0.48 vs goal +0.4, success 100% of unsteered''s, min 80%); sweep [{"alpha":
  2.0, "effect": 0.0553, "success_ratio": 0.917, "episodes": 24}, {"alpha": 3.0, "effect": 0.3924, "success_ratio":
  0.958, "episodes": 24}, {"alpha": 4.0, "effect": 0.4799, "success_ratio": 1.0, "episodes": 24}, {"alpha":
  5.0, "effect": 0.562, "success_ratio": 0.917, "episodes": 24}, {"alpha": 6.0, "effect": 0.4497, "success_ratio":
  0.875, "episodes": 24}]'
