"""Training steps of EMAC+ (pure, jittable): the VLM's DPO step (`emac_jax.train.dpo`)."""
