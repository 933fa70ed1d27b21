type: vector
vectors: faster.safetensors
method: residual
layer: 0
positions: instruction
phase: prefill
alpha: 8.0
model: tiny-vla-default
weights_sha256: 495c7136e004424f872fc6178da468c91586bf0fde1eac07caa35b83b015299f
description: 'Written by: vla-steer steer-spec --vectors steering/presets/tiny-vla-default/faster.safetensors
  --model tiny-vla-default --phase prefill --out steering/presets/tiny-vla-default/faster.yaml --tuning
  runs/presets-tiny-vla-default/tune_speed --condition faster --metric displacement_per_step --goal 0.4

  alpha: of the alphas reaching the goal, the one keeping the most success on runs/presets-tiny-vla-default/tune_speed
  (displacement_per_step +0.5 vs goal +0.4, success 100% of unsteered''s, min 80%); sweep [{"alpha": 4.0,
  "effect": -0.0924, "success_ratio": 0.889, "episodes": 18}, {"alpha": 6.0, "effect": 0.1895, "success_ratio":
  1.0, "episodes": 18}, {"alpha": 8.0, "effect": 0.5003, "success_ratio": 1.0, "episodes": 18}]'
