type: vector
vectors: slower.safetensors
method: residual
layer: 1
expert: action
steps: all
positions: all
phase: every_step
alpha: 0.625
model: tiny-pi05-default
weights_sha256: e243c410ec636e66c0bd3ba426aff7b7d74a8cb190036b5ee3fb639ce25f1195
description: 'Written by: vla-steer steer-spec --vectors steering/presets/tiny-pi05-default/slower.safetensors
  --model tiny-pi05-default --out steering/presets/tiny-pi05-default/slower.yaml --tuning runs/presets-tiny-pi05-default/tune_speed
  --condition slower --metric displacement_per_step --goal -0.3 --min-success 0.75

  alpha: of the alphas reaching the goal, the one keeping the most success on runs/presets-tiny-pi05-default/tune_speed
  (displacement_per_step -0.372 vs goal -0.3, success 79% of unsteered''s, min 75%); sweep [{"alpha":
  0.5, "effect": -0.2805, "success_ratio": 0.842, "episodes": 24}, {"alpha": 0.625, "effect": -0.3721,
  "success_ratio": 0.789, "episodes": 24}, {"alpha": 0.75, "effect": -0.4337, "success_ratio": 0.737,
  "episodes": 24}, {"alpha": 0.875, "effect": -0.5176, "success_ratio": 0.632, "episodes": 24}]'
