type: vector
vectors: higher.safetensors
method: residual
layer: 1
positions: state
phase: prefill
alpha: 2.0
model: tiny-vla-default
weights_sha256: 495c7136e004424f872fc6178da468c91586bf0fde1eac07caa35b83b015299f
description: 'Written by: vla-steer steer-spec --vectors steering/presets/tiny-vla-default/higher.safetensors
  --model tiny-vla-default --phase prefill --out steering/presets/tiny-vla-default/higher.yaml --tuning
  runs/presets-tiny-vla-default/tune_height --condition higher --metric peak_height --goal 0.05

  alpha: of the alphas reaching the goal, the one keeping the most success on runs/presets-tiny-vla-default/tune_height
  (peak_height +0.0525 vs goal +0.05, success 100% of unsteered''s, min 80%); sweep [{"alpha": 2.0, "effect":
  0.0525, "success_ratio": 1.0, "episodes": 8}, {"alpha": 3.0, "effect": 0.0736, "success_ratio": 0.0,
  "episodes": 8}, {"alpha": 4.0, "effect": 0.0625, "success_ratio": 0.0, "episodes": 8}, {"alpha": 6.0,
  "effect": 0.0523, "success_ratio": 0.0, "episodes": 8}]'
