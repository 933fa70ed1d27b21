# The closed-loop frontier for speed: every method's "faster" direction swept
# over alpha (negative = towards slower), on tasks and seeds none of the directions was derived on
# (they came from close_drawer / stove_off / bowl_front_of_plate demos, seed 100), default-style
# instructions. build.sh puts this file and the direction files into one work directory and runs it.
name: speed_frontier
model: tiny-vla-default
tasks: [stove_on, bowl_on_plate, open_drawer]
episodes: 30
seed: 40000
max_steps: 200
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  # token space (Häon et al.): the "fast" cluster's neurons overridden with alpha
  - {name: cluster, type: neurons, clusters: fast.yaml, alpha: [-6.0, -2.0, 2.0, 6.0, 12.0]}
  # contrastive residual mean difference, quickly - default, at the speed word's site (the faster preset)
  - {name: residual_l0, type: vector, vectors: faster_l0.safetensors, method: residual, layer: 0, positions: instruction, phase: prefill, alpha: [-6.0, -3.0, 3.0, 6.0, 9.0]}
  # the speed-style probe's "quickly" direction at its most selective site (vla-steer probe)
  - {name: probe_l3, type: vector, vectors: probe/speed.safetensors, method: "probe:quickly", layer: 3, positions: state, phase: prefill, alpha: [-6.0, -3.0, 3.0, 6.0, 9.0]}
  # the shipped sparse SAE's top contrastive feature (site-vectors --sae), clamped to alpha
  - {name: sae_l2, type: sae_feature, sae: sae_l2, feature: 254, layer: 2, positions: instruction, phase: prefill, alpha: [-8.0, 0.0, 4.0, 8.0, 16.0]}
  # site control for the SAE: the residual mean difference at the SAE's own site
  - {name: residual_l2, type: vector, vectors: faster_l2.safetensors, method: residual, layer: 2, positions: instruction, phase: prefill, alpha: [-6.0, 9.0]}
  # controls: random neurons with the cluster's per-layer counts; random directions of each site's norm
  - {name: random_neurons, type: random_neurons, clusters: fast.yaml, alpha: [12.0], seed: 1}
  - {name: random_l0, type: random_vector, vectors: faster_l0.safetensors, method: residual, layer: 0, positions: instruction, phase: prefill, alpha: [9.0], seed: 1}
  - {name: random_l2, type: random_vector, vectors: faster_l2.safetensors, method: residual, layer: 2, positions: instruction, phase: prefill, alpha: [9.0], seed: 1}
