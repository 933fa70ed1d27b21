"""SAELens-format sparse autoencoders for VLA residual streams.

- :mod:`sae.io`: load / validate / save SAELens directories (``load_sae``, ``save_sae``, ``LoadedSAE``).
- :mod:`sae.train`: stage 1, an SAE trained on the base LM's residuals with sae-lens's ``SAETrainer``.
- :mod:`sae.finetune`: stage 2, encoder-only fine-tuning on the VLA's residuals (decoder frozen).
- :mod:`sae.metrics`: reconstruction and sparsity metrics, the PCA baseline, action fidelity.
- :mod:`sae.sweep`: the lr x L1 x normalisation sweep with tables and figures.

Submodules import torch and sae_lens lazily; importing this package is cheap.
"""
