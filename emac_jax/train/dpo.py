"""The DPO train step of the VLM (Eq. 2), projection-only, as one jittable pure function.

Only the projection trains, and pi_ref is a frozen copy of pi_theta, so the two models share every weight but the
projection. The step therefore runs the frozen ViT + Q-Former once per image, and the LM on chosen and rejected
sequences together (one forward over 2B rows, TRL's "concatenated forward") for the policy (with gradients into
the projection only) and for the reference projection (no gradients). Weight gradients of the frozen parts are
never formed.

    >>> init, step = make_dpo_step(model, optimizer=optim.adamw(5e-6, total_steps=1000, warmup_steps=300))
    >>> state = init(params)                    # pi_ref := the current projection
    >>> state, metrics = jax.jit(step, donate_argnums=0)(state, batch)
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from emac_jax import checks
from emac_jax.batches import PreferenceBatch
from emac_jax.envs.core import select
from emac_jax.losses import dpo_loss, sequence_logprobs, token_cross_entropy
from emac_jax.nn.vlm import PROJECTION, VLM
from emac_jax.optim import combine, partition

__all__ = ["PreferenceBatch", "DPOState", "make_dpo_step", "make_ce_step"]


@struct.dataclass
class DPOState:
    """`trainable`/`ref_trainable`: the projection subtrees of pi_theta and pi_ref; `frozen`: everything else."""

    step: jax.Array
    trainable: Any
    frozen: Any
    ref_trainable: Any
    opt_state: Any

    @property
    def params(self):
        return combine(self.trainable, self.frozen)


def make_dpo_step(
    model: VLM,
    *,
    optimizer: optax.GradientTransformation,
    beta: float = 0.1,
    loss_type: str = "sigmoid",
    label_smoothing: float = 0.0,
    nll_weight: float = 0.0,
    average: bool = False,
    trainable: str = PROJECTION,
    microbatches: int = 1,
) -> tuple[Callable[..., DPOState], Callable[[DPOState, PreferenceBatch], tuple[DPOState, dict]]]:
    """`(init(params) -> DPOState, step(state, batch) -> (state, metrics))` for DPO on the VLM's projection.

    `average=True` scores length-averaged log-probs (EMMA; use it for IPO). Pairs whose chosen and rejected
    responses are token-for-token equal are masked out of the preference term (their NLL term still counts).
    `microbatches=k` accumulates the gradient over k equal slices of the batch in a `lax.scan` (one optimizer
    update, activations of one slice at a time: how the paper's batch of 128 fits on one GPU at 7B); loss,
    gradient and metrics are those of the whole batch (every mean is re-weighted to the batch's counts).
    """
    dpo_loss(jnp.zeros(1), jnp.zeros(1), jnp.zeros(1), jnp.zeros(1), beta=beta, loss_type=loss_type,
             label_smoothing=label_smoothing)  # validates the options now, not at trace time
    if not isinstance(microbatches, int) or microbatches < 1:
        raise ValueError(f"make_dpo_step: microbatches={microbatches!r} must be an int >= 1.")
    beta_default, nll_weight_default = beta, nll_weight
    # the projection alone trains (the paper): the image features below it are computed once from the frozen tower
    # and carry no gradient; a larger trainable part (e.g. the Q-Former's top) computes them from the trained
    # parameters (pi_ref's from pi_ref's), so its gradient reaches them
    frozen_features = trainable == PROJECTION

    def image_features(train, state, image):
        if frozen_features:
            return jax.lax.stop_gradient(model.apply({"params": state.params}, image, method=VLM.image_features))
        return model.apply({"params": combine(train, state.frozen)}, image, method=VLM.image_features)

    def init(params) -> DPOState:
        train, frozen = partition(params, trainable)
        return DPOState(step=jnp.zeros((), jnp.int32), trainable=train, frozen=frozen,
                        ref_trainable=jax.tree.map(jnp.copy, train), opt_state=optimizer.init(train))

    def anchor_nll(train, state, anchor: PreferenceBatch, anchor_valid):
        """Mean over the valid rows of the length-averaged NLL of `anchor`'s chosen side (a supervised anchor:
        demonstrations replayed beside the pairs)."""
        features = image_features(train, state, anchor.image)
        attention = anchor.chosen_attention.astype(bool)
        params = combine(train, state.frozen)
        logits, _ = model.apply({"params": params}, features, anchor.chosen_tokens, attention,
                                method=VLM.logits_from_features)
        lp = sequence_logprobs(logits, anchor.chosen_tokens, anchor.chosen_response.astype(bool) & attention,
                               average=True)
        w = anchor_valid.astype(jnp.float32)
        return -jnp.sum(lp * w) / jnp.maximum(jnp.sum(w), 1.0)

    def slice_loss(train, state, mb: PreferenceBatch, valid, keep, b, n_valid, n_keep, beta_, nll_w):
        """(the slice's share of the batch loss, its share of the metrics) for one slice `mb` of the batch."""
        bs = mb.chosen_tokens.shape[0]
        tokens = jnp.concatenate([mb.chosen_tokens, mb.rejected_tokens], axis=0)
        attention = jnp.concatenate([mb.chosen_attention, mb.rejected_attention], axis=0).astype(bool)
        response = jnp.concatenate([mb.chosen_response, mb.rejected_response], axis=0).astype(bool) & attention

        fixed = image_features(None, state, mb.image) if frozen_features else None  # once, for both policies

        def logps(tr):
            params = combine(tr, state.frozen)
            features = fixed if frozen_features else image_features(tr, state, mb.image)
            features = jnp.concatenate([features, features], axis=0)
            logits, _ = model.apply({"params": params}, features, tokens, attention,
                                    method=VLM.logits_from_features)
            return sequence_logprobs(logits, tokens, response, average=average)

        ref = jax.lax.stop_gradient(logps(state.ref_trainable))
        chosen_len = jnp.maximum(jnp.sum(response[:bs, 1:], axis=-1), 1).astype(jnp.float32)
        lp = logps(train)
        nll = -lp[:bs] if average else -lp[:bs] / chosen_len
        nll = jnp.where(valid, nll, 0.0) * (b / jnp.maximum(n_valid, 1.0))  # its batch mean: over valid rows
        _, m = dpo_loss(lp[:bs], lp[bs:], ref[:bs], ref[bs:], beta=beta_, loss_type=loss_type,
                        label_smoothing=label_smoothing, chosen_nll=nll, nll_weight=nll_w, pair_mask=keep)
        if b == bs:  # one slice: the batch itself (no re-weighting at all)
            w_pref = w_nll = 1.0
        else:  # this slice's means -> its share of the batch's means
            w_pref = jnp.maximum(jnp.sum(keep), 1).astype(jnp.float32) / jnp.maximum(n_keep, 1.0)
            w_nll = bs / b
        metrics = {k: v * (w_nll if k == "loss/nll" else 1.0 if k == "pairs/masked" else w_pref)
                   for k, v in m.items()}
        return metrics["loss/preference"] + nll_w * metrics["loss/nll"], metrics

    def step(state: DPOState, batch: PreferenceBatch, valid: jax.Array | None = None, *, beta=None,
             update_scale=None, nll_weight=None, anchor: PreferenceBatch | None = None, anchor_valid=None,
             anchor_weight=1.0):
        """`valid: bool[B]` (optional) drops rows from every term (the empty slots of a buffer's minibatch); a
        minibatch with no valid row leaves the state unchanged (no weight decay either).

        `beta` (a float or a traced float32[]) overrides the step's beta, `nll_weight` the step's NLL weight;
        `update_scale` multiplies the optimizer's update (for AdamW: the learning rate, weight decay included). All
        may be values, so one compiled step serves a sweep over them under `jax.vmap`.

        `anchor` (a `PreferenceBatch` of N rows of which only the chosen side is read; `anchor_valid: bool[N]`)
        adds `anchor_weight` x the mean length-averaged NLL of its chosen responses to the loss: supervised rows
        (e.g. the demonstrations pi_ref was cloned from) replayed in every update, which keeps the policy near what
        it already did well (metric `loss/anchor`). A traced `anchor_weight` of 0 turns it off in one program."""
        batch.validate()
        b = batch.chosen_tokens.shape[0]
        if valid is None:
            valid = jnp.ones((b,), bool)
        checks.check_shape("dpo step", "valid", valid, (b,), "bool[B]", "the batch of `chosen_tokens`")
        if b % microbatches:
            raise ValueError(f"dpo step: a batch of {b} pairs does not split into microbatches={microbatches}; "
                             "use a batch size that is a multiple of it.")
        valid = valid.astype(bool)
        n_valid = jnp.sum(valid).astype(jnp.float32)
        beta_ = beta_default if beta is None else beta
        nll_w = nll_weight_default if nll_weight is None else nll_weight
        # A pair whose two sides are the same sequence carries no preference.
        att_c, att_r = batch.chosen_attention.astype(bool), batch.rejected_attention.astype(bool)
        same = jnp.all((jnp.where(att_c, batch.chosen_tokens, -1) == jnp.where(att_r, batch.rejected_tokens, -1))
                       & ((batch.chosen_response.astype(bool) & att_c) == (batch.rejected_response.astype(bool)
                                                                            & att_r)), axis=-1)
        keep = ~same & valid
        n_keep = jnp.sum(keep).astype(jnp.float32)
        grad_fn = jax.value_and_grad(slice_loss, has_aux=True)
        if microbatches == 1:
            (loss, metrics), grads = grad_fn(state.trainable, state, batch, valid, keep, b, n_valid, n_keep, beta_,
                                             nll_w)
        else:
            split = lambda x: x.reshape((microbatches, b // microbatches) + x.shape[1:])  # noqa: E731
            xs = jax.tree.map(split, (batch, valid, keep))

            def body(acc, x):
                mb, mv, mk = x
                (l, m), g = grad_fn(state.trainable, state, mb, mv, mk, b, n_valid, n_keep, beta_, nll_w)
                return jax.tree.map(jnp.add, acc, (l, m, g)), None

            zero = jax.tree.map(jnp.zeros_like, jax.eval_shape(
                lambda: grad_fn(state.trainable, state, jax.tree.map(lambda x: x[0], xs[0]), xs[1][0], xs[2][0],
                                b, n_valid, n_keep, beta_, nll_w)))
            zero = (zero[0][0], zero[0][1], zero[1])
            (loss, metrics, grads), _ = jax.lax.scan(body, zero, xs)
        if anchor is not None:
            if anchor_valid is None:
                anchor_valid = jnp.ones(anchor.chosen_tokens.shape[:1], bool)
            a_loss, a_grads = jax.value_and_grad(anchor_nll)(state.trainable, state, anchor, anchor_valid)
            grads = jax.tree.map(lambda g, ga: g + anchor_weight * ga, grads, a_grads)
            loss = loss + anchor_weight * a_loss
            metrics = {**metrics, "loss/anchor": a_loss}
        updates, opt_state = optimizer.update(grads, state.opt_state, state.trainable)
        if update_scale is not None:
            updates = jax.tree.map(lambda u: u * update_scale, updates)
        train = optax.apply_updates(state.trainable, updates)
        any_valid = n_valid > 0
        keep_if = lambda new, old: jax.tree.map(lambda a, c: jnp.where(any_valid, a, c), new, old)  # noqa: E731
        train, opt_state = keep_if(train, state.trainable), keep_if(opt_state, state.opt_state)
        metrics = {**metrics, "loss": loss, "grad_norm": optax.tree.norm(grads), "pairs/valid": n_valid}
        return state.replace(step=state.step + any_valid.astype(jnp.int32), trainable=train,
                             opt_state=opt_state), metrics

    return init, step


def make_ce_step(model: VLM, *, optimizer: optax.GradientTransformation) -> Callable[..., tuple[DPOState, dict]]:
    """`step(state, batch, valid, *, update_scale=1, anchor=None, anchor_valid=None, anchor_weight=0) -> (state,
    metrics)`: token cross-entropy on the chosen side of the pairs (the paper's CE ablation of the DPO step), on
    the same `DPOState` as `make_dpo_step`'s (its `init`), plus `anchor_weight` x the CE of `anchor`'s chosen side.
    The optimizer's update is scaled by `update_scale`; a batch without valid rows leaves the state unchanged.
    Metrics: `loss`, `loss/anchor`, `pairs/valid`."""
    def ce(train, frozen, b: PreferenceBatch, ok):
        logits = model.apply({"params": combine(train, frozen)}, b.image, b.chosen_tokens, b.chosen_attention)
        mask = b.chosen_response & b.chosen_attention & ok[:, None]
        return token_cross_entropy(logits, b.chosen_tokens, mask, shift=True)

    def step(state: DPOState, batch: PreferenceBatch, valid, *, update_scale=1.0, anchor=None, anchor_valid=None,
             anchor_weight=0.0):
        def loss_fn(train):
            main = ce(train, state.frozen, batch, valid)
            if anchor is None:
                return main, jnp.zeros((), jnp.float32)
            a_loss = ce(train, state.frozen, anchor, anchor_valid)
            return main + anchor_weight * a_loss, a_loss

        (loss, a_loss), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.trainable)
        updates, opt = optimizer.update(grads, state.opt_state, state.trainable)
        updates = jax.tree.map(lambda u: u * update_scale, updates)
        train = optax.apply_updates(state.trainable, updates)
        anyv = jnp.any(valid)
        new = state.replace(step=state.step + anyv.astype(jnp.int32), trainable=select(anyv, train, state.trainable),
                            opt_state=select(anyv, opt, state.opt_state))
        return new, {"loss": loss, "loss/anchor": a_loss, "pairs/valid": jnp.sum(valid).astype(jnp.float32)}

    return step
