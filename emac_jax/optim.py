"""Optimizers of EMAC+: AdamW with linear warm-up then linear decay to 0, and trainable masks by regex.

The paper's hyperparameter tables train everything with "AdamW, a linear warm-up of the learning rate, then a
linear decay to a minimal learning rate of 0", and train only parts of the model: the VLM's linear projection
(DPO, behaviour cloning) or the expert's LoRA adapters (Eq. 3). `trainable_mask` selects leaves by regex over
their `/`-joined parameter paths (big_vision's habit), and `masked_adamw` applies AdamW to the selected leaves and
exact zeros to the rest (`optax.multi_transform` with `optax.set_to_zero`, so frozen leaves keep no optimizer
state and stay bit-identical through `optax.apply_updates`).

    >>> from emac_jax import optim
    >>> tx = optim.masked_adamw(params, trainable=r"^projection/", learning_rate=5e-6,
    ...                         total_steps=1000, warmup_steps=300, weight_decay=0.05)

For large frozen models, also consider `partition` / `combine`: differentiate only the trainable part so the
frozen part's gradients are never computed.
"""

from __future__ import annotations

import re
from typing import Any, Sequence

import jax
import optax

__all__ = [
    "linear_warmup_decay",
    "adamw",
    "trainable_mask",
    "masked_adamw",
    "partition",
    "combine",
    "param_paths",
    "path_name",
]


def linear_warmup_decay(peak_value: float, total_steps: int, warmup_steps: int = 0) -> optax.Schedule:
    """0 -> `peak_value` linearly over `warmup_steps`, then linearly to 0 at `total_steps` (0 after that)."""
    if total_steps <= 0:
        raise ValueError(f"linear_warmup_decay: total_steps must be > 0 (got {total_steps}).")
    if not 0 <= warmup_steps <= total_steps:
        raise ValueError(
            f"linear_warmup_decay: warmup_steps must be in [0, total_steps={total_steps}] (got {warmup_steps})."
        )
    warm = optax.linear_schedule(0.0, peak_value, warmup_steps) if warmup_steps else None
    decay = optax.linear_schedule(peak_value, 0.0, total_steps - warmup_steps)
    if warm is None:
        return decay
    return optax.join_schedules([warm, decay], [warmup_steps])


def adamw(
    learning_rate: float,
    total_steps: int,
    warmup_steps: int = 0,
    *,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
    weight_decay: float = 0.05,
    clip_norm: float | None = None,
) -> optax.GradientTransformation:
    """AdamW on the `linear_warmup_decay` schedule (the paper's tables: betas (0.9, 0.999), weight decay 0.05)."""
    tx = optax.adamw(
        linear_warmup_decay(learning_rate, total_steps, warmup_steps), b1=b1, b2=b2, eps=eps,
        weight_decay=weight_decay,
    )
    if clip_norm is not None:
        tx = optax.chain(optax.clip_by_global_norm(clip_norm), tx)
    return tx


def path_name(path) -> str:
    """A `jax.tree_util` key path as a `/`-joined string of its dict keys, attribute names and sequence indices."""
    return "/".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)


def param_paths(params: Any) -> list[str]:
    """Every leaf's `/`-joined path, e.g. `vit/blocks/attn/query/kernel`."""
    return [path_name(path) for path, _ in jax.tree_util.tree_flatten_with_path(params)[0]]


def trainable_mask(params: Any, trainable: str | Sequence[str]) -> Any:
    """A pytree of bools like `params`: True where a pattern `re.search`es the leaf's path.

    Raises a ValueError when no leaf matches (a typo would silently freeze everything), listing some paths.
    """
    patterns = [trainable] if isinstance(trainable, str) else list(trainable)
    compiled = [re.compile(p) for p in patterns]

    def is_trainable(path, _):
        return any(c.search(path_name(path)) for c in compiled)

    mask = jax.tree_util.tree_map_with_path(is_trainable, params)
    if not any(jax.tree_util.tree_leaves(mask)):
        paths = param_paths(params)
        shown = ", ".join(paths[:10]) + (" ..." if len(paths) > 10 else "")
        raise ValueError(f"trainable_mask: {patterns} matches no parameter. Parameter paths: [{shown}].")
    return mask


def masked_adamw(
    params: Any,
    *,
    trainable: str | Sequence[str],
    learning_rate: float,
    total_steps: int,
    warmup_steps: int = 0,
    **adamw_kwargs,
) -> optax.GradientTransformation:
    """`adamw(...)` on the leaves of `params` that `trainable` selects; exact zero updates for the rest."""
    mask = trainable_mask(params, trainable)
    labels = jax.tree.map(lambda m: "train" if m else "freeze", mask)
    return optax.multi_transform(
        {
            "train": adamw(learning_rate, total_steps, warmup_steps, **adamw_kwargs),
            "freeze": optax.set_to_zero(),
        },
        labels,
    )


def partition(params: Any, trainable: str | Sequence[str]) -> tuple[Any, Any]:
    """Splits `params` into `(trainable, frozen)`, two trees of the same structure with None in the other's leaves.

    Differentiate a loss with respect to `trainable` only: `jax.grad(lambda t: loss(combine(t, frozen)))(trainable)`.
    """
    mask = trainable_mask(params, trainable)
    train = jax.tree.map(lambda p, m: p if m else None, params, mask)
    frozen = jax.tree.map(lambda p, m: None if m else p, params, mask)
    return train, frozen


def combine(trainable: Any, frozen: Any) -> Any:
    """Inverse of `partition`."""
    return jax.tree.map(lambda t, f: f if t is None else t, trainable, frozen, is_leaf=lambda x: x is None)
