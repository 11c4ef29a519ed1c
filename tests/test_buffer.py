"""The ring buffer D against a Python list reference; minibatches are a permutation of what it holds."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.train.buffer import Buffer, add, minibatches


def _example():
    return {"x": jnp.zeros((3,), jnp.float32), "a": jnp.zeros((), jnp.int32)}


def _items(start, n):
    ids = np.arange(start, start + n)
    return {"x": jnp.asarray(np.stack([ids, ids, ids], -1), jnp.float32), "a": jnp.asarray(ids, jnp.int32)}


def test_ring_semantics_against_list():
    rng = np.random.default_rng(0)
    cap = 7
    buf = Buffer.create(_example(), cap)
    ref = []
    jadd = jax.jit(add)
    nxt = 0
    for _ in range(10):
        n = int(rng.integers(1, 12))
        valid = rng.random(n) > 0.3
        buf = jadd(buf, _items(nxt, n), jnp.asarray(valid))
        ref.extend(int(i) for i, v in zip(range(nxt, nxt + n), valid) if v)
        ref = ref[-cap:]
        nxt += n
        assert int(buf.size) == len(ref)
        held = sorted(np.asarray(buf.data["a"])[: int(buf.size)] if int(buf.size) < cap else np.asarray(buf.data["a"]))
        assert held == sorted(ref)
        np.testing.assert_array_equal(np.asarray(buf.data["x"])[:, 0], np.asarray(buf.data["a"]))


def test_minibatches_are_a_permutation_and_masked():
    buf = add(Buffer.create(_example(), 16), _items(100, 10))
    batches, mask = jax.jit(minibatches, static_argnames=("batch_size", "num_batches"))(
        buf, jax.random.key(0), batch_size=4, num_batches=3)
    assert batches["a"].shape == (3, 4) and batches["x"].shape == (3, 4, 3)
    got = np.asarray(batches["a"]).reshape(-1)
    m = np.asarray(mask).reshape(-1)
    assert m.sum() == 10 and sorted(got[m]) == list(range(100, 110))
    assert set(got[~m]) <= set(range(100, 110))  # padding rows repeat held items, and are masked
    other, _ = minibatches(buf, jax.random.key(1), batch_size=4, num_batches=3)
    assert not np.array_equal(np.asarray(other["a"]), np.asarray(batches["a"]))  # reshuffled per key


def test_empty_buffer_all_masked_and_bad_items():
    buf = Buffer.create(_example(), 4)
    _, mask = minibatches(buf, jax.random.key(0), batch_size=2, num_batches=2)
    assert not np.asarray(mask).any()
    with pytest.raises(ValueError, match="items\\['x'\\] is float32\\[2, 4\\]; expected float32\\[N, 3\\]"):
        add(buf, {"x": jnp.zeros((2, 4)), "a": jnp.zeros((2,), jnp.int32)})
    with pytest.raises(ValueError, match="structure"):
        add(buf, {"x": jnp.zeros((2, 3))})
