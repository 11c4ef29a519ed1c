"""Checkpoints: orbax's `CheckpointManager` with the run's config saved beside every step, and config cache keys.

    ckpt = Checkpointer(run_dir / "checkpoints", config=config, max_to_keep=3)
    ckpt.save(step, state)                  # state: any pytree of arrays (params, opt_state, buffers, PRNG keys)
    state = ckpt.restore(abstract_state)    # the latest complete step; None when there is none
    ckpt.close()                            # or: with Checkpointer(...) as ckpt: ...
    key = cache_key(config)                 # a stable hash: "built on first use, reused when the config matches"

Saves are atomic (orbax writes a temporary directory and renames it when complete), so a run killed during a
save resumes from the last complete step. `restore` checks that the saved config matches the running one and
that the saved tree matches `abstract_state` (its leaves and their shapes, from orbax's metadata, before any array
is read), and says what differs otherwise: the config key, or the first missing, extra or reshaped leaf.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from emac_jax import optim

__all__ = ["Checkpointer", "CheckpointMismatchError", "cache_key", "config_to_dict", "params_fingerprint"]


class CheckpointMismatchError(ValueError):
    """A checkpoint that does not fit the running code or config."""


def config_to_dict(config: Any) -> Any:
    """A JSON-able copy of a config: ml_collections.ConfigDict, dataclass, dict, or plain values."""
    if hasattr(config, "to_dict"):
        config = config.to_dict()
    import dataclasses

    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    if isinstance(config, dict):
        return {str(k): config_to_dict(v) for k, v in sorted(config.items(), key=lambda kv: str(kv[0]))}
    if isinstance(config, (list, tuple)):
        return [config_to_dict(v) for v in config]
    if isinstance(config, (np.integer, np.floating)):
        return config.item()
    if config is None or isinstance(config, (bool, int, float, str)):
        return config
    return repr(config)


def cache_key(config: Any, length: int = 16) -> str:
    """A short stable hash of a config (sorted JSON), for caching built stages by config."""
    blob = json.dumps(config_to_dict(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:length]


class Checkpointer:
    """Keeps the last `max_to_keep` steps of a pytree state in `directory`, each with `config.json` beside it."""

    def __init__(self, directory, *, config: Any = None, max_to_keep: int | None = 3):
        self.directory = pathlib.Path(directory).absolute()
        self.config = None if config is None else config_to_dict(config)
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                               enable_async_checkpointing=False, cleanup_tmp_directories=True)
        handlers = {"state": ocp.StandardCheckpointHandler(), "config": ocp.JsonCheckpointHandler()}
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_handlers=handlers)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(self, step: int, state: Any, *, force: bool = True) -> None:
        """Writes `state` (device arrays are fetched) and the config as step `step`, atomically."""
        args = {"state": ocp.args.StandardSave(state)}
        if self.config is not None:
            args["config"] = ocp.args.JsonSave(self.config)
        self._manager.save(step, args=ocp.args.Composite(**args), force=force)
        self._manager.wait_until_finished()

    def restore(self, abstract_state: Any, step: int | None = None) -> Any:
        """The state at `step` (default: the latest complete one) shaped like `abstract_state`, or None if absent.

        Raises `CheckpointMismatchError` when the saved config differs from this run's, or the saved tree does not
        fit `abstract_state` (e.g. another preset, or a checkpoint of another stage).
        """
        step = self.latest_step() if step is None else step
        if step is None:
            return None
        path = self.directory / str(step)
        if self.config is not None:
            saved = self._manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
            if saved != self.config:
                diff = _diff(saved, self.config)
                raise CheckpointMismatchError(
                    f"checkpoint {path} was written with another config ({diff}). Use a fresh run directory, or "
                    "pass the config it was written with.")
        abstract = jax.tree.map(lambda x: x if isinstance(x, jax.ShapeDtypeStruct) else jax.ShapeDtypeStruct(
            np.shape(x), x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype), abstract_state)
        misfit = f"checkpoint {path} does not fit the expected state"
        problem = _tree_mismatch(abstract, self._saved_tree(step))
        if problem:  # checked first: an orbax restore that fails part-way leaves its other reads dangling
            raise CheckpointMismatchError(f"{misfit}: {problem}")
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
        except (ValueError, KeyError, TypeError) as e:
            raise CheckpointMismatchError(f"{misfit}: {e}") from e
        return jax.tree.map(_placed_like, abstract_state, restored["state"])

    def _saved_tree(self, step: int) -> Any:
        """The saved state's tree of orbax array metadata (shape, dtype) at `step`, or None if orbax has none."""
        try:
            return self._manager.item_metadata(step)["state"].tree
        except (KeyError, AttributeError, TypeError, ValueError, FileNotFoundError):
            return None

    def close(self) -> None:
        self._manager.close()

    def __enter__(self) -> "Checkpointer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _tree_mismatch(abstract: Any, saved: Any) -> str | None:
    """What keeps the saved tree (orbax metadata leaves) from restoring as `abstract`: the first missing or extra
    leaf, or a leaf whose shape differs (typed PRNG keys are saved as their key data, so their shapes are not
    compared), or None when it fits or there is no metadata to compare."""
    if saved is None:
        return None
    want = {optim.path_name(p): x for p, x in jax.tree_util.tree_flatten_with_path(abstract)[0]}
    have = {optim.path_name(p): x for p, x in jax.tree_util.tree_flatten_with_path(saved)[0]}
    for label, names in (("missing from the checkpoint", sorted(set(want) - set(have))),
                         ("in the checkpoint but not in the expected state", sorted(set(have) - set(want)))):
        if names:
            more = f" (and {len(names) - 1} more)" if len(names) > 1 else ""
            return f"leaf {names[0]!r} is {label}{more}"
    for name, x in want.items():
        shape = getattr(have[name], "shape", None)
        if shape is None or jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            continue
        if tuple(shape) != tuple(x.shape):
            return f"leaf {name!r} has shape {tuple(shape)} in the checkpoint, {tuple(x.shape)} expected"
    return None


def _placed_like(template: Any, x: Any) -> Any:
    """`x` placed as `template`: orbax hands back committed arrays, and `jax.jit` keys its compilation cache on
    committedness, so a resumed state made from uncommitted outputs (a plain `jax.jit` on one device) would compile
    the step a second time. Uncommitted templates get uncommitted arrays back; anything else is left as restored."""
    if not isinstance(template, jax.Array) or not isinstance(x, jax.Array) or template.committed:
        return x
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        data = jax.device_put(np.asarray(jax.random.key_data(x)))
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
    return jax.device_put(np.asarray(x))


def _diff(saved: Any, current: Any, prefix: str = "") -> str:
    if isinstance(saved, dict) and isinstance(current, dict):
        for k in sorted(set(saved) | set(current)):
            if saved.get(k, "<missing>") != current.get(k, "<missing>"):
                return _diff(saved.get(k, "<missing>"), current.get(k, "<missing>"), f"{prefix}{k}.")
    return f"{prefix.rstrip('.') or 'config'}: saved {saved!r}, now {current!r}"


def params_fingerprint(params) -> str:
    """A short hash of a parameter tree's paths, shapes, dtypes and values (part of the stages' cache keys)."""
    h = hashlib.sha256()
    for path, x in zip(optim.param_paths(params), jax.tree.leaves(params)):
        x = np.asarray(jax.device_get(x))
        h.update(f"{path}{x.shape}{x.dtype}".encode())
        h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()[:16]

