"""LoRA (Hu et al., 2021) as a transform of parameter pytrees, for any Flax linen model built from `nn.Dense`.

The adapters live outside the model's parameters: `lora_init` reads a parameter tree, finds the Dense kernels whose
module path matches `targets`, and returns `LoraAdapters` (A random, B zero, as PEFT). The base parameters are
never touched: `with_lora(model.apply)` runs the model with the low-rank update added on the fly,
`y = x W + b + scale * dropout(x) A B`, without materialising `W + scale A B`; `merge` / `unmerge` fold the update
into (or out of) the kernels for inference or export.

    >>> import flax.linen as nn, jax, jax.numpy as jnp
    >>> from emac_jax import lora
    >>> model = nn.Dense(4, name="q_proj")  # any module tree of Dense layers works (also under nn.scan)
    >>> params = model.init(jax.random.key(0), jnp.ones((1, 3)))["params"]
    >>> adapters = lora.lora_init(jax.random.key(1), params, rank=2, targets=r".*")
    >>> y = lora.with_lora(model.apply)(params, adapters, jnp.ones((1, 3)))  # == model.apply at init (B = 0)

Kernels are matched by their module path, `/`-joined (e.g. `lm/layers/attn/q_proj`), with `re.search`. Kernels may
carry leading stacked axes (`[..., in, out]`, as `nn.scan` over layers makes them); the adapters get the same
leading axes (`A: [..., in, r]`, `B: [..., r, out]`). Models that scan over layers must list the `lora` collection
in the scan's `variable_axes` (emac_jax.nn's modules do).
"""

from __future__ import annotations

import math
import re
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct
from flax.core import unfreeze

from emac_jax.optim import path_name

__all__ = ["LoraAdapters", "lora_init", "with_lora", "merge", "unmerge", "adapter_paths", "COLLECTION"]

COLLECTION = "lora"
_DROPOUT_RNG = "lora_dropout"


@struct.dataclass
class LoraAdapters:
    """LoRA adapters for a parameter tree.

    Attributes:
      weights: nested dict mirroring the parameter tree down to each adapted Dense module, holding
        `{"lora_a": float32[..., in, r], "lora_b": float32[..., r, out]}` there.
      scale: `alpha / rank` (or `alpha / sqrt(rank)` with rsLoRA). Static.
      rank: r. Static.
      dropout: dropout rate on the adapter's input (PEFT's `lora_dropout`). Static.
    """

    weights: dict
    scale: float = struct.field(pytree_node=False)
    rank: int = struct.field(pytree_node=False)
    dropout: float = struct.field(pytree_node=False, default=0.0)


def _dense_kernels(params) -> list[tuple[tuple[str, ...], jax.Array]]:
    """(module path, kernel) for every `kernel` leaf with >= 2 axes."""
    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(unfreeze(params))[0]:
        keys = tuple(str(getattr(k, "key", k)) for k in path)
        if keys and keys[-1] == "kernel" and len(jnp.shape(leaf)) >= 2:
            out.append((keys[:-1], leaf))
    return out


def adapter_paths(adapters: LoraAdapters) -> list[str]:
    """The module paths that carry adapters, e.g. `['lm/layers/attn/q_proj', 'lm/layers/attn/v_proj']`."""
    names = [path_name(path) for path, _ in jax.tree_util.tree_flatten_with_path(adapters.weights)[0]]
    return [n[: -len("/lora_a")] for n in names if n.endswith("/lora_a")]


def lora_init(
    key: jax.Array,
    params: Any,
    *,
    rank: int = 8,
    alpha: float | None = None,
    targets: str = r"(q_proj|v_proj)",
    rslora: bool = False,
    dropout: float = 0.0,
    dtype: Any = jnp.float32,
) -> LoraAdapters:
    """Creates adapters for every Dense kernel of `params` whose module path matches `targets`.

    Args:
      key: PRNG key for A.
      params: the model's `params` collection (a nested dict of arrays, or of ShapeDtypeStructs is not enough:
        only shapes are read, so `jax.eval_shape` output works too).
      rank: r (> 0). alpha: the LoRA alpha; default `rank` (scale 1). rslora: scale by `alpha / sqrt(rank)`.
      targets: regex searched in each module path (`lm/layers/attn/q_proj`). The paper adapts q and v (r_q = r_v = 8).
      dropout: rate in [0, 1) on the adapter input, active when `with_lora(...)` gets a `dropout_rng`.
      dtype: adapter dtype (float32: adapters train).

    Returns:
      `LoraAdapters`, A ~ U(-1/sqrt(in), 1/sqrt(in)) (PEFT's Kaiming-uniform with a = sqrt(5)), B = 0: the adapted
      model equals the base model at init.

    Raises:
      ValueError: bad rank/alpha/dropout, or `targets` matching no Dense kernel (the error lists what exists).
    """
    if not isinstance(rank, int) or rank <= 0:
        raise ValueError(f"lora_init: rank must be a positive int (got {rank!r}).")
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"lora_init: dropout must be in [0, 1) (got {dropout}).")
    alpha = float(rank if alpha is None else alpha)
    if alpha <= 0:
        raise ValueError(f"lora_init: alpha must be > 0 (got {alpha}).")
    pattern = re.compile(targets)
    kernels = _dense_kernels(params)
    matched = [(p, k) for p, k in kernels if pattern.search("/".join(p))]
    if not matched:
        seen = sorted({"/".join(p) for p, _ in kernels})
        shown = ", ".join(seen[:12]) + (" ..." if len(seen) > 12 else "")
        raise ValueError(
            f"lora_init: targets={targets!r} matches no Dense kernel. Module paths with kernels: [{shown}]. "
            "Pass a regex that matches some of them (re.search on the '/'-joined path)."
        )
    weights: dict = {}
    keys = jax.random.split(key, len(matched))
    for k, (path, kernel) in zip(keys, matched):
        *lead, fan_in, fan_out = jnp.shape(kernel)
        bound = 1.0 / math.sqrt(fan_in)
        node = weights
        for name in path:
            node = node.setdefault(name, {})
        node["lora_a"] = jax.random.uniform(k, (*lead, fan_in, rank), dtype, -bound, bound)
        node["lora_b"] = jnp.zeros((*lead, rank, fan_out), dtype)
    scale = alpha / math.sqrt(rank) if rslora else alpha / rank
    return LoraAdapters(weights=weights, scale=scale, rank=rank, dropout=float(dropout))


def _interceptor(adapters: LoraAdapters, use_dropout: bool):
    def intercept(next_fun, args, kwargs, context):
        module = context.module
        if (
            context.method_name != "__call__"
            or not isinstance(module, nn.Dense)
            or not module.has_variable(COLLECTION, "lora_a")
        ):
            return next_fun(*args, **kwargs)
        y = next_fun(*args, **kwargs)
        x = args[0] if args else kwargs["inputs"]
        a = module.get_variable(COLLECTION, "lora_a")
        b = module.get_variable(COLLECTION, "lora_b")
        h = x.astype(y.dtype)
        if use_dropout:
            keep = jax.random.bernoulli(module.make_rng(_DROPOUT_RNG), 1.0 - adapters.dropout, h.shape)
            h = jnp.where(keep, h / (1.0 - adapters.dropout), 0.0).astype(h.dtype)
        delta = (h @ a.astype(y.dtype)) @ b.astype(y.dtype)
        return y + (adapters.scale * delta).astype(y.dtype)

    return intercept


def with_lora(apply_fn: Callable[..., Any]) -> Callable[..., Any]:
    """Wraps a Flax `apply` so that it takes adapters: `fn(params, adapters, *args, dropout_rng=None, **kwargs)`.

    `params` is the `params` collection (not the `{"params": ...}` dict); `adapters` a `LoraAdapters` or None
    (then the base model runs). Extra variable collections and rngs pass through `variables=` and `rngs=`.
    Nothing is merged: each adapted Dense computes `x W + b + scale * dropout(x) A B`.
    """

    def fn(params, adapters: LoraAdapters | None, *args, dropout_rng=None, variables=None, rngs=None, **kwargs):
        all_vars = {"params": params, **(variables or {})}
        if adapters is None:
            return apply_fn(all_vars, *args, rngs=rngs, **kwargs)
        all_vars[COLLECTION] = adapters.weights
        use_dropout = dropout_rng is not None and adapters.dropout > 0
        rngs = dict(rngs or {})
        if use_dropout:
            rngs[_DROPOUT_RNG] = dropout_rng
        with nn.intercept_methods(_interceptor(adapters, use_dropout)):
            return apply_fn(all_vars, *args, rngs=rngs or None, **kwargs)

    return fn


def _fold(params, adapters: LoraAdapters, sign: float):
    params = unfreeze(params)

    def walk(p, w, path):
        if "lora_a" in w:
            if "kernel" not in p:
                raise ValueError(f"lora: adapters at {'/'.join(path)} but the parameters there have no kernel.")
            kernel = p["kernel"]
            delta = jnp.einsum("...ir,...ro->...io", w["lora_a"], w["lora_b"]) * adapters.scale
            if delta.shape != kernel.shape:
                raise ValueError(
                    f"lora: adapter at {'/'.join(path)} makes a {delta.shape} update for a {kernel.shape} kernel."
                )
            return {**p, "kernel": (kernel.astype(jnp.float32) + sign * delta).astype(kernel.dtype)}
        out = dict(p)
        for name, sub in w.items():
            if name not in p:
                raise ValueError(f"lora: adapters at {'/'.join(path + (name,))} have no matching parameters.")
            out[name] = walk(p[name], sub, path + (name,))
        return out

    return walk(params, adapters.weights, ())


def merge(params, adapters: LoraAdapters):
    """Returns params with `scale * A @ B` added to each adapted kernel (for inference or export)."""
    return _fold(params, adapters, +1.0)


def unmerge(params, adapters: LoraAdapters):
    """Inverse of `merge` (up to float rounding): subtracts `scale * A @ B` from each adapted kernel."""
    return _fold(params, adapters, -1.0)
