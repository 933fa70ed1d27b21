type: vector
vectors: slower.safetensors
method: residual
layer: 0
positions: instruction
phase: prefill
alpha: 4.0
model: tiny-vla-default
weights_sha256: 495c7136e004424f872fc6178da468c91586bf0fde1eac07caa35b83b015299f
description: 'Written by: vla-steer steer-spec --vectors steering/presets/tiny-vla-default/slower.safetensors
  --model tiny-vla-default --phase prefill --out steering/presets/tiny-vla-default/slower.yaml --tuning
  runs/presets-tiny-vla-default/tune_speed --condition slower --metric displacement_per_step --goal -0.3

  alpha: of the alphas reaching the goal, the one keeping the most success on runs/presets-tiny-vla-default/tune_speed
  (displacement_per_step -0.509 vs goal -0.3, success 89% of unsteered''s, min 80%); sweep [{"alpha":
  4.0, "effect": -0.5086, "success_ratio": 0.889, "episodes": 18}, {"alpha": 6.0, "effect": -0.5643, "success_ratio":
  0.778, "episodes": 18}, {"alpha": 8.0, "effect": -0.6519, "success_ratio": 0.444, "episodes": 18}]'
