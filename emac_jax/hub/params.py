"""emac_jax's own parameter trees as safetensors directories (one tensor per leaf, named by its `/`-joined path).

    save_params("runs/vlm", params, {"model": config_to_dict(vlm_config)})      # config.json + model.safetensors
    params = load_params("runs/vlm", template)          # template: the tree to fill (e.g. init_vlm(cfg, key)[1])

`load_params` checks the file against the template before anything runs: every leaf present with the template's
shape and kind (a float tensor for a float leaf, an integer one for an integer leaf), no tensor left over, every value
finite (bfloat16 included); each failure raises `CheckpointError` naming the tensor (and the file). Values are cast
to the template leaf's dtype (e.g. shipped bfloat16 into float32).
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np

from emac_jax.hub._io import CheckpointError, SafetensorsDir, write_safetensors_dir

__all__ = ["save_params", "load_params"]


def _leaves(tree) -> list[tuple[str, Any]]:
    from emac_jax.optim import param_paths

    return list(zip(param_paths(tree), jax.tree.leaves(tree)))


def save_params(path: str | os.PathLike, params, config: dict | None = None, *, dtype=np.float32):
    """Writes `params` (any pytree of arrays) to `path` as config.json (`config`, default {}) + model.safetensors,
    each leaf cast to `dtype` (default float32; None keeps each leaf's own). Returns the directory."""
    tensors = {name: np.asarray(jax.device_get(x), dtype) for name, x in _leaves(params)}  # dtype None: the leaf's
    return write_safetensors_dir(path, tensors, config or {})


def _is_float(dtype) -> bool:
    """float16/32/64 and ml_dtypes' bfloat16 / float8 (whose numpy kind is 'V', not 'f')."""
    dtype = np.dtype(dtype)
    return dtype.kind == "f" or dtype.name.startswith(("bfloat", "float"))


def load_params(path: str | os.PathLike, template):
    """The tree of `template` filled from the safetensors directory `path` (see the module's checks)."""
    ckpt = SafetensorsDir(path)
    names = _leaves(template)
    values = []
    for name, leaf in names:
        x = ckpt.get(name, np.shape(leaf), what="the parameter tree being loaded")
        want = np.dtype(getattr(leaf, "dtype", x.dtype))
        if _is_float(x.dtype) != _is_float(want) or (not _is_float(want) and x.dtype.kind != want.kind):
            raise CheckpointError(f"tensor {name!r} in {ckpt.path} is {x.dtype.name}; the parameter tree being loaded "
                                  f"holds {want.name} there (a float and an integer tensor are never cast into each "
                                  "other): the weights are of another model.")
        finite = np.isfinite(np.asarray(x, np.float32)) if _is_float(x.dtype) else None
        if finite is not None and not finite.all():
            bad = int(np.size(x) - finite.sum())
            raise CheckpointError(f"tensor {name!r} in {ckpt.path} holds {bad} non-finite value(s) (NaN or inf): the "
                                  "weights are damaged or come from a diverged run; write them again.")
        values.append(np.asarray(x, dtype=want))
    extra = ckpt.unused()
    if extra:
        raise CheckpointError(f"{ckpt.path} holds {len(extra)} tensor(s) the parameter tree has no place for, e.g. "
                              f"{extra[0]!r}: the weights are of another model config (compare its config.json).")
    return jax.tree.unflatten(jax.tree.structure(template), values)
