"""A thin wrapper of the `tokenizers` package for Hugging Face tokenizer.json files, with padded batches as the
int32 token / bool mask arrays `DecoderLM` and `VLM` take."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from emac_jax.hub._io import CheckpointError

__all__ = ["Tokenizer", "load_tokenizer"]


def _token_str(value) -> str | None:
    if isinstance(value, dict):
        return value.get("content")
    return value if isinstance(value, str) else None


class Tokenizer:
    """`encode` / `decode` text <-> token ids; `encode_batch` -> padded `(int32[B, T], bool[B, T])`.

    Build with `Tokenizer.from_pretrained(dir)` (a folder with tokenizer.json and, optionally,
    tokenizer_config.json / special_tokens_map.json naming bos/eos/pad), or wrap a `tokenizers.Tokenizer`.
    Whether `encode` adds BOS/EOS is tokenizer.json's own post-processor (as in transformers' fast tokenizers).
    """

    def __init__(self, tokenizer, *, bos_token: str | None = None, eos_token: str | None = None,
                 pad_token: str | None = None, unk_token: str | None = None):
        self._tok = tokenizer
        self.bos_token, self.eos_token, self.pad_token, self.unk_token = bos_token, eos_token, pad_token, unk_token

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike) -> "Tokenizer":
        try:
            import tokenizers
        except ImportError as e:  # pragma: no cover - tokenizers is a main dependency
            raise CheckpointError("tokenizers are loaded with the `tokenizers` package: pip install tokenizers") from e
        path = Path(path)
        file = path / "tokenizer.json" if path.is_dir() else path
        if not file.is_file():
            other = [p.name for p in path.glob("tokenizer.model")] if path.is_dir() else []
            hint = (" It has only a sentencepiece tokenizer.model: convert it once with transformers "
                    "(`AutoTokenizer.from_pretrained(dir).save_pretrained(dir)` writes tokenizer.json)."
                    if other else "")
            raise CheckpointError(f"no tokenizer.json at {file}.{hint}")
        try:
            tok = tokenizers.Tokenizer.from_file(str(file))
        except Exception as e:
            raise CheckpointError(f"{file} is not a tokenizers JSON file ({e}).") from e
        special: dict = {}
        folder = file.parent
        for name in ("special_tokens_map.json", "tokenizer_config.json"):
            f = folder / name
            if f.is_file():
                try:
                    data = json.loads(f.read_text())
                except json.JSONDecodeError as e:
                    raise CheckpointError(f"{f} is not valid JSON ({e}).") from e
                for key in ("bos_token", "eos_token", "pad_token", "unk_token"):
                    if _token_str(data.get(key)) is not None:
                        special[key] = _token_str(data[key])
        return cls(tok, **special)

    # -- ids of special tokens ---------------------------------------------------------------------------------------
    def token_to_id(self, token: str | None) -> int | None:
        return None if token is None else self._tok.token_to_id(token)

    @property
    def bos_id(self) -> int | None:
        return self.token_to_id(self.bos_token)

    @property
    def eos_id(self) -> int | None:
        return self.token_to_id(self.eos_token)

    @property
    def pad_id(self) -> int | None:
        return self.token_to_id(self.pad_token)

    @property
    def vocab_size(self) -> int:
        return self._tok.get_vocab_size(with_added_tokens=True)

    @property
    def backend(self):
        """The wrapped `tokenizers.Tokenizer`."""
        return self._tok

    # -- text <-> ids ------------------------------------------------------------------------------------------------
    def encode(self, text: str, *, add_special_tokens: bool = True) -> list[int]:
        return self._tok.encode(text, add_special_tokens=add_special_tokens).ids

    def decode(self, ids: Iterable[int], *, skip_special_tokens: bool = True) -> str:
        return self._tok.decode([int(i) for i in np.asarray(ids).reshape(-1)], skip_special_tokens=skip_special_tokens)

    def decode_batch(self, ids, lengths: Sequence[int] | None = None, *, skip_special_tokens: bool = True
                     ) -> list[str]:
        """Rows of `ids: int[B, N]` (each cut at `lengths[b]` when given) -> B strings."""
        rows = np.asarray(ids)
        return [self.decode(r if lengths is None else r[: int(n)], skip_special_tokens=skip_special_tokens)
                for r, n in zip(rows, lengths if lengths is not None else [None] * len(rows))]

    def encode_batch(self, texts: Sequence[str], *, padding_side: str = "right", max_len: int | None = None,
                     add_special_tokens: bool = True, pad_id: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """`(tokens int32[B, T], mask bool[B, T])`, padded to the longest row (or truncated/padded to `max_len`).

        Right padding suits training/scoring batches, left padding batched generation (`DecoderLM`'s convention).
        Truncation keeps the first `max_len` tokens (right padding) or the last ones (left padding).
        """
        if padding_side not in ("right", "left"):
            raise ValueError(f"encode_batch: padding_side={padding_side!r}; valid: 'right', 'left'.")
        pad = pad_id if pad_id is not None else (self.pad_id if self.pad_id is not None else (self.eos_id or 0))
        rows = [e.ids for e in self._tok.encode_batch(list(texts), add_special_tokens=add_special_tokens)]
        if max_len is not None:
            rows = [r[:max_len] if padding_side == "right" else r[max(len(r) - max_len, 0):] for r in rows]
        t = max_len if max_len is not None else max((len(r) for r in rows), default=0)
        tokens = np.full((len(rows), t), pad, np.int32)
        mask = np.zeros((len(rows), t), bool)
        for b, r in enumerate(rows):
            sl = slice(0, len(r)) if padding_side == "right" else slice(t - len(r), t)
            tokens[b, sl], mask[b, sl] = r, True
        return tokens, mask

    def save(self, path: str | os.PathLike) -> None:
        """Write tokenizer.json and the special tokens (tokenizer_config.json) into the folder `path`."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self._tok.save(str(path / "tokenizer.json"))
        special = {k: getattr(self, k) for k in ("bos_token", "eos_token", "pad_token", "unk_token")
                   if getattr(self, k) is not None}
        (path / "tokenizer_config.json").write_text(json.dumps(
            {"tokenizer_class": "PreTrainedTokenizerFast", **special}, indent=2) + "\n")


def load_tokenizer(path: str | os.PathLike) -> Tokenizer:
    """`Tokenizer.from_pretrained(path)`."""
    return Tokenizer.from_pretrained(path)
