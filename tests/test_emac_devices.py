"""EMAC+ runs over 4 (fake CPU) devices: each member (seed and settings) of a sharded `jax.vmap(step)` equals its
solo run.

XLA reads `--xla_force_host_platform_device_count` when JAX starts, so the check runs in a fresh process
(`tests/_emac_devices_check.py`). Also covers `train.sharding`'s errors in this process.
"""

import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from emac_jax.train import sharding


def test_vmapped_seeds_and_settings_sharded_over_4_devices_equal_their_solo_runs():
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip())
    script = pathlib.Path(__file__).with_name("_emac_devices_check.py")
    out = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-6000:]
    assert out.stdout.strip().splitlines()[-1].startswith("OK"), out.stdout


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
