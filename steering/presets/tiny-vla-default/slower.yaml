type: vector
vectors: slower.safetensors
method: residual
layer: 0
positions: instruction
phase: prefill
alpha: 8.0
model: tiny-vla-default
weights_sha256: a2429865395335c87211bad5addc547aadbf9f2a4aa8b93e1aac001500f68a8b
description: 'Written by: vla-steer steer-spec --vectors steering/presets/tiny-vla-default/slower.safetensors
  --model tiny-vla-default --phase prefill --out steering/presets/tiny-vla-default/slower.yaml --tuning
  runs/presets-tiny-vla-default/tune_speed --condition slower --metric displacement_per_step --goal -0.3

  alpha: of the alphas reaching the goal, the one keeping the most success on runs/presets-tiny-vla-default/tune_speed
  (displacement_per_step -0.44 vs goal -0.3, success 100% of unsteered''s, min 80%); sweep [{"alpha":
  4.0, "effect": -0.3594, "success_ratio": 0.824, "episodes": 18}, {"alpha": 6.0, "effect": -0.4227, "success_ratio":
  0.941, "episodes": 18}, {"alpha": 8.0, "effect": -0.4402, "success_ratio": 1.0, "episodes": 18}]'
