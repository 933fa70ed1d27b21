type: vector
vectors: faster.safetensors
method: residual
layer: 1
expert: action
steps: all
positions: all
phase: every_step
alpha: 1.0
model: tiny-pi05-default
weights_sha256: e243c410ec636e66c0bd3ba426aff7b7d74a8cb190036b5ee3fb639ce25f1195
description: 'Written by: vla-steer steer-spec --vectors steering/presets/tiny-pi05-default/faster.safetensors
  --model tiny-pi05-default --out steering/presets/tiny-pi05-default/faster.yaml --tuning runs/presets-tiny-pi05-default/tune_faster
  --condition faster --metric displacement_per_step --goal 0.4 --min-success 0.8

  alpha: of the alphas reaching the goal, the one keeping the most success on runs/presets-tiny-pi05-default/tune_faster
  (displacement_per_step +0.46 vs goal +0.4, success 99% of unsteered''s, min 80%); sweep [{"alpha": 1.0,
  "effect": 0.4603, "success_ratio": 0.987, "episodes": 210}, {"alpha": 1.5, "effect": 0.4982, "success_ratio":
  0.867, "episodes": 210}]'
