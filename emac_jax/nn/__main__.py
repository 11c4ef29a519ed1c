"""`python -m emac_jax.nn`: the presets table (parameters and FLOPs)."""
from emac_jax.nn.presets import main

main()
