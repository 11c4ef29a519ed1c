"""Memory P: FIFO per task, capacity 3, inside jit; a Python deque is the reference."""

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.agents.memory import Memory, gather, push


def test_fifo_against_deques():
    rng = np.random.default_rng(0)
    n, cap, lf, lp = 4, 3, 5, 6
    mem = Memory.create(n, cap, lf, lp)
    ref = [collections.deque(maxlen=cap) for _ in range(n)]
    jpush = jax.jit(push)
    for _ in range(12):
        b = 5
        tids = rng.integers(0, n, b)
        steps = rng.integers(0, 30, b)
        fb = rng.integers(1, 50, (b, lf))
        pl = rng.integers(1, 50, (b, lp))
        ok = rng.random(b) > 0.3
        mem = jpush(mem, jnp.asarray(tids), jnp.asarray(steps), jnp.asarray(fb), jnp.asarray(pl), jnp.asarray(ok))
        for i in range(b):  # row order, as documented
            if ok[i]:
                ref[tids[i]].append((steps[i], fb[i], pl[i]))
        got = jax.jit(gather)(mem, jnp.arange(n))
        for t in range(n):
            held = list(ref[t])
            assert int(got.mask[t].sum()) == len(held)
            for j, (s, f, p) in enumerate(held):
                assert int(got.fail_step[t, j]) == s
                np.testing.assert_array_equal(np.asarray(got.feedback[t, j]), f)
                np.testing.assert_array_equal(np.asarray(got.plan[t, j]), p)
            assert np.all(np.asarray(got.plan[t, len(held):]) == 0)


def test_capacity_drops_oldest():
    mem = Memory.create(1, 3, 1, 1)
    for k in range(5):
        mem = push(mem, jnp.array([0]), jnp.array([k]), jnp.array([[k + 10]]), jnp.array([[k + 20]]),
                   jnp.array([True]))
    got = gather(mem, jnp.array([0]))
    np.testing.assert_array_equal(np.asarray(got.fail_step[0]), [2, 3, 4])
    assert int(mem.count[0]) == 5


def test_bad_shapes():
    mem = Memory.create(2, 3, 4, 5)
    with pytest.raises(ValueError, match="`plan` has shape \\(1, 4\\); expected int32\\[B, Lp\\]"):
        push(mem, jnp.array([0]), jnp.array([0]), jnp.zeros((1, 4), jnp.int32), jnp.zeros((1, 4), jnp.int32),
             jnp.array([True]))
    with pytest.raises(ValueError, match="capacity"):
        Memory.create(2, 0)
