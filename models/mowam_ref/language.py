"""Stand-in language embeddings (numpy only).

There is no text encoder in this project, so an instruction becomes `[L, D]` float32 by a
word-level hashing tokenizer and a fixed, seeded random embedding table, plus a fixed
sinusoidal position code so word order matters. It is deterministic across machines and
numpy versions (FNV-1a hashing; PCG64 table), which is all the bundle needs: the runtime
only ever sees the precomputed files. A real model would ship umT5 embeddings instead.
"""

from __future__ import annotations

import re

import numpy as np

VOCAB_SIZE = 4096
TABLE_SEED = 20260517  # fixed so the same text always embeds the same way


def words(text: str) -> list[str]:
    """Lower-cased alphanumeric words; punctuation separates words."""
    return re.findall(r"[a-z0-9]+", text.lower())


def token_id(word: str) -> int:
    """32-bit FNV-1a of the UTF-8 bytes, folded into the vocabulary (Python's hash() is salted)."""
    h = 0x811C9DC5
    for byte in word.encode("utf-8"):
        h = ((h ^ byte) * 0x01000193) & 0xFFFFFFFF
    return h % VOCAB_SIZE


def slug(text: str) -> str:
    """File-name stem for an instruction: its words joined by underscores."""
    return "_".join(words(text))


class HashingEmbedder:
    """Maps text to `(lang [L, D] float32, mask [L] bool)`."""

    def __init__(self, tokens: int, dim: int, seed: int = TABLE_SEED):
        self.tokens = tokens
        self.dim = dim
        rng = np.random.default_rng(seed)
        self.table = rng.standard_normal((VOCAB_SIZE, dim)).astype(np.float32)
        pos = np.arange(tokens, dtype=np.float64)[:, None]
        freq = np.exp(-np.log(100.0) * np.arange(dim // 2, dtype=np.float64) / max(dim // 2, 1))
        code = np.concatenate([np.sin(pos * freq), np.cos(pos * freq)], axis=1)
        self.position = (0.3 * code).astype(np.float32)

    def embed(self, text: str, fill: bool) -> tuple[np.ndarray, np.ndarray]:
        """Embed `text`. With `fill`, words are cycled so every token is valid (for .npy
        files); otherwise the tail is zero padding with mask false."""
        ids = [token_id(w) for w in words(text)][: self.tokens]
        if not ids:
            raise ValueError(f"instruction {text!r} has no words")
        lang = np.zeros((self.tokens, self.dim), dtype=np.float32)
        mask = np.zeros(self.tokens, dtype=bool)
        count = self.tokens if fill else len(ids)
        for i in range(count):
            lang[i] = self.table[ids[i % len(ids)]] + self.position[i]
            mask[i] = True
        return lang, mask
