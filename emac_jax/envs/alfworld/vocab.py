"""A closed vocabulary of text pieces for the twin's observations (`Vocab`).

Tokens are *pieces of text*: decoding concatenates them, so `vocab.decode(tokens)` is exactly the string the real
engine prints. The pieces are: the literal parts of the grammar's templates (`"You arrive at "`, `", and "`), the
entity names (`"drawer"`), the instance numbers (`" 11"`), and the words, spaces and punctuation of the task
descriptions. Id 0 is padding (the empty string). Single printable characters are included as a fallback so any
ASCII string can be encoded (the textual-noise functions may produce new strings).
"""

from __future__ import annotations

import re
import string

import numpy as np

__all__ = ["Vocab", "split_words"]

_WORD_RE = re.compile(r"[A-Za-z0-9]+|\s+|[^A-Za-z0-9\s]")


def split_words(text: str) -> list[str]:
    """Splits free text (task descriptions) into words, runs of spaces and single punctuation marks."""
    return _WORD_RE.findall(text)


class Vocab:
    """Piece vocabulary: `encode(str) -> int32[n]`, `decode(int32[n]) -> str`.

    Encoding is greedy longest match over the pieces, so any string made of pieces (and any printable ASCII
    string, through the single-character fallback) round-trips: `decode(encode(s)) == s`.
    """

    PAD = 0

    def __init__(self, pieces):
        seen, out = set(), [""]
        for p in list(pieces) + list(string.printable):
            if p and p not in seen:
                seen.add(p)
                out.append(p)
        self.pieces: tuple[str, ...] = tuple(out)
        self.index = {p: i for i, p in enumerate(self.pieces)}
        self._max_len = max(len(p) for p in self.pieces)
        self._table = np.array(self.pieces, dtype=object)

    def __len__(self) -> int:
        return len(self.pieces)

    def __contains__(self, piece: str) -> bool:
        return piece in self.index

    def id(self, piece: str) -> int:
        """The id of one piece; KeyError names the piece and the fix."""
        try:
            return self.index[piece]
        except KeyError:
            raise KeyError(f"piece {piece!r} is not in the Vocab; build the Vocab from every game you load "
                           "(load_games builds one from all paths given).") from None

    def encode(self, text: str) -> np.ndarray:
        """int32[n] tokens of `text` (greedy longest match)."""
        out, i = [], 0
        while i < len(text):
            for n in range(min(self._max_len, len(text) - i), 0, -1):
                j = self.index.get(text[i:i + n])
                if j is not None:
                    out.append(j)
                    i += n
                    break
            else:
                raise ValueError(f"cannot encode character {text[i]!r} of {text!r}: not in the Vocab.")
        return np.asarray(out, dtype=np.int32)

    def decode(self, tokens, length=None) -> str:
        """The string of int32 tokens (0 = padding is the empty string); `length` cuts first."""
        tokens = np.asarray(tokens)
        if length is not None:
            tokens = tokens[: int(length)]
        return "".join(self._table[tokens.astype(np.int64)])

    def decode_batch(self, tokens, lengths) -> list[str]:
        """Decodes int32[B, L] with int32[B] lengths."""
        tokens, lengths = np.asarray(tokens), np.asarray(lengths)
        return [self.decode(t, n) for t, n in zip(tokens, lengths)]
