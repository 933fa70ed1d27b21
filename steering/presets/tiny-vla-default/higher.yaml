type: vector
vectors: higher.safetensors
method: residual
layer: 1
positions: state
phase: prefill
alpha: 4.0
model: tiny-vla-default
weights_sha256: a2429865395335c87211bad5addc547aadbf9f2a4aa8b93e1aac001500f68a8b
description: 'Written by: vla-steer steer-spec --vectors steering/presets/tiny-vla-default/higher.safetensors
  --model tiny-vla-default --phase prefill --out steering/presets/tiny-vla-default/higher.yaml --tuning
  runs/presets-tiny-vla-default/tune_height --condition higher --metric peak_height --goal 0.05

  alpha: no alpha reached the goal: the closest on runs/presets-tiny-vla-default/tune_height (peak_height
  +0.0142 vs goal +0.05, success 100% of unsteered''s, min 80%); sweep [{"alpha": 2.0, "effect": 0.0,
  "success_ratio": 1.0, "episodes": 8}, {"alpha": 3.0, "effect": 0.0, "success_ratio": 1.0, "episodes":
  8}, {"alpha": 4.0, "effect": 0.0142, "success_ratio": 1.0, "episodes": 8}, {"alpha": 6.0, "effect":
  0.025, "success_ratio": 0.125, "episodes": 8}]'
