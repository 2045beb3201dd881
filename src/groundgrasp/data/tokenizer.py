"""CLIP's BPE tokenizer (open_clip ships the vocabulary), cut to the task's context length.

A sentence longer than the context is truncated and keeps its end-of-text token, whose position
gives the sentence feature.
"""

from __future__ import annotations

from functools import lru_cache

import torch
from open_clip.tokenizer import SimpleTokenizer


@lru_cache(maxsize=4)
def _tokenizer(context_length: int) -> SimpleTokenizer:
    return SimpleTokenizer(context_length=context_length)


def tokenize(text: str | list[str], context_length: int) -> torch.Tensor:
    """(L,) for one string, (N, L) for a list; padding is 0."""
    tokens = _tokenizer(context_length)(text if isinstance(text, list) else [text])
    return tokens if isinstance(text, list) else tokens[0]
