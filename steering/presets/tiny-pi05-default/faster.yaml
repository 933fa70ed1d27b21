type: vector
vectors: faster.safetensors
method: residual
layer: 1
expert: action
steps: all
positions: all
phase: every_step
alpha: 2.0
model: tiny-pi05-default
weights_sha256: e243c410ec636e66c0bd3ba426aff7b7d74a8cb190036b5ee3fb639ce25f1195
description: 'Written by: vla-steer steer-spec --vectors steering/presets/tiny-pi05-default/faster.safetensors
  --model tiny-pi05-default --out steering/presets/tiny-pi05-default/faster.yaml --tuning runs/presets-tiny-pi05-default/tune_speed
  --condition faster --metric displacement_per_step --goal 0.4 --min-success 0.75

  alpha: of the alphas reaching the goal, the one keeping the most success on runs/presets-tiny-pi05-default/tune_speed
  (displacement_per_step +0.543 vs goal +0.4, success 79% of unsteered''s, min 75%); sweep [{"alpha":
  1.5, "effect": 0.1051, "success_ratio": 0.579, "episodes": 24}, {"alpha": 2.0, "effect": 0.5431, "success_ratio":
  0.789, "episodes": 24}, {"alpha": 2.5, "effect": -0.0462, "success_ratio": 0.368, "episodes": 24}, {"alpha":
  3.0, "effect": -0.0574, "success_ratio": 0.316, "episodes": 24}]'
