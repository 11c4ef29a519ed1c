"""Reading and writing Hugging Face safetensors directories (config.json + one or sharded *.safetensors).

Only the `safetensors` package's numpy API is used: no torch at load time. bfloat16 tensors come back as
`ml_dtypes.bfloat16` numpy arrays (the dtype JAX uses).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Iterable

import numpy as np

__all__ = ["CheckpointError", "SafetensorsDir", "write_safetensors_dir", "parse_size", "INDEX_NAME", "SINGLE_NAME"]

INDEX_NAME = "model.safetensors.index.json"
SINGLE_NAME = "model.safetensors"
_SHARD_RE = re.compile(r"^(?P<stem>.+)-(?P<i>\d{5})-of-(?P<n>\d{5})\.safetensors$")


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded or written: the message names the file, key or tensor, and the fix."""


def _safe_open(path: Path):
    try:
        from safetensors import safe_open
    except ImportError as e:  # pragma: no cover - safetensors is a main dependency
        raise CheckpointError("reading checkpoints needs the `safetensors` package: pip install safetensors") from e
    try:
        return safe_open(str(path), framework="np")
    except Exception as e:  # a truncated or non-safetensors file
        raise CheckpointError(f"{path} is not a readable safetensors file ({type(e).__name__}: {e}); "
                              "download it again.") from e


class SafetensorsDir:
    """A Hugging Face model directory: `config` (config.json as a dict) and its tensors by name, read lazily.

    Raises `CheckpointError` for a missing directory or config.json, no *.safetensors (e.g. only pytorch_model.bin),
    shards named by model.safetensors.index.json that are missing, and (from `get`) a missing tensor or a tensor of
    the wrong shape.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_dir():
            raise CheckpointError(f"checkpoint directory {str(self.path)!r} does not exist (pass the folder that "
                                  "`save_pretrained` wrote, holding config.json and *.safetensors).")
        cfg_path = self.path / "config.json"
        if not cfg_path.is_file():
            raise CheckpointError(f"{self.path} has no config.json; pass the folder that `save_pretrained` wrote "
                                  "(config.json + *.safetensors).")
        try:
            self.config: dict[str, Any] = json.loads(cfg_path.read_text())
        except json.JSONDecodeError as e:
            raise CheckpointError(f"{cfg_path} is not valid JSON ({e}).") from e
        self._files: dict[str, Path] = {}  # tensor name -> shard
        self._handles: dict[Path, Any] = {}
        self.used: set[str] = set()
        index = self.path / INDEX_NAME
        if index.is_file():
            self._from_index(index)
        else:
            self._from_files()

    # -- discovery -------------------------------------------------------------------------------------------------
    def _from_index(self, index: Path) -> None:
        try:
            weight_map: dict[str, str] = json.loads(index.read_text())["weight_map"]
        except (json.JSONDecodeError, KeyError) as e:
            raise CheckpointError(f"{index} is not a valid safetensors index (it needs a 'weight_map').") from e
        by_shard: dict[str, list[str]] = {}
        for name, shard in weight_map.items():
            by_shard.setdefault(shard, []).append(name)
        missing = sorted(s for s in by_shard if not (self.path / s).is_file())
        if missing:
            examples = "; ".join(f"{s} (holds {by_shard[s][0]!r} and {len(by_shard[s]) - 1} more)" for s in missing)
            raise CheckpointError(f"{self.path}: {len(missing)} of {len(by_shard)} shard(s) named by {INDEX_NAME} "
                                  f"are missing: {examples}. Download every shard of the checkpoint.")
        for shard, names in by_shard.items():
            path = self.path / shard
            keys = set(self._open(path).keys())
            absent = [n for n in names if n not in keys]
            if absent:
                raise CheckpointError(f"{path} lacks tensor {absent[0]!r} that {INDEX_NAME} places there "
                                      f"({len(absent)} such); the shard and the index disagree: download both again.")
            for n in names:
                self._files[n] = path

    def _from_files(self) -> None:
        single = self.path / SINGLE_NAME
        files = [single] if single.is_file() else sorted(self.path.glob("*.safetensors"))
        if not files:
            other = sorted(p.name for p in self.path.iterdir() if p.suffix in (".bin", ".pt", ".pth", ".ckpt"))
            hint = (f" It holds {', '.join(other)}: re-save it with `save_pretrained(dir, safe_serialization=True)`."
                    if other else "")
            raise CheckpointError(f"{self.path} has no *.safetensors weights (and no {INDEX_NAME}).{hint}")
        shard_counts = {int(m["n"]) for f in files if (m := _SHARD_RE.match(f.name))}
        for n in shard_counts:
            have = {int(m["i"]) for f in files if (m := _SHARD_RE.match(f.name)) and int(m["n"]) == n}
            lost = sorted(set(range(1, n + 1)) - have)
            if lost:
                stem = next(m["stem"] for f in files if (m := _SHARD_RE.match(f.name)))
                names = ", ".join(f"{stem}-{i:05d}-of-{n:05d}.safetensors" for i in lost)
                raise CheckpointError(f"{self.path}: shard(s) {names} are missing (and so is {INDEX_NAME}). "
                                      "Download every shard.")
        for f in files:
            for k in self._open(f).keys():
                self._files.setdefault(k, f)

    def _open(self, path: Path):
        if path not in self._handles:
            self._handles[path] = _safe_open(path)
        return self._handles[path]

    # -- access ----------------------------------------------------------------------------------------------------
    def keys(self) -> list[str]:
        return sorted(self._files)

    def __contains__(self, name: str) -> bool:
        return name in self._files

    def shape(self, name: str) -> tuple[int, ...]:
        self._require(name, None)
        return tuple(self._open(self._files[name]).get_slice(name).get_shape())

    def _require(self, name: str, what: str | None) -> None:
        if name not in self._files:
            near = _near(name, self._files)
            raise CheckpointError(
                f"tensor {name!r} is missing from the checkpoint in {self.path}"
                + (f" (needed for {what})" if what else "")
                + (f"; similar names there: {near}" if near else "")
                + ". Check that the checkpoint matches config.json's architecture and that every shard is complete.")

    def get(self, name: str, shape: Iterable[int] | None = None, what: str | None = None) -> np.ndarray:
        """The tensor `name` as a numpy array; with `shape`, raise naming the tensor when its shape differs."""
        self._require(name, what)
        x = self._open(self._files[name]).get_tensor(name)
        if shape is not None and tuple(x.shape) != tuple(shape):
            raise CheckpointError(
                f"tensor {name!r} in {self._files[name].name} has shape {tuple(x.shape)}; config.json implies "
                f"{tuple(shape)}" + (f" for {what}" if what else "") + ". The weights and config.json disagree: "
                "use the config.json saved with these weights.")
        self.used.add(name)
        return x

    def unused(self) -> list[str]:
        return sorted(set(self._files) - self.used)


def _near(name: str, names) -> str:
    import difflib

    close = difflib.get_close_matches(name, list(names), n=3, cutoff=0.8)
    return ", ".join(repr(c) for c in close)


def parse_size(size: int | str) -> int:
    """`"5GB"`, `"200MB"`, `"10KB"` or a byte count -> bytes."""
    if isinstance(size, int):
        return size
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([KMG]i?B)?\s*", str(size), re.I)
    if not m:
        raise CheckpointError(f"max_shard_size={size!r}: use a byte count or e.g. '5GB', '500MB'.")
    unit = (m[2] or "B").upper()
    scale = {"B": 1, "KB": 10**3, "MB": 10**6, "GB": 10**9, "KIB": 2**10, "MIB": 2**20, "GIB": 2**30}[unit]
    return int(float(m[1]) * scale)


def write_safetensors_dir(path: str | os.PathLike, tensors: dict[str, np.ndarray], config: dict[str, Any], *,
                          max_shard_size: int | str = "5GB") -> Path:
    """Write config.json and the tensors: one model.safetensors, or shards + model.safetensors.index.json when the
    total exceeds `max_shard_size` (tensors in name order, a new shard when the next would overflow)."""
    from safetensors.numpy import save_file

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    for old in list(path.glob("*.safetensors")) + [path / INDEX_NAME]:
        if old.exists():
            old.unlink()
    limit = parse_size(max_shard_size)
    shards: list[dict[str, np.ndarray]] = [{}]
    size = 0
    total = 0
    for name in sorted(tensors):
        x = np.ascontiguousarray(tensors[name])
        if shards[-1] and size + x.nbytes > limit:
            shards.append({})
            size = 0
        shards[-1][name] = x
        size += x.nbytes
        total += x.nbytes
    meta = {"format": "pt"}  # transformers refuses archives without a torch-style format tag
    if len(shards) == 1:
        save_file(shards[0], str(path / SINGLE_NAME), metadata=meta)
    else:
        n = len(shards)
        weight_map = {}
        for i, shard in enumerate(shards, 1):
            fname = f"model-{i:05d}-of-{n:05d}.safetensors"
            save_file(shard, str(path / fname), metadata=meta)
            weight_map.update({k: fname for k in shard})
        (path / INDEX_NAME).write_text(json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map},
                                                  indent=2, sort_keys=True) + "\n")
    (path / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return path
