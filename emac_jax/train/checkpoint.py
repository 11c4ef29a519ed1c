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

A step whose files were damaged after the save (truncated, deleted or overwritten: a full disk, a bad copy) is found
before anything is read or built: `latest_step` checks the newest step's files (`Checkpointer.damage`: metadata
only, kilobytes whatever the state's size) and, when they are damaged, skips to the newest intact step with a
warning (`logging`, WARNING) naming the step skipped and its directory, and moves the damaged step aside to
`<step>.damaged`, so the resumed run saves that step again. With no intact step it raises `CheckpointDamagedError`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import pathlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from emac_jax import optim

__all__ = ["Checkpointer", "CheckpointDamagedError", "CheckpointMismatchError", "cache_key", "config_to_dict",
           "move_aside", "params_fingerprint"]

log = logging.getLogger(__name__)


class CheckpointMismatchError(ValueError):
    """A checkpoint that does not fit the running code or config."""


class CheckpointDamagedError(ValueError):
    """A checkpoint whose files cannot be read back (truncated, missing or overwritten), where no intact step is
    left to fall back to, or whose array data fail to read though its metadata is intact."""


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
        self._intact: set[int] = set()  # steps found intact (or saved) by this Checkpointer: not checked again

    def latest_step(self) -> int | None:
        """The newest step whose files are intact (`damage`), or None when no step is saved.

        Newer damaged steps are skipped, each with a warning naming it and its directory, and moved aside to
        `<step>.damaged` (orbax then no longer lists them, so the resumed run can save those steps again; the files
        stay there for inspection). Raises `CheckpointDamagedError` when steps are saved and none is intact."""
        steps = sorted(self._manager.all_steps(), reverse=True)
        if not steps:
            return None
        damaged = []
        for step in steps:
            problem = self.damage(step)
            if problem is None:
                break
            damaged.append((step, problem))
        else:
            found = "; ".join(f"step {s}: {why}" for s, why in damaged)
            raise CheckpointDamagedError(
                f"every checkpoint in {self.directory} is damaged ({found}). Delete {self.directory} to start this "
                "run again, or start it without --resume in a new run directory.")
        for bad, problem in damaged:
            aside = move_aside(self.directory / str(bad))
            log.warning("checkpoint step %d in %s is damaged (%s): skipped it, resuming from step %d; its files "
                        "were moved to %s", bad, self.directory, problem, step, aside)
        if damaged:
            self._manager.reload()
        return step

    def all_steps(self) -> list[int]:
        """Every saved step, intact or not (`latest_step` skips damaged ones)."""
        return list(self._manager.all_steps())

    def damage(self, step: int) -> str | None:
        """What is wrong with the files of saved step `step` (naming the file), or None when they are intact.

        Cheap, whatever the state's size: reads the step's metadata (orbax's `_CHECKPOINT_METADATA`, the state's
        `_METADATA`, `_sharding` and `array_metadatas/`, the saved config when this Checkpointer compares one or the
        step has one), the manifest and B+tree nodes of the state's OCDBT database (tensorstore checks their
        checksums) and the first 4 bytes of each zstd-compressed array chunk, and checks that every chunk lies
        within its file. Array data overwritten past a chunk's first bytes is not seen here: zarr chunks carry no
        checksum, so such a chunk either fails to decode in `restore` (`CheckpointDamagedError`) or, where zstd
        stored the bytes raw, restores changed."""
        if step in self._intact:
            return None
        path = self.directory / str(step)
        problem = _step_damage(path, with_config=self.config is not None)
        if problem is None:
            try:  # orbax's own reading of the metadata (what `restore` reads first)
                _ = self._manager.item_metadata(step)["state"].tree
                if (path / "config").exists():
                    self._manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
            except Exception as e:  # noqa: BLE001 - orbax and tensorstore raise many kinds; any is damage here
                problem = f"orbax cannot read its metadata: {_short(e)}"
        if problem is None:
            self._intact.add(step)
        return problem

    def save(self, step: int, state: Any, *, force: bool = True) -> None:
        """Writes `state` (device arrays are fetched) and the config as step `step`, atomically."""
        args = {"state": ocp.args.StandardSave(state)}
        if self.config is not None:
            args["config"] = ocp.args.JsonSave(self.config)
        self._manager.save(step, args=ocp.args.Composite(**args), force=force)
        self._manager.wait_until_finished()
        self._intact.add(step)

    def restore(self, abstract_state: Any, step: int | None = None) -> Any:
        """The state at `step` (default: `latest_step()`, the newest intact one) shaped like `abstract_state`, or None
        if no step is saved.

        Raises `CheckpointMismatchError` when the saved config differs from this run's (naming the key and both
        values), or the saved tree does not fit `abstract_state` (e.g. another preset, or a checkpoint of another
        stage); `CheckpointDamagedError` when no step is intact, `step` is given and damaged, or the step's array
        data fail to read though its metadata is intact. That last case does not fall back to an earlier step: the
        caller (the host loop) has already taken `latest_step()` as the iteration it continues from; the message says
        which step to move away so that the next resume starts from the one before it."""
        if step is None:
            step = self.latest_step()
            if step is None:
                return None
        path = self.directory / str(step)
        problem = self.damage(step)
        if problem is not None:
            raise CheckpointDamagedError(f"checkpoint {path} is damaged ({problem}); restore another step "
                                         f"(saved: {self.all_steps()}), or delete {path}.")
        if self.config is not None:
            saved = self._manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
            if saved != self.config:
                diff = _diff(saved, self.config)
                raise CheckpointMismatchError(
                    f"checkpoint {path} was written with another config ({diff}). Use a fresh run directory, or "
                    "pass the config it was written with.")
        abstract = jax.tree.map(lambda x: x if isinstance(x, jax.ShapeDtypeStruct) else jax.ShapeDtypeStruct(
            np.shape(x), x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype), abstract_state)
        problem = _tree_mismatch(abstract, self._saved_tree(step))
        if problem:  # checked first: an orbax restore that fails part-way leaves its other reads dangling
            raise CheckpointMismatchError(f"checkpoint {path} does not fit the expected state: {problem}")
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
        except Exception as e:  # noqa: BLE001 - the tree fits (checked above): what fails now is reading the data
            earlier = [s for s in self.all_steps() if s < step]
            then = f"the next resume starts from step {earlier[-1]}" if earlier else "no earlier step is saved"
            raise CheckpointDamagedError(
                f"checkpoint {path} fits the expected state but its array data do not read back ({_short(e)}). Move "
                f"or delete {path} ({then}), or start without --resume in a new run directory.") from e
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


def move_aside(path) -> pathlib.Path:
    """Renames the damaged file or directory `path` to `<path>.damaged` (`.damaged-<n>` when that is taken), out of
    the way of orbax (which lists only steps named by their number) but kept for inspection; returns the new path."""
    path = pathlib.Path(path)
    aside, n = path.with_name(f"{path.name}.damaged"), 1
    while aside.exists():
        aside, n = path.with_name(f"{path.name}.damaged-{n}"), n + 1
    path.rename(aside)
    return aside


# -------------------------------------------------------------------------------------------- damage checks
_ZSTD_FRAME = b"\x28\xb5\x2f\xfd"  # the magic number every zstd frame starts with (RFC 8878, 3.1.1)


def _short(e: BaseException, limit: int = 300) -> str:
    """An exception as one line of at most `limit` characters (tensorstore's messages run to pages)."""
    text = " ".join(f"{type(e).__name__}: {e}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _json_damage(path: pathlib.Path) -> str | None:
    """Why the JSON file `path` does not read back (missing, empty, not UTF-8 or not JSON), or None."""
    try:
        json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        return f"{path} is missing"
    except (OSError, UnicodeDecodeError, ValueError) as e:
        return f"{path} does not read as JSON ({_short(e)})"
    return None


def _step_damage(path: pathlib.Path, *, with_config: bool) -> str | None:
    """What is wrong with the files of one orbax step directory `path` (items `state`, and `config` when
    `with_config` or present), or None. See `Checkpointer.damage`."""
    meta = path / "_CHECKPOINT_METADATA"  # orbax's step metadata; steps of older orbax versions lack it
    if meta.exists() and (problem := _json_damage(meta)):
        return problem
    if with_config or (path / "config").exists():
        if problem := _json_damage(path / "config" / "metadata"):
            return problem
    state = path / "state"
    if not state.is_dir():
        return f"{state} is missing"
    # the tree's metadata, and (when orbax wrote them) the arrays' shardings and per-process array metadata
    extra = [state / "_sharding"] if (state / "_sharding").exists() else []
    if (state / "array_metadatas").is_dir():
        extra += sorted((state / "array_metadatas").iterdir())
    for file in [state / "_METADATA", *extra]:
        if problem := _json_damage(file):
            return problem
    layout = json.loads((state / "_METADATA").read_text())
    if isinstance(layout, dict) and layout.get("use_ocdbt", (state / "manifest.ocdbt").exists()):
        return _ocdbt_damage(state, zarr2=not layout.get("use_zarr3", False))
    return None


def _ocdbt_damage(item: pathlib.Path, *, zarr2: bool) -> str | None:
    """What is wrong with the OCDBT database in `item` (where orbax keeps the arrays), or None: its manifest or a
    B+tree node that does not decode, a value whose file is missing or ends before the value does, or (`zarr2`) a
    chunk of a zstd-compressed array that does not start with a zstd frame. Reads the manifest, the nodes and 4 bytes
    per chunk, never the array data."""
    import tensorstore as ts

    kv = ts.KvStore.open({"driver": "file", "path": f"{item}/"}).result()
    try:
        manifest = ts.ocdbt.dump(kv).result()
    except Exception as e:  # noqa: BLE001 - tensorstore raises ValueError and others
        return f"{item / 'manifest.ocdbt'} does not decode ({_short(e)})"
    versions = manifest.get("versions") or []
    root = versions[-1].get("root", {}) if versions else {}
    nodes = [(root["location"], b"")] if "location" in root else []  # (node location, its keys' common prefix)
    compressors, chunks = {}, []  # array name -> its zarr compressor id; (chunk key, value location)
    while nodes:
        location, prefix = nodes.pop()
        try:
            node = ts.ocdbt.dump(kv, location).result()
        except Exception as e:  # noqa: BLE001
            return f"B+tree node {location} of {item} does not decode ({_short(e)})"
        for entry in node.get("entries", []):
            key = prefix + entry["key"]
            if "location" in entry:  # an interior node's child; its keys are relative to the subtree's prefix
                nodes.append((entry["location"], prefix + entry.get("subtree_common_prefix", b"")))
                continue
            value = entry.get("inline_value")
            if "indirect_value" in entry:
                chunks.append((key, entry["indirect_value"]))
                if key.endswith(b"/.zarray"):
                    value = ts.ocdbt.dump(kv, entry["indirect_value"]).result()
            if key.endswith(b"/.zarray") and value is not None:
                try:
                    compressors[key[: -len(b"/.zarray")]] = (json.loads(value).get("compressor") or {}).get("id")
                except ValueError as e:
                    return f"array metadata {key.decode(errors='replace')!r} of {item} is not JSON ({_short(e)})"
    for key, location in chunks:
        # "value:<base path>:<file path>:<offset>:<length>", the file relative to the database's directory
        where, offset, length = location.split(":", 1)[1].rsplit(":", 2)
        file = item.joinpath(*where.split(":", 1))
        offset, length = int(offset), int(length)
        name = key.decode(errors="replace")
        try:
            size = file.stat().st_size
        except FileNotFoundError:
            return f"{file} (holding {name!r}) is missing"
        if size < offset + length:
            return f"{file} (holding {name!r}) is truncated: {size} bytes, the value ends at byte {offset + length}"
        array = key.rsplit(b"/", 1)[0]
        if zarr2 and not key.endswith(b"/.zarray") and compressors.get(array) == "zstd" and length >= 4:
            with file.open("rb") as f:
                f.seek(offset)
                if f.read(4) != _ZSTD_FRAME:
                    return f"{file} (holding {name!r}) is overwritten: the chunk is not zstd-compressed data"
    return None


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

