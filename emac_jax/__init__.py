"""emac_jax: a JAX-native functional training stack for EMAC+.

Subpackages and modules:
  emac_jax.nn      Flax modules: ViT, QFormer, DecoderLM (Llama-compatible), VLM; size presets.
  emac_jax.losses  DPO family, token cross-entropy, plan NLL, sequence log-probs (pure functions).
  emac_jax.lora    LoRA as a transform of parameter pytrees (init, apply, merge/unmerge).
  emac_jax.optim   AdamW with linear warm-up/decay and regex trainable masks.
  emac_jax.envs    Environments (ALFWorld twin, MJX tabletop).
"""

__version__ = "0.1.0"
