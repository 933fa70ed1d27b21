# The probe run (tiny-vla-default-probe.yaml) at alpha 16 only: a probe direction has |cos| about
# 0.24 with its concept's mean difference, so at alpha 16 its component along the mean difference is
# about the residual run's alpha 4 push. Run it in the PROBE=1 work directory, beside the directions:
#   cp benchmarks/functional_entanglement/tiny-vla-default-probe-16.yaml W/spec16.yaml
#   vla-steer experiment run W/spec16.yaml --out W/run16 --batch 16 --workers 2 && vla-steer functional W/run16
name: functional_entanglement_probe_16
model: tiny-vla-default
tasks: [close_drawer, stove_off, bowl_behind_plate]
episodes: 30
seed: 50000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: "probe:faster", type: other_vector, vectors: probes/faster/speed.safetensors, method: "probe:quickly", norm_of: vectors/faster.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [16]}
  - {name: "probe:higher", type: other_vector, vectors: probes/higher/height.safetensors, method: "probe:high", norm_of: vectors/higher.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [16]}
  - {name: "probe:open", type: other_vector, vectors: probes/open/task.safetensors, method: "probe:open_drawer", norm_of: vectors/open.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [16]}
  - {name: "probe:on", type: other_vector, vectors: probes/on/task.safetensors, method: "probe:stove_on", norm_of: vectors/on.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [16]}
  - {name: "probe:front", type: other_vector, vectors: probes/front/task.safetensors, method: "probe:bowl_front_of_plate", norm_of: vectors/front.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [16]}
