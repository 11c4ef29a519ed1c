"""DecoderLM: KV-cached decoding == full forward, beam 1 == greedy, jit == no-jit, vmap == loop, no retracing."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emac_jax.nn import DecoderLM, beam_search, get_preset, init_cache, lm_beam_search, lm_generate, lm_prefill
from emac_jax.nn.decoder import rotary

CFG = get_preset("tiny").lm


@pytest.fixture(scope="module")
def lm():
    model = DecoderLM(CFG)
    tokens = jax.random.randint(jax.random.key(0), (3, 10), 1, CFG.vocab_size)
    params = jax.jit(model.init)(jax.random.key(1), tokens)["params"]
    return model, params, tokens


def test_param_names_are_llama_names(lm):
    _, params, _ = lm
    assert set(params) == {"embed_tokens", "layers", "norm", "lm_head"}
    assert set(params["layers"]["self_attn"]) == {"q_proj", "k_proj", "v_proj", "o_proj"}
    assert set(params["layers"]["mlp"]) == {"gate_proj", "up_proj", "down_proj"}
    # grouped-query attention: k/v project to num_kv_heads * head_dim
    assert params["layers"]["self_attn"]["k_proj"]["kernel"].shape == (CFG.num_layers, CFG.dim,
                                                                        CFG.num_kv_heads * CFG.resolved_head_dim)


def test_rotary_is_a_rotation_and_relative():
    x = jax.random.normal(jax.random.key(0), (1, 5, 2, 8))
    pos = jnp.arange(5)[None]
    y = rotary(x, pos, 10000.0)
    np.testing.assert_allclose(np.linalg.norm(y, axis=-1), np.linalg.norm(x, axis=-1), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(rotary(x, pos * 0, 10000.0)), np.asarray(x), rtol=1e-6)
    # q.k depends on positions only through their difference
    q, k = x[:, :1], x[:, 1:2]
    dot = lambda a, b: float(jnp.sum(rotary(q, jnp.array([[a]]), 1e4) * rotary(k, jnp.array([[b]]), 1e4)))  # noqa
    assert dot(3, 1) == pytest.approx(dot(7, 5), rel=1e-4)


def test_left_padding_does_not_change_logits(lm):
    model, params, tokens = lm
    full, _ = model.apply({"params": params}, tokens[:1, 3:])
    padded = tokens[:1].at[:, :3].set(0)
    mask = jnp.arange(10)[None] >= 3
    out, _ = model.apply({"params": params}, padded, mask)
    np.testing.assert_allclose(np.asarray(out[:, 3:]), np.asarray(full), rtol=1e-5, atol=1e-5)


def test_cached_incremental_equals_full_forward(lm):
    model, params, tokens = lm
    mask = jnp.ones(tokens.shape, bool).at[1, :4].set(False).at[2, :1].set(False)  # left padding
    full, _ = model.apply({"params": params}, tokens, mask)
    cache = init_cache(CFG, 3, 16)
    out, cache = model.apply({"params": params}, tokens[:, :5], mask[:, :5], cache=cache)
    pieces = [out]
    for t in range(5, 10):
        out, cache = model.apply({"params": params}, tokens[:, t:t + 1], mask[:, t:t + 1], cache=cache)
        pieces.append(out)
    inc = jnp.concatenate(pieces, axis=1)
    m = np.asarray(mask)[..., None]
    np.testing.assert_allclose(np.where(m, np.asarray(inc), 0), np.where(m, np.asarray(full), 0), atol=2e-5)
    assert int(cache.index) == 10
    np.testing.assert_array_equal(np.asarray(cache.positions), np.asarray(mask.sum(-1)))


def test_greedy_generation_matches_argmax_of_full_forward(lm):
    model, params, tokens = lm
    prompt = tokens[:, :4]
    gen, lengths = lm_generate(model, params, prompt, max_new_tokens=5)
    # teacher forcing on the generated sequence: each generated token is the argmax of the full (uncached) pass
    logits, _ = jax.jit(model.apply)({"params": params}, jnp.concatenate([prompt, gen], 1))
    np.testing.assert_array_equal(np.asarray(gen), np.asarray(jnp.argmax(logits[:, 3:-1], -1)))
    np.testing.assert_array_equal(np.asarray(lengths), 5)


def test_beam_1_equals_greedy_and_beams_are_ranked(lm):
    model, params, tokens = lm
    prompt = tokens[:, :4]
    greedy, _ = lm_generate(model, params, prompt, max_new_tokens=6)
    beams, scores = lm_beam_search(model, params, prompt, beam_size=1, max_new_tokens=6, length_penalty=0.0)
    np.testing.assert_array_equal(np.asarray(beams[:, 0]), np.asarray(greedy))
    beams5, scores5 = lm_beam_search(model, params, prompt, beam_size=5, max_new_tokens=6, length_penalty=0.0)
    assert np.all(np.diff(np.asarray(scores5), axis=-1) <= 1e-6)  # best first
    # the reported score is the sequence's true log-probability (full forward, no cache)
    seq = jnp.concatenate([prompt, beams5[:, 0]], 1)
    logits, _ = model.apply({"params": params}, seq)
    logp = jax.nn.log_softmax(logits[:, 3:-1], -1)
    true = jnp.take_along_axis(logp, beams5[:, 0][..., None], -1)[..., 0].sum(-1)
    np.testing.assert_allclose(np.asarray(scores5[:, 0]), np.asarray(true), rtol=1e-4, atol=1e-4)
    assert np.all(np.asarray(scores5[:, 0]) >= np.asarray(scores[:, 0]) - 1e-4)  # beam 5 finds >= greedy


def test_eos_stops_and_pads():
    v = 6
    # a fake decoder: logits prefer token (last + 1) mod v; eos = 3
    first = jax.nn.one_hot(jnp.array([1, 2]), v) * 10.0

    def decode_fn(tok, cache):
        return jax.nn.one_hot((tok + 1) % v, v) * 10.0, cache

    cache = init_cache(CFG, 2, 4)
    toks, lengths = beam_search_free_sample(first, cache, decode_fn)
    np.testing.assert_array_equal(np.asarray(toks), [[1, 2, 3, 0, 0], [2, 3, 0, 0, 0]])
    np.testing.assert_array_equal(np.asarray(lengths), [3, 2])
    beams, _ = beam_search(first, cache, decode_fn, beam_size=2, max_new_tokens=5, eos_id=3)
    np.testing.assert_array_equal(np.asarray(beams[:, 0]), [[1, 2, 3, 0, 0], [2, 3, 0, 0, 0]])


def beam_search_free_sample(first, cache, decode_fn):
    from emac_jax.nn import sample

    return sample(first, cache, decode_fn, max_new_tokens=5, eos_id=3)


def test_sampling_deterministic_under_seed_and_temperature(lm):
    model, params, tokens = lm
    prompt = tokens[:, :4]
    a, _ = lm_generate(model, params, prompt, max_new_tokens=6, key=jax.random.key(3), temperature=1.0)
    b, _ = lm_generate(model, params, prompt, max_new_tokens=6, key=jax.random.key(3), temperature=1.0)
    c, _ = lm_generate(model, params, prompt, max_new_tokens=6, key=jax.random.key(4), temperature=1.0)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.array_equal(np.asarray(a), np.asarray(c))
    with pytest.raises(ValueError, match="key"):
        lm_generate(model, params, prompt, max_new_tokens=2, temperature=1.0)


def test_jit_equals_no_jit_and_no_retrace(lm):
    model, params, tokens = lm
    traces = []

    def gen(params, prompt):
        traces.append(1)
        return lm_beam_search(model, params, prompt, beam_size=3, max_new_tokens=4)

    eager = gen(params, tokens[:, :4])
    jitted = jax.jit(gen)
    out1 = jitted(params, tokens[:, :4])
    out2 = jitted(params, tokens[:, 1:5])
    assert len(traces) == 2  # one eager call + one trace for both jitted calls
    np.testing.assert_array_equal(np.asarray(eager[0]), np.asarray(out1[0]))
    np.testing.assert_allclose(np.asarray(eager[1]), np.asarray(out1[1]), rtol=1e-5)
    assert out2[0].shape == out1[0].shape


def test_vmap_equals_python_loop(lm):
    model, params, tokens = lm

    def one(prompt):
        return lm_generate(model, params, prompt[None], max_new_tokens=4)[0][0]

    batched = jax.vmap(one)(tokens[:, :4])
    loop = np.stack([np.asarray(one(tokens[i, :4])) for i in range(3)])
    np.testing.assert_array_equal(np.asarray(batched), loop)


def test_bad_inputs(lm):
    model, params, tokens = lm
    with pytest.raises(ValueError, match="`tokens` has shape \\(10,\\); expected int\\[B, T\\]"):
        model.apply({"params": params}, tokens[0])
    with pytest.raises(ValueError, match="attention_mask"):
        model.apply({"params": params}, tokens, jnp.ones((3, 9), bool))
    with pytest.raises(ValueError, match="exceeds max_len"):
        model.apply({"params": params}, jnp.zeros((1, CFG.max_len + 1), jnp.int32))
    with pytest.raises(ValueError, match="integer dtype"):
        model.apply({"params": params}, tokens.astype(jnp.float32))
    with pytest.raises(ValueError, match="do not fit a cache"):
        model.apply({"params": params}, tokens, cache=init_cache(CFG, 3, 4))
    with pytest.raises(ValueError, match="cache_len"):
        lm_prefill(model, params, tokens, cache_len=4)
    with pytest.raises(ValueError, match="num_kv_heads"):
        dataclasses.replace(CFG, num_kv_heads=3)
