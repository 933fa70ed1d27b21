type: vector
vectors: faster.safetensors
method: residual
layer: 0
positions: instruction
phase: prefill
alpha: 6.0
model: tiny-vla-default
weights_sha256: a2429865395335c87211bad5addc547aadbf9f2a4aa8b93e1aac001500f68a8b
description: 'Written by: vla-steer steer-spec --vectors steering/presets/tiny-vla-default/faster.safetensors
  --model tiny-vla-default --phase prefill --out steering/presets/tiny-vla-default/faster.yaml --tuning
  runs/presets-tiny-vla-default/tune_speed --condition faster --metric displacement_per_step --goal 0.4

  alpha: no alpha reached the goal: the closest on runs/presets-tiny-vla-default/tune_speed (displacement_per_step
  +0.354 vs goal +0.4, success 106% of unsteered''s, min 80%); sweep [{"alpha": 4.0, "effect": 0.2517,
  "success_ratio": 1.059, "episodes": 18}, {"alpha": 6.0, "effect": 0.354, "success_ratio": 1.059, "episodes":
  18}, {"alpha": 8.0, "effect": 0.0372, "success_ratio": 0.647, "episodes": 18}]'
