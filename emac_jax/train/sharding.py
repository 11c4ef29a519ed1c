"""Runs over several devices with JAX's own SPMD runtime: a `Mesh` with a data axis, and helpers to place pytrees.

    from emac_jax.train import sharding
    mesh = sharding.data_mesh()                                   # every device on one "data" axis
    states = sharding.shard_leading(jax.jit(jax.vmap(init))(keys), mesh)   # seeds (or sweep members) across devices
    step_n = sharding.jit_sharded(jax.vmap(step), mesh, leading_axes=2)  # donated, outputs stay sharded
    states, metrics = step_n(states, sharding.shard_leading(keys, mesh))

The data axis carries what is independent: the seeds and settings of `jax.vmap(step)` (each device runs its share
of the runs; the runs never communicate, so the result of each equals its solo run). XLA's partitioner does the rest;
there is no home-made distributed layer. For several hosts call `jax.distributed.initialize()` first (on each host,
before any other JAX call); `data_mesh()` then spans every process's devices, and `shard_leading` expects each
host to hold the whole array (as in one-program sweeps built from the same keys on every host).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["DATA", "data_mesh", "shard_leading", "replicate", "jit_sharded"]

DATA = "data"


def data_mesh(devices: Sequence[jax.Device] | None = None, axis: str = DATA) -> Mesh:
    """A 1-D `Mesh` over `devices` (default: all of them) named `axis`."""
    devs = np.asarray(jax.devices() if devices is None else list(devices))
    if devs.size == 0:
        raise ValueError("data_mesh: no devices given")
    return Mesh(devs.reshape(-1), (axis,))


def _leading(mesh: Mesh, axis: str) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(axis))


def shard_leading(tree, mesh: Mesh, axis: str = DATA):
    """Places every leaf of `tree` with its leading axis split over the mesh's `axis` (the rest replicated).

    Raises a ValueError naming the leaf when its leading size does not divide by the number of devices on `axis`
    (pad the seed / setting axis to a multiple, or use fewer devices)."""
    n = mesh.shape[axis]
    paths, leaves = zip(*jax.tree_util.tree_flatten_with_path(tree)[0]) if jax.tree.leaves(tree) else ((), ())
    for path, x in zip(paths, leaves):
        shape = np.shape(x)
        if not shape or shape[0] % n:
            raise ValueError(f"shard_leading: leaf {jax.tree_util.keystr(path)} has shape {shape}; its leading axis "
                             f"must be a multiple of the {n} devices on mesh axis {axis!r}.")
    return jax.device_put(tree, _leading(mesh, axis))


def replicate(tree, mesh: Mesh):
    """Every leaf of `tree` whole on every device of `mesh`."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def jit_sharded(fn, mesh: Mesh, *, leading_axes: int, axis: str = DATA, donate: bool = True):
    """`jax.jit(fn)` whose first `leading_axes` arguments and every output are split on their leading axis over
    `axis` (e.g. `jax.vmap(step)` over (states, keys) -> (states, metrics)); the first argument is donated."""
    s = _leading(mesh, axis)
    return jax.jit(fn, in_shardings=(s,) * leading_axes, out_shardings=s, donate_argnums=(0,) if donate else ())
