"""The packed relations of the ALFWorld twin (`envs.alfworld.bits`) against plain numpy on random masks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.envs.alfworld import bits


@pytest.mark.parametrize("n", [1, 5, 31, 32, 33, 64, 72])
def test_pack_unpack_round_trip_on_host_and_in_jit(n):
    m = np.random.RandomState(n).rand(7, n) < 0.4
    host = bits.pack_np(m)
    assert host.dtype == np.uint32 and host.shape == (7, bits.num_words(n))
    np.testing.assert_array_equal(np.asarray(jax.jit(bits.pack)(m)), host)
    np.testing.assert_array_equal(np.asarray(bits.unpack(host, n)), m)
    # bit j lives in word j // 32 at position j % 32
    j = n - 1
    np.testing.assert_array_equal((host[:, j // 32] >> np.uint32(j % 32)) & 1, m[:, j])


@pytest.mark.parametrize("n", [20, 64, 72])
def test_column_reads_match_numpy(n):
    rng = np.random.RandomState(0)
    m = rng.rand(9, n) < 0.5
    w = jnp.asarray(bits.pack_np(m))
    js = rng.randint(0, n, size=6)
    for j in js:
        np.testing.assert_array_equal(np.asarray(jax.jit(bits.column)(w, j)), m[:, j])
    np.testing.assert_array_equal(np.asarray(bits.columns(w, js)), m[:, js])
    np.testing.assert_array_equal(np.asarray(bits.columns_t(w, js)), m[:, js].T)
    sel = rng.rand(n) < 0.3
    sw = jnp.asarray(bits.pack_np(sel))
    np.testing.assert_array_equal(np.asarray(bits.any_in(w, sw)), (m & sel).any(1))
    np.testing.assert_array_equal(np.asarray(bits.count_in(w, sw)), (m & sel).sum(1))


def test_assign_sets_clears_and_respects_active():
    rng = np.random.RandomState(1)
    m = rng.rand(5, 70) < 0.5
    w = jnp.asarray(bits.pack_np(m))
    f = jax.jit(bits.assign)
    for i, j, value, active in [(0, 0, True, True), (4, 69, False, True), (2, 33, True, True), (3, 40, True, False),
                                (1, 31, False, True), (1, 32, True, True)]:
        got = np.asarray(bits.unpack(f(w, i, j, value, active), 70))
        want = m.copy()
        if active:
            want[i, j] = value
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("density", [0.0, 0.03, 0.3])
def test_first_set_lists_the_lowest_bits_in_order(density):
    rng = np.random.RandomState(2)
    f = jax.jit(bits.first_set, static_argnums=1)
    for _ in range(20):
        row = rng.rand(72) < density
        idx, found = f(jnp.asarray(bits.pack_np(row)), 4)
        want = np.flatnonzero(row)[:4]
        assert int(np.sum(found)) == len(want)
        np.testing.assert_array_equal(np.asarray(idx)[: len(want)], want)
        assert not np.any(np.asarray(found)[len(want):])
