"""emac_jax.lora: identity at init, merged == unmerged, gradients only on adapters, a fine-tune that learns."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from emac_jax import lora, losses, optim
from emac_jax.nn import DecoderLM, get_preset

from _jit import run_jit  # noqa: I001


class Inner(nn.Module):
    @nn.compact
    def __call__(self, x):
        return jnp.tanh(nn.Dense(8, name="inner")(x))


class Tower(nn.Module):
    """A non-scanned module tree with Dense layers in nested submodules (LoRA must work on any tree)."""

    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Dense(8, name="q_proj")(x))
        x = Inner(name="block")(x)
        return nn.Dense(3, name="v_proj")(x)


@pytest.fixture(scope="module")
def lm():
    cfg = get_preset("tiny").lm
    model = DecoderLM(cfg)
    tokens = jax.random.randint(jax.random.key(0), (2, 12), 0, cfg.vocab_size)
    params = jax.jit(model.init)(jax.random.key(1), tokens)["params"]
    return model, params, tokens


def _nonzero_adapters(adapters, key):
    """Adapters with a random B (init has B = 0, which hides bugs in the update path)."""
    leaves, tree = jax.tree.flatten(adapters.weights)
    keys = jax.random.split(key, len(leaves))
    leaves = [jax.random.normal(k, x.shape) * 0.1 for k, x in zip(keys, leaves)]
    return adapters.replace(weights=jax.tree.unflatten(tree, leaves))


def test_init_shapes_scale_and_targets(lm):
    model, params, _ = lm
    ad = lora.lora_init(jax.random.key(2), params, rank=4, alpha=16)
    assert sorted(lora.adapter_paths(ad)) == ["layers/self_attn/q_proj", "layers/self_attn/v_proj"]
    w = ad.weights["layers"]["self_attn"]["q_proj"]
    kernel = params["layers"]["self_attn"]["q_proj"]["kernel"]  # [L, in, out] (scanned layers)
    assert w["lora_a"].shape == (*kernel.shape[:-1], 4) and w["lora_b"].shape == (kernel.shape[0], 4,
                                                                                      kernel.shape[-1])
    assert float(jnp.abs(w["lora_b"]).max()) == 0.0
    bound = 1 / np.sqrt(kernel.shape[-2])
    assert float(jnp.abs(w["lora_a"]).max()) <= bound and float(jnp.abs(w["lora_a"]).max()) > 0.5 * bound
    assert ad.scale == 4.0
    assert lora.lora_init(jax.random.key(2), params, rank=4, alpha=16, rslora=True).scale == 8.0


def test_targets_matching_nothing_raise_with_paths(lm):
    _, params, _ = lm
    with pytest.raises(ValueError, match="matches no Dense kernel.*q_proj"):
        lora.lora_init(jax.random.key(0), params, targets="nonexistent")
    with pytest.raises(ValueError, match="rank"):
        lora.lora_init(jax.random.key(0), params, rank=0)


def test_identity_at_init(lm):
    model, params, tokens = lm
    ad = lora.lora_init(jax.random.key(3), params)
    base, _ = model.apply({"params": params}, tokens)
    adapted, _ = lora.with_lora(model.apply)(params, ad, tokens)
    np.testing.assert_array_equal(np.asarray(base), np.asarray(adapted))


def test_merged_equals_unmerged_and_unmerge_inverts(lm):
    model, params, tokens = lm
    ad = _nonzero_adapters(lora.lora_init(jax.random.key(4), params, rank=4, alpha=8), jax.random.key(5))
    on_the_fly, _ = lora.with_lora(model.apply)(params, ad, tokens)
    merged_params = lora.merge(params, ad)
    merged, _ = model.apply({"params": merged_params}, tokens)
    base, _ = model.apply({"params": params}, tokens)
    assert float(jnp.abs(on_the_fly - base).max()) > 1e-3  # the adapters do something
    np.testing.assert_allclose(np.asarray(on_the_fly), np.asarray(merged), rtol=1e-5, atol=1e-5)
    restored = lora.unmerge(merged_params, ad)
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)


def test_any_module_tree_and_custom_targets():
    model = Tower()
    x = jax.random.normal(jax.random.key(0), (5, 4))
    params = model.init(jax.random.key(1), x)["params"]
    ad = _nonzero_adapters(lora.lora_init(jax.random.key(2), params, rank=2, targets=r"(q_proj|inner|v_proj)"),
                           jax.random.key(3))
    assert sorted(lora.adapter_paths(ad)) == ["block/inner", "q_proj", "v_proj"]
    y = lora.with_lora(model.apply)(params, ad, x)
    y_merged = model.apply({"params": lora.merge(params, ad)}, x)
    np.testing.assert_allclose(np.asarray(y), np.asarray(y_merged), rtol=1e-5, atol=1e-6)
    # and by hand for the first layer alone: relu(x W + b + s x A B)
    ad_q = _nonzero_adapters(lora.lora_init(jax.random.key(2), params, rank=2, targets=r"^q_proj$"),
                             jax.random.key(4))
    w = ad_q.weights["q_proj"]
    p = params["q_proj"]
    h = nn.relu(x @ p["kernel"] + p["bias"] + ad_q.scale * (x @ w["lora_a"]) @ w["lora_b"])
    h = np.tanh(h @ params["block"]["inner"]["kernel"] + params["block"]["inner"]["bias"])
    want = h @ params["v_proj"]["kernel"] + params["v_proj"]["bias"]
    np.testing.assert_allclose(np.asarray(lora.with_lora(model.apply)(params, ad_q, x)), np.asarray(want),
                               rtol=1e-5, atol=1e-5)


def test_dropout_changes_outputs_only_with_rng(lm):
    model, params, tokens = lm
    ad = _nonzero_adapters(lora.lora_init(jax.random.key(4), params, dropout=0.5), jax.random.key(6))
    apply = lora.with_lora(model.apply)
    det, _ = apply(params, ad, tokens)
    det2, _ = apply(params, ad, tokens)
    drop, _ = apply(params, ad, tokens, dropout_rng=jax.random.key(7))
    np.testing.assert_array_equal(np.asarray(det), np.asarray(det2))
    assert float(jnp.abs(drop - det).max()) > 1e-4


def _nll(model, params, adapters, tokens):
    logits, _ = lora.with_lora(model.apply)(params, adapters, tokens)
    return losses.plan_nll(logits, tokens, jnp.ones(tokens.shape, bool), shift=True)


def test_gradients_only_on_adapters_and_finetune_raises_likelihood(lm):
    model, params, tokens = lm
    ad = lora.lora_init(jax.random.key(8), params, rank=8, alpha=16)
    # gradient wrt (params, adapters): we only ever differentiate adapters; check the base gets none by construction
    g_ad = jax.grad(lambda a: _nll(model, params, a, tokens))(ad)
    assert isinstance(g_ad, lora.LoraAdapters)
    b_grad = g_ad.weights["layers"]["self_attn"]["q_proj"]["lora_b"]
    assert float(jnp.abs(b_grad).max()) > 0  # B gets gradient at init (A does not, since B = 0)

    tx = optim.adamw(1e-2, total_steps=60, warmup_steps=5, weight_decay=0.0)
    opt_state = tx.init(ad)
    params_before = jax.tree.map(np.asarray, params)

    @run_jit  # 60 steps: XLA's optimisations on
    def step(ad, opt_state):
        loss, g = jax.value_and_grad(lambda a: _nll(model, params, a, tokens))(ad)
        upd, opt_state = tx.update(g, opt_state, ad)
        return optax.apply_updates(ad, upd), opt_state, loss

    first = float(_nll(model, params, ad, tokens))
    for _ in range(60):
        ad, opt_state, _ = step(ad, opt_state)
    last = float(_nll(model, params, ad, tokens))
    assert last < 0.5 * first, (first, last)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(params_before)):
        np.testing.assert_array_equal(np.asarray(a), b)  # base weights untouched
