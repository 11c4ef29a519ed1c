"""Compatibility with the libraries `pip install` resolves beside jax: installed when `emac_jax.envs.tabletop` is
imported (where Brax users import our envs), a no-op where the library already works.

* `jax.device_put_replicated`: removed in jax 0.10, still called by Brax 0.14.2's PPO, SAC and APG trainers
  (`brax.training.agents.*.train`, `brax.training.pmap`). `install()` puts back the drop-in replacement that jax's
  pmap migration guide gives: the value stacked once per device along a new leading axis, that axis sharded over the
  devices. With it, `brax.training.agents.ppo.train.train(environment=tabletop.make("tamp"), ...)` runs unmodified.
"""

from __future__ import annotations

import warnings

import jax
import numpy as np

__all__ = ["device_put_replicated", "install"]


def device_put_replicated(x, devices):
    """`x` (a pytree) copied to each of `devices`: every leaf gets a leading axis of `len(devices)`, entry i on
    device i (what `jax.device_put_replicated` returned before jax 0.10)."""
    devices = list(devices)
    if not devices:
        raise ValueError("device_put_replicated: `devices` is empty; pass e.g. jax.local_devices().")
    mesh = jax.sharding.Mesh(np.asarray(devices), ("replica",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("replica"))
    return jax.tree.map(lambda a: jax.device_put(np.stack([np.asarray(a)] * len(devices)), sharding), x)


def _missing(name: str) -> bool:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            getattr(jax, name)
        return False
    except AttributeError:
        return True


def install() -> list[str]:
    """Adds what the running jax lacks (see the module's list); returns the names added (empty when none)."""
    added = []
    if _missing("device_put_replicated"):
        jax.device_put_replicated = device_put_replicated
        added.append("jax.device_put_replicated")
    return added
