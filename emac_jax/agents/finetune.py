"""The expert's LoRA fine-tune on its verified replans (Eq. 3): only the adapters train; base weights stay frozen.

    tx = optim.adamw(2e-4, total_steps=40 * steps_per_epoch, warmup_steps=12)   # the paper's LoRA rows
    step = make_finetune_step(expert_model, tx)
    adapters, opt_state, metrics = jax.jit(step, donate_argnums=(0, 1))(adapters, opt_state, batch, params)
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from emac_jax import checks, optim
from emac_jax.lora import LoraAdapters, with_lora
from emac_jax.losses import plan_nll, token_logprobs
from emac_jax.nn.decoder import DecoderLM

__all__ = ["PlanBatch", "make_finetune_step", "finetune_adapters"]


@struct.dataclass
class PlanBatch:
    """B prompts (state s_t, goal g, memory) each followed by its corrected plan x*_a, right-padded.

    Attributes:
      tokens: int32[B, T], unshifted.
      attention: bool[B, T], False on padding.
      plan_mask: bool[B, T], True exactly on the corrected plan's tokens (the ones Eq. 3 scores).
      weight: float32[B], 1 for real rows, 0 for empty slots of a fixed-size batch.
    """

    tokens: jax.Array
    attention: jax.Array
    plan_mask: jax.Array
    weight: jax.Array

    def validate(self) -> None:
        fn = "PlanBatch"
        b, t = checks.check_rank(fn, "tokens", self.tokens, 2, "int32[B, T]")
        checks.check_integer(fn, "tokens", self.tokens, "int32[B, T]")
        checks.check_shape(fn, "attention", self.attention, (b, t), "bool[B, T]", "the shape of `tokens`")
        checks.check_shape(fn, "plan_mask", self.plan_mask, (b, t), "bool[B, T]", "the shape of `tokens`")
        checks.check_shape(fn, "weight", self.weight, (b,), "float32[B]", "the batch of `tokens`")


def plan_logprobs(model: DecoderLM, params, adapters: LoraAdapters | None, batch: PlanBatch, dropout_rng=None):
    """Per-row summed log-probability of the plan tokens and their count: `(float32[B], float32[B])`."""
    batch.validate()
    logits, _ = with_lora(model.apply)(params, adapters, batch.tokens, batch.attention, dropout_rng=dropout_rng)
    mask = (batch.plan_mask & batch.attention)[:, 1:].astype(jnp.float32)
    logp = token_logprobs(logits[:, :-1], batch.tokens[:, 1:])
    return jnp.sum(logp * mask, axis=-1), jnp.sum(mask, axis=-1)


def make_finetune_step(model: DecoderLM, optimizer: optax.GradientTransformation, *, average: bool = False
                       ) -> Callable:
    """`step(adapters, opt_state, batch, params, dropout_rng=None, *, update_scale=None) -> (adapters, opt_state,
    metrics)`; `update_scale` (a float or traced float32[]) multiplies the optimizer's update (AdamW: the learning
    rate).

    The loss is Eq. 3 (`losses.plan_nll`), `-sum_i log P(x*_{a,i} | s_t, g, x*_{a,<i})`, averaged over the rows
    with weight > 0 (per-token averaged within a row when `average`). Gradients exist for the adapters only;
    `params` (the frozen base LM) is an argument rather than a closed-over constant so that large models are not
    baked into the program.
    """

    def step(adapters: LoraAdapters, opt_state, batch: PlanBatch, params, dropout_rng=None, *,
             update_scale=None):
        w = batch.weight.astype(jnp.float32)

        def loss_fn(ad):
            batch.validate()
            logits, _ = with_lora(model.apply)(params, ad, batch.tokens, batch.attention, dropout_rng=dropout_rng)
            mask = batch.plan_mask & batch.attention
            n = jnp.sum(mask[:, 1:].astype(jnp.float32), axis=-1)
            return plan_nll(logits, batch.tokens, mask, shift=True, average=average, weight=w), n

        (loss, n), grads = jax.value_and_grad(loss_fn, has_aux=True)(adapters)
        updates, opt_state = optimizer.update(grads, opt_state, adapters)
        if update_scale is not None:
            updates = jax.tree.map(lambda u: u * update_scale, updates)
        adapters = optax.apply_updates(adapters, updates)
        metrics = {"lora/loss": loss, "lora/grad_norm": optax.tree.norm(grads),
                   "lora/plan_tokens": jnp.sum(n * (w > 0))}
        return adapters, opt_state, metrics

    return step


def finetune_adapters(model: DecoderLM, params, adapters: LoraAdapters, batch: PlanBatch, *, steps: int,
                      learning_rate: float, warmup_steps: int | None = None):
    """One host-side LoRA round: `steps` AdamW steps of Eq. 3 on one fixed batch (e.g. a trial's verified replans,
    `expert.retro_batch`), linear warm-up (default steps // 10) then decay to 0. Returns (adapters, metrics of the
    last step as floats); the adapters unchanged and `{}` when no row has weight > 0."""
    if steps < 1:
        raise ValueError(f"finetune_adapters: steps must be >= 1 (got {steps}).")
    batch.validate()
    if float(jnp.sum(batch.weight)) == 0:
        return adapters, {}
    warm = max(steps // 10, 1) if warmup_steps is None else warmup_steps
    tx = optim.adamw(learning_rate, total_steps=steps, warmup_steps=warm, weight_decay=0.0)
    step = jax.jit(make_finetune_step(model, tx), donate_argnums=(0, 1))
    opt_state = tx.init(adapters)
    adapters = jax.tree.map(jnp.copy, adapters)  # the caller's adapters stay valid
    m = {}
    for _ in range(steps):
        adapters, opt_state, m = step(adapters, opt_state, batch, params)
    return adapters, {k: float(v) for k, v in m.items()}
