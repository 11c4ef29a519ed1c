"""emac_jax.optim: the paper's schedule, regex masks, frozen leaves bit-identical."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from emac_jax import optim


def _params():
    k = jax.random.split(jax.random.key(0), 4)
    return {
        "vit": {"blocks": {"kernel": jax.random.normal(k[0], (3, 4))}},
        "projection": {"kernel": jax.random.normal(k[1], (4, 5)), "bias": jax.random.normal(k[2], (5,))},
        "lm": {"embed_tokens": {"embedding": jax.random.normal(k[3], (7, 5))}},
    }


def test_schedule_values():
    s = optim.linear_warmup_decay(1e-3, total_steps=100, warmup_steps=10)
    np.testing.assert_allclose([float(s(i)) for i in (0, 5, 10, 55, 100, 150)],
                               [0.0, 5e-4, 1e-3, 5e-4, 0.0, 0.0], atol=1e-9)
    s0 = optim.linear_warmup_decay(2.0, total_steps=4)
    np.testing.assert_allclose([float(s0(i)) for i in range(5)], [2.0, 1.5, 1.0, 0.5, 0.0])
    with pytest.raises(ValueError, match="warmup_steps"):
        optim.linear_warmup_decay(1.0, total_steps=5, warmup_steps=6)


def test_mask_and_error():
    mask = optim.trainable_mask(_params(), r"^projection/")
    assert mask["projection"] == {"kernel": True, "bias": True}
    assert not mask["vit"]["blocks"]["kernel"] and not mask["lm"]["embed_tokens"]["embedding"]
    with pytest.raises(ValueError, match="matches no parameter.*projection/kernel"):
        optim.trainable_mask(_params(), r"^projektion/")


def test_frozen_leaves_bit_identical_and_trained_leaves_move():
    params = _params()
    tx = optim.masked_adamw(params, trainable=r"^projection/", learning_rate=1e-2, total_steps=50,
                            warmup_steps=5)
    state = tx.init(params)
    frozen_before = {k: jax.tree.map(np.asarray, params[k]) for k in ("vit", "lm")}
    proj_before = np.asarray(params["projection"]["kernel"])

    @jax.jit
    def step(params, state):
        grads = jax.grad(lambda p: sum(jnp.sum(jnp.sin(x) ** 2) for x in jax.tree.leaves(p)))(params)
        upd, state = tx.update(grads, state, params)
        return optax.apply_updates(params, upd), state

    for _ in range(25):
        params, state = step(params, state)
    for k in ("vit", "lm"):
        for a, b in zip(jax.tree.leaves(params[k]), jax.tree.leaves(frozen_before[k])):
            assert np.asarray(a).tobytes() == b.tobytes()
    assert float(np.abs(np.asarray(params["projection"]["kernel"]) - proj_before).max()) > 1e-3


def test_weight_decay_and_lr_follow_adamw():
    # One AdamW step from zero moments: update = -lr * (sign(g) + wd * p) (bias-corrected Adam's first step).
    p = {"w": jnp.array([1.0, -2.0])}
    tx = optim.adamw(0.1, total_steps=10, warmup_steps=0, weight_decay=0.5, eps=0.0)
    st = tx.init(p)
    upd, _ = tx.update({"w": jnp.array([3.0, 4.0])}, st, p)
    np.testing.assert_allclose(np.asarray(upd["w"]), -0.1 * (np.array([1.0, 1.0]) + 0.5 * np.array([1.0, -2.0])),
                               rtol=1e-5, atol=1e-5)


def test_partition_combine_roundtrip_and_grads():
    params = _params()
    train, frozen = optim.partition(params, r"^projection/")
    assert jax.tree.leaves(train) and len(jax.tree.leaves(train)) == 2
    back = optim.combine(train, frozen)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    g = jax.grad(lambda t: jnp.sum(optim.combine(t, frozen)["projection"]["kernel"]))(train)
    np.testing.assert_array_equal(np.asarray(g["projection"]["kernel"]), 1.0)
