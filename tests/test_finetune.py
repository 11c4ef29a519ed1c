"""The expert's LoRA step (Eq. 3): raises the likelihood of its replans, ignores empty rows, freezes the base."""

import jax
import jax.numpy as jnp
import numpy as np

from emac_jax import lora, optim
from emac_jax.agents.finetune import PlanBatch, make_finetune_step, plan_logprobs
from emac_jax.nn import DecoderLM, get_preset


def test_finetune_raises_plan_likelihood_and_only_adapters_move():
    cfg = get_preset("tiny").lm
    model = DecoderLM(cfg)
    rng = np.random.default_rng(0)
    b, t = 6, 14
    tokens = jnp.asarray(rng.integers(1, cfg.vocab_size, (b, t)), jnp.int32)
    lengths = np.array([14, 12, 10, 14, 9, 11])
    attention = jnp.asarray(np.arange(t)[None] < lengths[:, None])
    plan_mask = attention & (jnp.arange(t)[None] >= 6)  # prompt = first 6 tokens
    weight = jnp.array([1, 1, 1, 1, 0, 0], jnp.float32)  # the last two rows are empty slots
    batch = PlanBatch(tokens, attention, plan_mask, weight)
    params = jax.jit(model.init)(jax.random.key(0), tokens)["params"]
    adapters = lora.lora_init(jax.random.key(1), params, rank=8, alpha=16)
    tx = optim.adamw(1e-2, total_steps=40, warmup_steps=4, weight_decay=0.0)
    opt_state = tx.init(adapters)
    step = jax.jit(make_finetune_step(model, tx))
    before, _ = jax.jit(lambda a: plan_logprobs(model, params, a, batch))(adapters)
    frozen = jax.tree.map(np.asarray, params)
    for _ in range(40):
        adapters, opt_state, metrics = step(adapters, opt_state, batch, params)
    after, _ = jax.jit(lambda a: plan_logprobs(model, params, a, batch))(adapters)
    gain = np.asarray(after - before)
    assert np.all(gain[:4] > 5.0), gain  # the replans we trained on became much more likely
    assert float(metrics["lora/plan_tokens"]) == float(np.sum(np.asarray(plan_mask)[:4, 1:]))
    for a, f in zip(jax.tree.leaves(params), jax.tree.leaves(frozen)):
        assert np.asarray(a).tobytes() == f.tobytes()


def test_empty_rows_get_no_gradient():
    cfg = get_preset("tiny").lm
    model = DecoderLM(cfg)
    tokens = jnp.ones((2, 6), jnp.int32)
    params = jax.jit(model.init)(jax.random.key(0), tokens)["params"]
    adapters = lora.lora_init(jax.random.key(1), params)
    tx = optim.adamw(1e-2, total_steps=2, weight_decay=0.0)  # no decay: zero gradients must mean no change
    batch = PlanBatch(tokens, jnp.ones((2, 6), bool), jnp.ones((2, 6), bool), jnp.zeros((2,), jnp.float32))
    new, _, m = jax.jit(make_finetune_step(model, tx))(adapters, tx.init(adapters), batch, params)
    assert float(m["lora/loss"]) == 0.0 and float(m["lora/grad_norm"]) == 0.0
    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(adapters)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
