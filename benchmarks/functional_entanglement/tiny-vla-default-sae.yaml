# Functional entanglement of an SAE's directions on the tiny-vla-default (build.sh with SAE=DIR copies this
# beside the directions it derives): the run of tiny-vla-default.yaml with each concept's direction taken
# from the SAE at the same site (the paper's encoder-only fine-tune of the base-LM SAE; `site-vectors --sae`): the decoder row of the feature
# whose mean activation differs most between the concept's two poles' demos (sae_top1), and the
# top five's rows summed (sae_top5). Each is pushed as hard as the concept's residual mean
# difference at the same alpha (other_vector, scaled to its norm), so the two runs compare methods
# at the same pushes on the same seeds; the random directions of those norms are in that run. The
# family of tests (every method x concept steered x read-out x alpha, Holm) is declared in
# steering/experiment/functional.py.
name: functional_entanglement_sae
model: tiny-vla-default
tasks: [close_drawer, stove_off, bowl_behind_plate]
episodes: 30
seed: 50000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: "sae_top1:faster", type: other_vector, vectors: vectors/faster.safetensors, method: "sae:encoder_s0:dec", norm_of: vectors/faster.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "sae_top1:higher", type: other_vector, vectors: vectors/higher.safetensors, method: "sae:encoder_s0:dec", norm_of: vectors/higher.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "sae_top1:open", type: other_vector, vectors: vectors/open.safetensors, method: "sae:encoder_s0:dec", norm_of: vectors/open.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "sae_top1:on", type: other_vector, vectors: vectors/on.safetensors, method: "sae:encoder_s0:dec", norm_of: vectors/on.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "sae_top1:front", type: other_vector, vectors: vectors/front.safetensors, method: "sae:encoder_s0:dec", norm_of: vectors/front.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "sae_top5:faster", type: other_vector, vectors: vectors/faster.safetensors, method: "sae:encoder_s0:dec_top5", norm_of: vectors/faster.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "sae_top5:higher", type: other_vector, vectors: vectors/higher.safetensors, method: "sae:encoder_s0:dec_top5", norm_of: vectors/higher.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "sae_top5:open", type: other_vector, vectors: vectors/open.safetensors, method: "sae:encoder_s0:dec_top5", norm_of: vectors/open.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "sae_top5:on", type: other_vector, vectors: vectors/on.safetensors, method: "sae:encoder_s0:dec_top5", norm_of: vectors/on.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
  - {name: "sae_top5:front", type: other_vector, vectors: vectors/front.safetensors, method: "sae:encoder_s0:dec_top5", norm_of: vectors/front.safetensors, norm_method: residual, layer: 1, positions: instruction, phase: prefill, alpha: [1, 2, 4]}
