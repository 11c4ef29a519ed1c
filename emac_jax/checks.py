"""Argument checks that run at trace time (on static shapes and dtypes), so they are free under jit.

Every check raises a ValueError that names the argument, what it got and what it expected, e.g.

    ValueError: dpo_loss: `policy_rejected_logps` has shape (4, 2); expected float[B] with B = 4 (the batch of
    `policy_chosen_logps`).
"""

from __future__ import annotations

from typing import Any, Sequence

import jax.numpy as jnp
import numpy as np


def _shape(x: Any) -> tuple[int, ...]:
    return tuple(np.shape(x))


def _dtype(x: Any):
    return jnp.result_type(x)


def check_rank(fn: str, name: str, x: Any, rank: int, spec: str) -> tuple[int, ...]:
    """Raises unless `x` has `rank` axes. `spec` reads like `float[B, T, V]`. Returns the shape."""
    shape = _shape(x)
    if len(shape) != rank:
        raise ValueError(f"{fn}: `{name}` has shape {shape}; expected {spec} ({rank} axes).")
    return shape


def check_shape(fn: str, name: str, x: Any, expected: Sequence[int], spec: str, why: str = "") -> None:
    """Raises unless `x.shape == expected`."""
    shape = _shape(x)
    if shape != tuple(expected):
        extra = f" ({why})" if why else ""
        raise ValueError(f"{fn}: `{name}` has shape {shape}; expected {spec} = {tuple(expected)}{extra}.")


def check_floating(fn: str, name: str, x: Any, spec: str) -> None:
    if not jnp.issubdtype(_dtype(x), jnp.floating):
        raise ValueError(f"{fn}: `{name}` has dtype {_dtype(x)}; expected a floating dtype ({spec}).")


def check_integer(fn: str, name: str, x: Any, spec: str) -> None:
    if not jnp.issubdtype(_dtype(x), jnp.integer):
        raise ValueError(f"{fn}: `{name}` has dtype {_dtype(x)}; expected an integer dtype ({spec}).")


def check_mask_dtype(fn: str, name: str, x: Any, spec: str) -> None:
    dt = _dtype(x)
    if not (dt == jnp.bool_ or jnp.issubdtype(dt, jnp.integer) or jnp.issubdtype(dt, jnp.floating)):
        raise ValueError(f"{fn}: `{name}` has dtype {dt}; expected bool, 0/1 integers or floats ({spec}).")
