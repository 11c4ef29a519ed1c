"""The aggregated dataset D of EMAC+: a fixed-capacity, device-resident ring buffer of pytree examples.

DAgger aggregation adds `(x_task, s_v, history, x_a, x_a*)` at every step of every rollout; the buffer keeps the
newest `capacity` of them (oldest overwritten first). Everything is arrays of static shape, so `add` and
`minibatches` run inside the jitted EMAC+ step.

    buf = Buffer.create(example, capacity=4096)         # example: one item's pytree (shapes without the batch)
    buf = add(buf, items, valid)                         # items: the pytree with a leading axis [N]; valid: bool[N]
    batches, mask = minibatches(buf, key, batch_size=16, num_batches=8)   # leaves [8, 16, ...], mask bool[8, 16]
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

__all__ = ["Buffer", "add", "minibatches"]


@struct.dataclass
class Buffer:
    """Attributes: data (the pytree, each leaf [capacity, ...]); size int32[] (items held, <= capacity);
    cursor int32[] (next slot to write); total int32[] (items ever added)."""

    data: Any
    size: jax.Array
    cursor: jax.Array
    total: jax.Array

    @classmethod
    def create(cls, example: Any, capacity: int) -> "Buffer":
        if not isinstance(capacity, int) or capacity <= 0:
            raise ValueError(f"Buffer.create: capacity must be a positive int (got {capacity!r}).")
        data = jax.tree.map(lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.result_type(x)), example)
        zero = jnp.zeros((), jnp.int32)
        return cls(data=data, size=zero, cursor=zero, total=zero)

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]


def add(buffer: Buffer, items: Any, valid: jax.Array | None = None) -> Buffer:
    """Appends the rows of `items` (leaves [N, ...]) where `valid: bool[N]`, in row order, overwriting the oldest.

    Raises a ValueError when `items` does not match the buffer's structure, shapes or dtypes.
    """
    want = jax.tree.structure(buffer.data)
    if jax.tree.structure(items) != want:
        raise ValueError(f"buffer.add: items have structure {jax.tree.structure(items)}; expected {want}.")
    n = None
    for path, x, slot in zip(jax.tree_util.tree_flatten_with_path(items)[0], jax.tree.leaves(items),
                             jax.tree.leaves(buffer.data)):
        name = jax.tree_util.keystr(path[0])
        if jnp.shape(x)[1:] != slot.shape[1:] or jnp.result_type(x) != slot.dtype:
            raise ValueError(f"buffer.add: items{name} is {jnp.result_type(x)}{list(jnp.shape(x))}; expected "
                             f"{slot.dtype}[N, {', '.join(map(str, slot.shape[1:]))}].")
        n = jnp.shape(x)[0] if n is None else n
        if jnp.shape(x)[0] != n:
            raise ValueError(f"buffer.add: items{name} has {jnp.shape(x)[0]} rows; other leaves have {n}.")
    valid = jnp.ones((n,), bool) if valid is None else valid.astype(bool)
    cap = buffer.capacity
    # Row i goes to slot cursor + (number of valid rows before i); invalid rows go nowhere (index cap: dropped).
    offset = jnp.cumsum(valid.astype(jnp.int32)) - 1
    slots = jnp.where(valid, (buffer.cursor + offset) % cap, cap)
    # When more than `capacity` valid rows arrive at once, only the newest `capacity` may land.
    count = jnp.sum(valid.astype(jnp.int32))
    slots = jnp.where(offset < count - cap, cap, slots)
    data = jax.tree.map(lambda d, x: d.at[slots].set(x, mode="drop"), buffer.data, items)
    return buffer.replace(
        data=data,
        size=jnp.minimum(buffer.size + count, cap),
        cursor=(buffer.cursor + count) % cap,
        total=buffer.total + count,
    )


def minibatches(buffer: Buffer, key: jax.Array, *, batch_size: int, num_batches: int) -> tuple[Any, jax.Array]:
    """`num_batches` minibatches drawn without replacement from the held items (one epoch's shuffle).

    Returns `(batches, mask)`: leaves `[num_batches, batch_size, ...]` and `mask: bool[num_batches, batch_size]`,
    False where the buffer holds fewer than `num_batches * batch_size` items (those rows repeat held items and
    must be masked out of the loss). With an empty buffer every row is masked.
    """
    cap = buffer.capacity
    total = batch_size * num_batches
    # Random keys for held slots, +inf for empty ones: sorting puts a random permutation of the held items first.
    scores = jnp.where(jnp.arange(cap) < buffer.size, jax.random.uniform(key, (cap,)), jnp.inf)
    order = jnp.argsort(scores)
    reps = -(-total // cap)  # ceil
    idx = jnp.tile(order, reps)[:total]
    held = jnp.maximum(buffer.size, 1)
    pos = jnp.arange(total)
    idx = jnp.where(pos < buffer.size, idx, order[pos % held])
    mask = (pos < buffer.size).reshape(num_batches, batch_size)
    batches = jax.tree.map(lambda d: d[idx].reshape(num_batches, batch_size, *d.shape[1:]), buffer.data)
    return batches, mask
