"""Word-level tokenizer over the packaged LIBERO vocabulary (`vocab.txt`, one word per line).

Index 0 is "<pad>", 1 is "<unk>". Text is lowercased, punctuation is removed and the rest is split
on whitespace; unknown words map to <unk>; sequences are truncated / padded to `max_len`.
"""
import os
import string

import numpy as np

PAD, UNK = "<pad>", "<unk>"
PAD_ID, UNK_ID = 0, 1
DEFAULT_VOCAB = os.path.join(os.path.dirname(os.path.abspath(__file__)), "vocab.txt")
_STRIP_PUNCTUATION = str.maketrans("", "", string.punctuation)


def normalize(text: str) -> list[str]:
    """'Put the bowl, on the plate.' -> ['put', 'the', 'bowl', 'on', 'the', 'plate']."""
    return text.lower().translate(_STRIP_PUNCTUATION).split()


class Tokenizer:
    def __init__(self, words):
        words = list(words)
        if words[:2] != [PAD, UNK]:
            raise ValueError(f"vocabulary must start with {PAD!r}, {UNK!r}; got {words[:2]}")
        if len(set(words)) != len(words):
            raise ValueError("vocabulary has duplicate words")
        self.words = words
        self.ids = {w: i for i, w in enumerate(words)}

    @classmethod
    def load(cls, path: str | None = None) -> "Tokenizer":
        """Reads a vocabulary file (default: the packaged freqfm_jax/model/vocab.txt)."""
        path = DEFAULT_VOCAB if path is None else path
        if not os.path.exists(path):
            raise ValueError(f"vocabulary file {path!r} does not exist")
        with open(path, encoding="utf-8") as f:
            return cls(line.strip() for line in f if line.strip())

    @property
    def vocab_size(self) -> int:
        return len(self.words)

    def encode(self, text: str, max_len: int):
        """-> ids int32 [max_len], mask bool [max_len] (True on real tokens)."""
        if not isinstance(max_len, (int, np.integer)) or max_len < 1:
            raise ValueError(f"max_len must be a positive integer, got {max_len!r}")
        if not isinstance(text, str):
            raise ValueError(f"text must be a str, got {type(text)}")
        tokens = [self.ids.get(w, UNK_ID) for w in normalize(text)][:max_len]
        ids = np.full((max_len,), PAD_ID, np.int32)
        ids[:len(tokens)] = tokens
        mask = np.zeros((max_len,), bool)
        mask[:len(tokens)] = True
        return ids, mask

    def encode_batch(self, texts, max_len: int):
        """list of B strings -> ids int32 [B, max_len], mask bool [B, max_len]."""
        pairs = [self.encode(t, max_len) for t in texts]
        if not pairs:
            return np.zeros((0, max_len), np.int32), np.zeros((0, max_len), bool)
        ids, masks = zip(*pairs)
        return np.stack(ids), np.stack(masks)

    def decode(self, ids, mask=None) -> str:
        """ids [L] (mask [L]) -> the space-joined words, padding dropped."""
        ids = np.asarray(ids)
        keep = ids != PAD_ID if mask is None else np.asarray(mask, bool)
        return " ".join(self.words[int(i)] for i in ids[keep])
