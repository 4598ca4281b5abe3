"""A byte-level tokenizer: the 256 byte values plus four special tokens."""

from __future__ import annotations

from dataclasses import dataclass

PAD, BOS, EOS, SEP = 256, 257, 258, 259
VOCAB_SIZE = 260
IGNORE = -100  # target value ignored by the cross-entropy


@dataclass(frozen=True)
class ByteTokenizer:
    """UTF-8 bytes as tokens; ``decode`` drops special tokens and stops at EOS."""

    vocab_size: int = VOCAB_SIZE

    def encode(self, text: str, max_tokens: int) -> list[int]:
        """The text's bytes, truncated to ``max_tokens``."""
        return list(text.encode("utf-8")[: max(0, max_tokens)])

    def prompt(self, text: str, max_tokens: int) -> list[int]:
        """BOS + the instruction's bytes (at most ``max_tokens`` in all)."""
        return [BOS, *self.encode(text, max_tokens - 1)]

    def cot(self, text: str, max_tokens: int) -> tuple[list[int], list[int]]:
        """Teacher-forcing input [SEP, b1..bT] and target [b1..bT, EOS] (each at most ``max_tokens``)."""
        body = self.encode(text, max_tokens - 1)
        return [SEP, *body], [*body, EOS]

    def decode(self, tokens: list[int]) -> str:
        out = bytearray()
        for t in tokens:
            if t == EOS:
                break
            if 0 <= t < 256:
                out.append(t)
        return out.decode("utf-8", errors="replace")
