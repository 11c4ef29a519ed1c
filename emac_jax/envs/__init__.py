"""Environments: the vmapped ALFWorld twin (`emac_jax.envs.alfworld`) and MJX tabletop (`emac_jax.envs.tabletop`)."""
