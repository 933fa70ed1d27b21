# Functional entanglement of linear probes' directions on the tiny-vla-default (build.sh with PROBE=1
# copies this beside the directions it derives): the run of tiny-vla-default.yaml with each
# concept's direction taken from a linear probe of its label at the same layer (`vla-steer probe`
# on the concept's two poles' demos: speed for faster, height for higher, the task for open, on and
# front), the direction towards the positive pole. Each is pushed as hard as the concept's residual
# mean difference at the same alpha (other_vector, scaled to its norm), so the runs compare methods
# at the same pushes on the same seeds; the random directions of those norms are in the residual
# run. The family of tests (every method x concept steered x read-out x alpha, Holm) is declared in
# steering/experiment/functional.py.
name: functional_entanglement_probe
model: tiny-vla-default
tasks: [close_drawer, stove_off, bowl_behind_plate]
episodes: 30
seed: 50000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: "probe:faster", type: other_vector, vectors: probes/faster/speed.safetensors, method: "probe:quickly", norm_of: vectors/faster.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "probe:higher", type: other_vector, vectors: probes/higher/height.safetensors, method: "probe:high", norm_of: vectors/higher.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "probe:open", type: other_vector, vectors: probes/open/task.safetensors, method: "probe:open_drawer", norm_of: vectors/open.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "probe:on", type: other_vector, vectors: probes/on/task.safetensors, method: "probe:stove_on", norm_of: vectors/on.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "probe:front", type: other_vector, vectors: probes/front/task.safetensors, method: "probe:bowl_front_of_plate", norm_of: vectors/front.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
