"""Losses of EMAC+ as pure functions of arrays: no model calls inside; safe under jit, vmap and grad.

* `sequence_logprobs`: log-probabilities of (response) token sequences from a causal LM's logits.
* `dpo_loss`: Eq. 2 of the paper (DPO) and its family: conservative DPO (label smoothing), hinge, IPO, robust DPO,
  with an optional NLL term on the chosen sequence (EMMA's `mix_ratio`, TRL's RPO) and a pair mask.
* `token_cross_entropy`: token-level cross-entropy, the paper's "w/ CE loss" ablation.
* `plan_nll`: Eq. 3, the negative log-likelihood of the corrected plan's tokens only.

Conventions. `sequence_logprobs` takes the *unshifted* tokens of the whole sequence (prompt and response) and does
the next-token shift inside: `logits[:, t]` scores `tokens[:, t + 1]`, and `mask[:, t + 1]` says whether that token
counts. `token_cross_entropy` and `plan_nll` take *aligned* targets by default (`logits[:, t]` scores
`targets[:, t]`, as `optax.softmax_cross_entropy_with_integer_labels`); pass `shift=True` to give them the
unshifted sequence instead. All arithmetic is float32 whatever the logits' dtype.

Example (composing the losses in one's own code; a toy with random logits):

    >>> import jax, jax.numpy as jnp
    >>> from emac_jax import losses
    >>> logits = jax.random.normal(jax.random.key(0), (4, 6, 11))      # float[B, T, V] from any causal LM
    >>> tokens = jax.random.randint(jax.random.key(1), (4, 6), 0, 11)  # int[B, T]: prompt + response
    >>> response = jnp.arange(6)[None] >= 3                            # bool[1 or B, T]: score the response only
    >>> logps = losses.sequence_logprobs(logits, tokens, jnp.broadcast_to(response, (4, 6)))  # float32[4]
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from emac_jax import checks

__all__ = [
    "LOSS_TYPES",
    "sequence_logprobs",
    "token_logprobs",
    "dpo_loss",
    "token_cross_entropy",
    "plan_nll",
]

LOSS_TYPES = ("sigmoid", "hinge", "ipo", "robust")


def _check_lm_inputs(fn: str, logits: Any, tokens: Any, mask: Any, tokens_name: str) -> None:
    shape = checks.check_rank(fn, "logits", logits, 3, "float[B, T, V]")
    checks.check_floating(fn, "logits", logits, "float[B, T, V]")
    checks.check_shape(fn, tokens_name, tokens, shape[:2], "int[B, T]", "the first two axes of `logits`")
    checks.check_integer(fn, tokens_name, tokens, "int[B, T]")
    checks.check_shape(fn, "mask", mask, shape[:2], "bool[B, T]", "the first two axes of `logits`")
    checks.check_mask_dtype(fn, "mask", mask, "bool[B, T]")


def token_logprobs(logits: jax.Array, targets: jax.Array) -> jax.Array:
    """log p(targets[b, t] | logits[b, t]) as float32[B, T] (aligned: no shift).

    Computed as `logit[target] - logsumexp(logits)` in float32, so it never materialises a second [B, T, V] array
    of log-probabilities and stays finite for extreme logits.
    """
    logits = logits.astype(jnp.float32)
    picked = jnp.take_along_axis(logits, targets[..., None].astype(jnp.int32), axis=-1)[..., 0]
    return picked - jax.nn.logsumexp(logits, axis=-1)


def sequence_logprobs(
    logits: jax.Array, tokens: jax.Array, mask: jax.Array, *, average: bool = False
) -> jax.Array:
    """Log-probability of each sequence's masked tokens under a causal LM.

    Args:
      logits: float[B, T, V], the LM's output at every position of `tokens` (position t predicts token t + 1).
      tokens: int[B, T], the whole sequence (e.g. visual-prompt text + response), *not* shifted.
      mask: bool[B, T], which tokens of `tokens` are scored (e.g. the response's); `mask[:, 0]` is ignored since
        nothing predicts the first token.
      average: if True, divide by the number of scored tokens (EMMA and IPO use length-averaged log-probs).
        Rows with no scored token give 0.

    Returns:
      float32[B]: sum (or mean) over t >= 1 of `mask[b, t] * log p(tokens[b, t] | tokens[b, :t])`.
    """
    _check_lm_inputs("sequence_logprobs", logits, tokens, mask, "tokens")
    logp = token_logprobs(logits[:, :-1], tokens[:, 1:])
    weight = mask[:, 1:].astype(jnp.float32)
    total = jnp.sum(logp * weight, axis=-1)
    if average:
        total = total / jnp.maximum(jnp.sum(weight, axis=-1), 1.0)
    return total


def _dpo_per_pair(d: jax.Array, beta: float, loss_type: str, eps: float) -> jax.Array:
    z = beta * d
    if loss_type == "sigmoid":
        return -(1.0 - eps) * jax.nn.log_sigmoid(z) - eps * jax.nn.log_sigmoid(-z)
    if loss_type == "hinge":
        return jax.nn.relu(1.0 - z)
    if loss_type == "ipo":
        return (d - 1.0 / (2.0 * beta)) ** 2
    if loss_type == "robust":
        return (-(1.0 - eps) * jax.nn.log_sigmoid(z) + eps * jax.nn.log_sigmoid(-z)) / (1.0 - 2.0 * eps)
    raise ValueError(f"dpo_loss: unknown loss_type {loss_type!r}; valid: {', '.join(LOSS_TYPES)}.")


def dpo_loss(
    policy_chosen_logps: jax.Array,
    policy_rejected_logps: jax.Array,
    reference_chosen_logps: jax.Array,
    reference_rejected_logps: jax.Array,
    *,
    beta: float = 0.1,
    loss_type: str = "sigmoid",
    label_smoothing: float = 0.0,
    chosen_nll: jax.Array | None = None,
    nll_weight: float = 0.0,
    pair_mask: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Direct Preference Optimization (Eq. 2) and its variants, on precomputed sequence log-probs.

    With `d = (pc - rc) - (pr - rr)` (policy/reference, chosen/rejected) and `z = beta * d`, per pair:

    * `sigmoid`: `-(1 - eps) log s(z) - eps log s(-z)`: DPO; with `eps = label_smoothing > 0`, conservative DPO.
    * `hinge`: `relu(1 - z)` (SLiC).
    * `ipo`: `(d - 1 / (2 beta))^2` on the log-probs exactly as given. IPO is defined on *length-averaged*
      log-probs: compute them with `sequence_logprobs(..., average=True)` for IPO.
    * `robust`: `(-(1 - eps) log s(z) + eps log s(-z)) / (1 - 2 eps)` (robust DPO under label noise eps).

    The preference term is averaged over the pairs that `pair_mask` keeps (pairs whose two sides are equal carry no
    preference: drop them); `nll_weight * mean(chosen_nll)` over *all* pairs is added (EMMA's `mix_ratio`, TRL's
    RPO), so the NLL still acts on dropped pairs. With every pair dropped the preference term is 0.

    Args:
      policy_chosen_logps, policy_rejected_logps, reference_chosen_logps, reference_rejected_logps: float[B].
      beta: the inverse temperature (0.1 in the paper). Must be > 0.
      loss_type: one of `LOSS_TYPES`.
      label_smoothing: eps in [0, 0.5) (only `sigmoid` and `robust` use it).
      chosen_nll: float[B], a per-pair NLL of the chosen sequence (e.g. `-sequence_logprobs(..., average=True)`);
        required when `nll_weight > 0`.
      nll_weight: weight of the NLL term.
      pair_mask: bool[B], pairs that enter the preference term (default: all).

    Returns:
      `(loss, metrics)`: loss is a float32 scalar; metrics (TRL's names) are float32 scalars over the kept pairs:
      `rewards/chosen`, `rewards/rejected` (beta times the log-ratio), `rewards/accuracies`, `rewards/margins`,
      `logps/chosen`, `logps/rejected`; plus `loss/preference`, `loss/nll` and `pairs/masked` (pairs dropped).
    """
    fn = "dpo_loss"
    if loss_type not in LOSS_TYPES:
        raise ValueError(f"{fn}: unknown loss_type {loss_type!r}; valid: {', '.join(LOSS_TYPES)}.")
    if isinstance(beta, (int, float)) and not beta > 0:
        raise ValueError(f"{fn}: beta must be > 0 (got {beta}); the paper uses 0.1.")
    if isinstance(label_smoothing, (int, float)) and not 0.0 <= label_smoothing < 0.5:
        raise ValueError(f"{fn}: label_smoothing must be in [0, 0.5) (got {label_smoothing}).")
    names = ("policy_chosen_logps", "policy_rejected_logps", "reference_chosen_logps", "reference_rejected_logps")
    arrays = (policy_chosen_logps, policy_rejected_logps, reference_chosen_logps, reference_rejected_logps)
    (batch,) = checks.check_rank(fn, names[0], arrays[0], 1, "float[B]")
    for name, x in zip(names, arrays):
        checks.check_shape(fn, name, x, (batch,), "float[B]", f"the batch of `{names[0]}`")
        checks.check_floating(fn, name, x, "float[B]")
    pc, pr, rc, rr = (x.astype(jnp.float32) for x in arrays)

    if pair_mask is None:
        keep = jnp.ones((batch,), jnp.float32)
    else:
        checks.check_shape(fn, "pair_mask", pair_mask, (batch,), "bool[B]", f"the batch of `{names[0]}`")
        checks.check_mask_dtype(fn, "pair_mask", pair_mask, "bool[B]")
        keep = pair_mask.astype(jnp.float32)
    kept = jnp.sum(keep)
    denom = jnp.maximum(kept, 1.0)

    chosen_ratio, rejected_ratio = pc - rc, pr - rr
    per_pair = _dpo_per_pair(chosen_ratio - rejected_ratio, beta, loss_type, label_smoothing)
    # jnp.where (not a product) so that a non-finite value in a dropped pair cannot leak into the loss.
    preference = jnp.sum(jnp.where(keep > 0, per_pair, 0.0)) / denom

    if chosen_nll is not None:
        checks.check_shape(fn, "chosen_nll", chosen_nll, (batch,), "float[B]", f"the batch of `{names[0]}`")
        checks.check_floating(fn, "chosen_nll", chosen_nll, "float[B]")
        nll = jnp.mean(chosen_nll.astype(jnp.float32))
    elif not (isinstance(nll_weight, (int, float)) and nll_weight == 0.0):
        raise ValueError(f"{fn}: nll_weight={nll_weight} needs `chosen_nll` (float[B]); pass it or set 0.")
    else:
        nll = jnp.zeros((), jnp.float32)
    loss = preference + nll_weight * nll

    def kept_mean(x):
        return jnp.sum(jnp.where(keep > 0, x, 0.0)) / denom

    chosen_rewards, rejected_rewards = beta * chosen_ratio, beta * rejected_ratio
    metrics = {
        "rewards/chosen": kept_mean(chosen_rewards),
        "rewards/rejected": kept_mean(rejected_rewards),
        "rewards/accuracies": kept_mean((chosen_rewards > rejected_rewards).astype(jnp.float32)),
        "rewards/margins": kept_mean(chosen_rewards - rejected_rewards),
        "logps/chosen": kept_mean(pc),
        "logps/rejected": kept_mean(pr),
        "loss/preference": preference,
        "loss/nll": nll,
        "pairs/masked": batch - kept,
    }
    return loss, metrics


def _aligned(fn: str, logits, targets, mask, shift: bool):
    _check_lm_inputs(fn, logits, targets, mask, "targets")
    if shift:
        return logits[:, :-1], targets[:, 1:], mask[:, 1:]
    return logits, targets, mask


def token_cross_entropy(
    logits: jax.Array, targets: jax.Array, mask: jax.Array, *, shift: bool = False
) -> jax.Array:
    """Mean token-level cross-entropy over the masked tokens of the batch (the "w/ CE loss" ablation).

    Args:
      logits: float[B, T, V]. targets: int[B, T]. mask: bool[B, T].
      shift: False: `logits[:, t]` scores `targets[:, t]`. True: `targets` is the unshifted sequence and
        `logits[:, t]` scores `targets[:, t + 1]` (as `sequence_logprobs`).

    Returns:
      float32 scalar: `-sum(mask * log p) / max(sum(mask), 1)`; 0 when nothing is masked in.
    """
    logits, targets, mask = _aligned("token_cross_entropy", logits, targets, mask, shift)
    weight = mask.astype(jnp.float32)
    nll = -token_logprobs(logits, targets)
    return jnp.sum(nll * weight) / jnp.maximum(jnp.sum(weight), 1.0)


def plan_nll(
    logits: jax.Array, targets: jax.Array, mask: jax.Array, *, shift: bool = False, average: bool = False,
    weight: jax.Array | None = None,
) -> jax.Array:
    """Eq. 3: `-sum_i log P(x*_{a,i} | s_t, g, x*_{a,<i})` over the corrected plan's tokens, mean over plans.

    Args:
      logits: float[B, T, V], the expert LM's outputs over prompt (state, goal, memory) + corrected plan.
      targets: int[B, T]. mask: bool[B, T], True exactly on the corrected plan's tokens (prompt tokens excluded).
      shift: as in `token_cross_entropy`.
      average: divide each plan's NLL by its length before the batch mean.
      weight: optional float[B] row weights (e.g. 0 for the empty slots of a fixed-size batch): the mean is then
        `sum(nll * weight) / max(sum(weight), 1)`.

    Returns:
      float32 scalar: the batch mean of per-plan summed (or length-averaged) NLL; all-masked rows contribute 0.
    """
    logits, targets, mask = _aligned("plan_nll", logits, targets, mask, shift)
    tokens = mask.astype(jnp.float32)
    per_plan = -jnp.sum(token_logprobs(logits, targets) * tokens, axis=-1)
    if average:
        per_plan = per_plan / jnp.maximum(jnp.sum(tokens, axis=-1), 1.0)
    if weight is None:
        return jnp.mean(per_plan)
    w = jnp.asarray(weight, jnp.float32)
    if w.shape != per_plan.shape:
        raise ValueError(f"plan_nll: `weight` has shape {w.shape}; expected float[B={per_plan.shape[0]}].")
    return jnp.sum(per_plan * w) / jnp.maximum(jnp.sum(w), 1.0)
