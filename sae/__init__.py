"""SAELens-format sparse autoencoders for VLA residual streams.

- :mod:`sae.io`: load / validate / save SAELens directories (``load_sae``, ``save_sae``, ``LoadedSAE``).
- :mod:`sae.train`: stage 1, an SAE (standard, topk, batchtopk or jumprelu) trained on the base LM's
  residuals with sae-lens's ``SAETrainer``.
- :mod:`sae.finetune`: stage 2 on the VLA's residuals: modes encoder (decoder frozen), encoder_bdec,
  full, scratch.
- :mod:`sae.metrics`: reconstruction and sparsity metrics, the PCA baselines, action fidelity.
- :mod:`sae.sweep`: the lr x L1 (or k) x normalisation x mode sweep with tables and figures.
- :mod:`sae.frontier`: one L0 / explained variance / action fidelity / dead fraction frontier over sweeps.
- :mod:`sae.browse` / :mod:`sae.browse_site`: the feature browser (`vla-steer sae browse`), a static site.

Submodules import torch and sae_lens lazily; importing this package is cheap.
"""
