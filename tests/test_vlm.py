"""VLM: layout, projection-only training, cached generation, and a toy DPO run that learns a preference."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from emac_jax import optim
from emac_jax.nn import PROJECTION, get_preset, init_vlm, vlm_beam_search, vlm_generate, vlm_sequence_logprobs
from emac_jax.train.dpo import PreferenceBatch, make_dpo_step

CFG = get_preset("tiny")
S = CFG.vit.image_size


@pytest.fixture(scope="module")
def vlm():
    model, params = init_vlm(CFG, jax.random.key(0))
    return model, params


def _images(key, classes):
    """Class 0: reddish, class 1: bluish, with a little noise. float32[B, S, S, 3] in [0, 1]."""
    red = jnp.array([0.9, 0.2, 0.1])
    blue = jnp.array([0.1, 0.2, 0.9])
    base = jnp.where(classes[:, None, None, None] == 0, red, blue)
    noise = jax.random.uniform(key, (classes.shape[0], S, S, 3)) * 0.1
    return jnp.clip(base + noise, 0.0, 1.0)


def test_logits_cover_text_only_and_visual_tokens_matter(vlm):
    model, params = vlm
    img = _images(jax.random.key(1), jnp.array([0, 1]))
    tokens = jnp.array([[5, 6, 7, 8], [5, 6, 7, 8]])
    forward = jax.jit(model.apply)
    logits = forward({"params": params}, img, tokens)
    assert logits.shape == (2, 4, CFG.lm.vocab_size) and logits.dtype == jnp.float32
    assert float(jnp.abs(logits[0] - logits[1]).max()) > 1e-4  # different images, different predictions
    # uint8 images are scaled to [0, 1] first
    as_u8 = (img * 255).round().astype(jnp.uint8)
    np.testing.assert_allclose(np.asarray(forward({"params": params}, as_u8, tokens)),
                               np.asarray(forward({"params": params}, as_u8.astype(jnp.float32) / 255, tokens)),
                               rtol=1e-5, atol=1e-5)


def test_projection_only_mask_zeroes_every_other_gradient(vlm):
    model, params = vlm
    img = _images(jax.random.key(2), jnp.array([0, 1]))
    tokens = jnp.array([[5, 6, 7, 8], [5, 9, 7, 8]])
    att = jnp.ones(tokens.shape, bool)
    resp = jnp.arange(4)[None] >= 2

    def loss(p):
        return -jnp.mean(vlm_sequence_logprobs(model, p, img, tokens, att, jnp.broadcast_to(resp, tokens.shape)))

    grads = jax.jit(jax.grad(loss))(params)
    # without the mask, the frozen parts would move: their raw gradients are not zero
    assert float(optax.tree.norm(grads["vit"])) > 0 and float(optax.tree.norm(grads["lm"])) > 0
    tx = optim.masked_adamw(params, trainable=PROJECTION, learning_rate=1e-3, total_steps=10)
    updates, _ = jax.jit(tx.update)(grads, tx.init(params), params)
    for part in ("vit", "qformer", "lm"):
        assert all(float(jnp.abs(u).max()) == 0.0 for u in jax.tree.leaves(updates[part])), part
    assert float(optax.tree.norm(updates["projection"])) > 0
    new = optax.apply_updates(params, updates)
    for part in ("vit", "qformer", "lm"):
        for a, b in zip(jax.tree.leaves(new[part]), jax.tree.leaves(params[part])):
            assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


def test_generation_matches_full_forward_and_beam(vlm):
    model, params = vlm
    img = _images(jax.random.key(3), jnp.array([0, 1]))
    prompt = jnp.array([[0, 5, 6, 7], [5, 6, 9, 7]])
    mask = jnp.array([[False, True, True, True], [True, True, True, True]])
    gen, _ = jax.jit(lambda p, i, t, m: vlm_generate(model, p, i, t, m, max_new_tokens=4))(params, img, prompt, mask)
    # teacher forcing: each generated token is the argmax of the full (uncached) pass over prompt + generation
    seq = jnp.concatenate([prompt, gen], 1)
    seq_mask = jnp.concatenate([mask, jnp.ones((2, 4), bool)], 1)
    logits = jax.jit(model.apply)({"params": params}, img, seq, seq_mask)
    np.testing.assert_array_equal(np.asarray(gen), np.asarray(jnp.argmax(logits[:, 3:-1], -1)))
    beams, _ = vlm_beam_search(model, params, img, prompt, mask, beam_size=1, max_new_tokens=4)
    np.testing.assert_array_equal(np.asarray(beams[:, 0]), np.asarray(gen))


def test_bad_image_shape_names_argument(vlm):
    model, params = vlm
    with pytest.raises(ValueError, match="`image` has shape \\(1, 8, 8, 3\\); expected \\[B, H, W, 3\\]"):
        model.apply({"params": params}, jnp.zeros((1, 8, 8, 3)), jnp.zeros((1, 3), jnp.int32))
    with pytest.raises(ValueError, match="image batch 1 != text batch 2"):
        model.apply({"params": params}, jnp.zeros((1, S, S, 3)), jnp.zeros((2, 3), jnp.int32))


def _toy_batch(key, n):
    """Prompt [5, 6, 7]; response A = [10, 11] is preferred on class-0 images, B = [20, 21] on class-1 images."""
    kc, ki = jax.random.split(key)
    classes = jax.random.bernoulli(kc, 0.5, (n,)).astype(jnp.int32)
    a = jnp.array([5, 6, 7, 10, 11])
    b = jnp.array([5, 6, 7, 20, 21])
    chosen = jnp.where(classes[:, None] == 0, a, b)
    rejected = jnp.where(classes[:, None] == 0, b, a)
    att = jnp.ones((n, 5), bool)
    resp = jnp.broadcast_to(jnp.arange(5) >= 3, (n, 5))
    return PreferenceBatch(_images(ki, classes), chosen, att, resp, rejected, att, resp)


def test_toy_dpo_learns_the_preference(vlm):
    model, params = vlm
    steps = 40
    init, step = make_dpo_step(model, optimizer=optim.adamw(1e-2, total_steps=steps, warmup_steps=5,
                                                             weight_decay=0.0), beta=0.5)
    state = init(params)
    # start the policy slightly off the reference (a drifted policy): its preferences are then ~ a coin flip
    noise = jax.tree.map(lambda x: 0.01 * jax.random.normal(jax.random.key(9), x.shape), state.trainable)
    state = state.replace(trainable=jax.tree.map(jnp.add, state.trainable, noise))
    step = jax.jit(step)
    evaluate = jax.jit(lambda s, b: step(s, b)[1])  # metrics of the state *before* the update
    held_out = _toy_batch(jax.random.key(123), 64)
    before = float(evaluate(state, held_out)["rewards/accuracies"])
    key = jax.random.key(7)
    for _ in range(steps):
        key, sub = jax.random.split(key)
        state, metrics = step(state, _toy_batch(sub, 16))
    after = evaluate(state, held_out)
    assert 0.25 <= before <= 0.75, before
    assert float(after["rewards/accuracies"]) > 0.9, after
    assert float(after["rewards/margins"]) > 0
    assert float(after["pairs/masked"]) == 0.0
    assert int(state.step) == steps
    # the frozen parts are bit-identical to the start
    for a, b in zip(jax.tree.leaves(state.frozen), jax.tree.leaves(init(params).frozen)):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


def test_equal_pairs_are_masked(vlm):
    model, params = vlm
    init, step = make_dpo_step(model, optimizer=optim.adamw(1e-3, total_steps=2), nll_weight=0.5)
    batch = _toy_batch(jax.random.key(0), 4)
    batch = batch.replace(rejected_tokens=batch.rejected_tokens.at[0].set(batch.chosen_tokens[0]))
    _, m = jax.jit(step)(init(params), batch)
    assert float(m["pairs/masked"]) == 1.0
    assert np.isfinite(float(m["loss"])) and float(m["loss/nll"]) > 0


def test_valid_mask_drops_rows_and_an_empty_batch_changes_nothing(vlm):
    model, params = vlm
    init, step = make_dpo_step(model, optimizer=optim.adamw(1e-2, total_steps=4, weight_decay=0.1), nll_weight=0.5)
    step = jax.jit(step)
    batch = _toy_batch(jax.random.key(1), 4)
    half = jax.tree.map(lambda x: x[:2], batch)
    s_half, m_half = step(init(params), half)
    # rows 2, 3 replaced by garbage and masked out: the same update as the 2-row batch
    junk = batch.replace(chosen_tokens=batch.chosen_tokens.at[2:].set(1), rejected_tokens=batch.rejected_tokens.at[2:].set(2))
    s_mask, m_mask = step(init(params), junk, jnp.array([True, True, False, False]))
    np.testing.assert_allclose(float(m_mask["loss"]), float(m_half["loss"]), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(s_mask.trainable), jax.tree.leaves(s_half.trainable)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    s_none, m_none = step(init(params), batch, jnp.zeros(4, bool))
    assert int(s_none.step) == 0 and float(m_none["pairs/valid"]) == 0.0
    for a, b in zip(jax.tree.leaves(s_none.trainable), jax.tree.leaves(init(params).trainable)):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


def test_microbatches_give_the_whole_batch_step(vlm):
    """Gradient accumulation over 4 slices == one step on the whole batch: loss, metrics, update (with an equal pair,
    masked rows and the NLL term, so every re-weighted mean is exercised)."""
    model, params = vlm
    batch = _toy_batch(jax.random.key(3), 8)
    batch = batch.replace(rejected_tokens=batch.rejected_tokens.at[1].set(batch.chosen_tokens[1]))  # an equal pair
    valid = jnp.array([True, True, True, False, True, True, False, False])  # slice 4 has no valid row
    tx = optim.adamw(1e-2, total_steps=4, weight_decay=0.1)
    out = {}
    for k in (1, 4):
        init, step = make_dpo_step(model, optimizer=tx, beta=0.3, nll_weight=0.5, microbatches=k)
        state = init(params)
        state = state.replace(trainable=jax.tree.map(lambda x: x + 0.01, state.trainable))  # off the reference
        out[k] = jax.jit(step)(state, batch, valid)
    (s1, m1), (s4, m4) = out[1], out[4]
    assert set(m1) == set(m4)
    for key in m1:
        np.testing.assert_allclose(float(m4[key]), float(m1[key]), rtol=2e-5, atol=1e-6, err_msg=key)
    assert float(m1["pairs/masked"]) == 4.0 and float(m1["rewards/margins"]) != 0.0
    for a, b in zip(jax.tree.leaves(s4.trainable), jax.tree.leaves(s1.trainable)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    init, step = make_dpo_step(model, optimizer=tx, microbatches=3)
    with pytest.raises(ValueError, match="a batch of 8 pairs does not split into microbatches=3"):
        step(init(params), batch)
    with pytest.raises(ValueError, match="microbatches=0 must be an int >= 1"):
        make_dpo_step(model, optimizer=tx, microbatches=0)
