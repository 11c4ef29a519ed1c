"""Shared pieces of the checkpoint mappings: dtypes, nested-dict paths, config lookups with clear errors."""

from __future__ import annotations

from typing import Any

import ml_dtypes
import numpy as np

from emac_jax.hub._io import CheckpointError

_NP_DTYPES = {"float32": np.dtype(np.float32), "bfloat16": np.dtype(ml_dtypes.bfloat16),
              "float16": np.dtype(np.float16)}
_HF_DTYPE_NAMES = {"float32": "float32", "bfloat16": "bfloat16", "float16": "float16",
                   "fp32": "float32", "bf16": "bfloat16", "fp16": "float16"}


def np_dtype(name: str) -> np.dtype:
    if name not in _NP_DTYPES:
        raise CheckpointError(f"dtype {name!r} is not supported; valid: {', '.join(_NP_DTYPES)}.")
    return _NP_DTYPES[name]


def dtype_name(x: np.ndarray) -> str:
    for name, dt in _NP_DTYPES.items():
        if x.dtype == dt:
            return name
    raise CheckpointError(f"tensor dtype {x.dtype} is not a float type emac_jax stores (valid: "
                          f"{', '.join(_NP_DTYPES)}).")


def stored_dtype(hf_config: dict, default: str = "float32") -> str:
    """The dtype config.json says the weights are in (`dtype` in transformers 5, `torch_dtype` before)."""
    name = hf_config.get("dtype") or hf_config.get("torch_dtype") or default
    return _HF_DTYPE_NAMES.get(str(name).replace("torch.", ""), default)


def need(cfg: dict, key: str, where: str, default: Any = ...) -> Any:
    """`cfg[key]`, or `default`, or a CheckpointError naming the missing key."""
    if cfg.get(key) is not None:
        return cfg[key]
    if default is not ...:
        return default
    raise CheckpointError(f"{where} has no {key!r}; it is needed to build the model. Use the config.json saved "
                          "with the weights.")


def set_path(tree: dict, path: tuple[str, ...], value) -> None:
    for k in path[:-1]:
        tree = tree.setdefault(k, {})
    tree[path[-1]] = value


def get_path(tree: dict, path: tuple[str, ...], what: str):
    node = tree
    for i, k in enumerate(path):
        if not isinstance(node, dict) or k not in node:
            raise CheckpointError(f"{what}: the parameter tree has no {'/'.join(path[:i + 1])!r} (expected a tree "
                                  "from `model.init(...)['params']` of the same config).")
        node = node[k]
    return np.asarray(node)


def check_shape(x: np.ndarray, shape: tuple[int, ...], path: tuple[str, ...], what: str) -> np.ndarray:
    if tuple(x.shape) != tuple(shape):
        raise CheckpointError(f"{what}: parameter {'/'.join(path)!r} has shape {tuple(x.shape)}; the config implies "
                              f"{tuple(shape)}.")
    return x


def finish(tree: dict, dtype: str, device_put: bool):
    """Cast every leaf to `dtype`, refusing non-finite values (a CheckpointError naming the parameter: NaN or inf
    in the file, or values the cast overflows); optionally move the tree to JAX's default device."""
    import jax

    from emac_jax.optim import path_name

    dt = np_dtype(dtype)

    def cast(path, x):
        x = np.asarray(x)
        y = x.astype(dt, copy=False)
        if "float" in y.dtype.name:
            if not np.isfinite(y).all():
                name = path_name(path)
                if not np.isfinite(x.astype(np.float32)).all():
                    raise CheckpointError(f"parameter {name!r} holds NaN or inf in the checkpoint: the weights are "
                                          "damaged or come from a diverged run.")
                raise CheckpointError(f"parameter {name!r} overflows {dtype} (largest |value| "
                                      f"{float(np.abs(x.astype(np.float32)).max()):.3g}); load with "
                                      "dtype='float32' or 'bfloat16'.")
        return y

    tree = jax.tree_util.tree_map_with_path(cast, tree)
    return jax.device_put(tree) if device_put else tree
