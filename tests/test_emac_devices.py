"""`train.sharding`'s errors. (EMAC+ over 4 fake CPU devices, each member of a sharded `jax.vmap(step)` against its
solo run: test_emac.py, which compiles the solo step once for its module.)"""

import jax
import jax.numpy as jnp
import pytest

from emac_jax.train import sharding


def test_shard_leading_names_the_leaf_that_does_not_divide():
    mesh = sharding.data_mesh(jax.devices()[:1])
    placed = sharding.shard_leading({"a": jnp.zeros((3, 2))}, mesh)  # 1 device: anything divides
    assert placed["a"].shape == (3, 2)
    fake = type("M", (), {"shape": {"data": 2}})()
    with pytest.raises(ValueError, match=r"leaf \['b'\] has shape \(3,\).*multiple of the 2 devices"):
        sharding.shard_leading({"a": jnp.zeros((4,)), "b": jnp.zeros((3,))}, fake)
    with pytest.raises(ValueError, match=r"leaf \['s'\] has shape \(\)"):
        sharding.shard_leading({"s": jnp.zeros(())}, fake)
    with pytest.raises(ValueError, match="no devices"):
        sharding.data_mesh([])
