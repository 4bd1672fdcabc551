"""The instruction tokenizers: ids [L] and a mask [L] per text, padded with PAD_ID (0).

- "sentencepiece" (SentencePieceTokenizer, the default of new runs): any SentencePiece model file;
  the packaged one (`instructions.model`) is trained on LIBERO's instructions and their
  rewordings, with byte fallback, so no word is lost;
- "words" (Tokenizer, bundles written before the subword tokenizer): the packaged LIBERO
  vocabulary (`vocab.txt`, one word per line); index 0 is "<pad>", 1 is "<unk>"; text is
  lowercased, punctuation removed, split on whitespace; unknown words map to <unk>.

Sequences are truncated / padded to `max_len`. `load(kind, path)` reads either.
"""
import io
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
    FILE = "vocab.txt"  # its name in an inference bundle

    def __init__(self, words):
        words = list(words)
        if words[:2] != [PAD, UNK]:
            raise ValueError(f"vocabulary must start with {PAD!r}, {UNK!r}; got {words[:2]}")
        if len(set(words)) != len(words):
            raise ValueError("vocabulary has duplicate words")
        self.words = words
        self.ids = {w: i for i, w in enumerate(words)}
        self.path = None  # the vocabulary file, when read from one

    @classmethod
    def load(cls, path: str | None = None) -> "Tokenizer":
        """Reads a vocabulary file (default: the packaged freqfm_jax/model/vocab.txt)."""
        path = DEFAULT_VOCAB if path is None else path
        if not os.path.exists(path):
            raise ValueError(f"vocabulary file {path!r} does not exist")
        with open(path, encoding="utf-8") as f:
            tokenizer = cls(line.strip() for line in f if line.strip())
        tokenizer.path = path
        return tokenizer

    @property
    def vocab_size(self) -> int:
        return len(self.words)

    def encode(self, text: str, max_len: int):
        """-> ids int32 [max_len], mask bool [max_len] (True on real tokens)."""
        _check_encode_args(text, max_len)
        return _pad([self.ids.get(w, UNK_ID) for w in normalize(text)], int(max_len))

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

    @property
    def files(self) -> dict:
        """{name in a bundle: the file it was read from}: what an inference bundle carries."""
        return {self.FILE: self.path} if self.path else {}


def _pad(pieces: list[int], max_len: int):
    """Piece ids -> ids int32 [max_len] (PAD_ID after the text), mask bool [max_len]."""
    pieces = pieces[:max_len]
    ids = np.full((max_len,), PAD_ID, np.int32)
    ids[:len(pieces)] = pieces
    mask = np.zeros((max_len,), bool)
    mask[:len(pieces)] = True
    return ids, mask


def _check_encode_args(text, max_len):
    if not isinstance(max_len, (int, np.integer)) or max_len < 1:
        raise ValueError(f"max_len must be a positive integer, got {max_len!r}")
    if not isinstance(text, str):
        raise ValueError(f"text must be a str, got {type(text)}")


# --- subword tokenizer -----------------------------------------------------------------------
# The packaged model: trained on every LIBERO instruction and their rewordings
# (scripts/train_tokenizer.py; docs/decisions.md, "Tokenizer").
DEFAULT_SENTENCEPIECE = os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                     "instructions.model")
# Pieces of the packaged model: 2 controls, 256 bytes, the rest characters and BPE merges; the
# least size tried at which every LIBERO instruction takes one piece per word (docs/decisions.md).
SENTENCEPIECE_VOCAB = 768
MODEL_TYPE = "bpe"  # unigram, on this small corpus, splits even frequent words


class SentencePieceTokenizer:
    """Any SentencePiece model file (the packaged instruction model, or e.g. PaliGemma's
    tokenizer.model, 257k pieces) behind the word tokenizer's interface. With byte fallback
    (the packaged model's) no text loses a word: what it has no piece for is spelt in bytes.

    Padding is PAD_ID (0) whatever id 0 means to the model: the mask, not the id, tells the
    model which tokens are real (the prefix attends to masked-in keys only)."""

    FILE = "tokenizer.model"

    def __init__(self, model_bytes: bytes, path: str | None = None):
        import sentencepiece  # here: only this tokenizer needs the package
        self.processor = sentencepiece.SentencePieceProcessor()
        try:
            self.processor.LoadFromSerializedProto(model_bytes)
        except (RuntimeError, OSError) as e:
            raise ValueError(f"{path or 'the given bytes'}: not a SentencePiece model "
                             f"({e})") from None
        self.path = path

    @classmethod
    def load(cls, path: str | None = None) -> "SentencePieceTokenizer":
        """Reads a SentencePiece model file (default: the packaged instructions.model)."""
        path = DEFAULT_SENTENCEPIECE if path is None else os.fspath(path)
        if not os.path.isfile(path):
            raise ValueError(f"SentencePiece model file {path!r} does not exist")
        with open(path, "rb") as f:
            return cls(f.read(), path)

    @property
    def vocab_size(self) -> int:
        return int(self.processor.GetPieceSize())

    files = Tokenizer.files

    def pieces(self, text: str) -> list[str]:
        """'open the fridge' -> its pieces, e.g. ['▁open', '▁the', '▁f', 'r', ...]."""
        return list(self.processor.EncodeAsPieces(text))

    def encode(self, text: str, max_len: int):
        """-> ids int32 [max_len], mask bool [max_len] (True on real tokens). A model that
        defines a BOS piece (PaliGemma's) gets it first, as openpi's PaligemmaTokenizer feeds
        the π0 backbone; the packaged model has none."""
        _check_encode_args(text, max_len)
        bos = int(self.processor.bos_id())
        ids = ([bos] if bos >= 0 else []) + list(self.processor.EncodeAsIds(text))
        return _pad(ids, int(max_len))

    encode_batch = Tokenizer.encode_batch

    def decode(self, ids, mask=None) -> str:
        """ids [L] (mask [L]) -> the text, padding dropped."""
        ids = np.asarray(ids)
        keep = ids != PAD_ID if mask is None else np.asarray(mask, bool)
        return self.processor.DecodeIds([int(i) for i in ids[keep]])


def train_sentencepiece(texts, path: str, vocab_size: int = SENTENCEPIECE_VOCAB) -> str:
    """Trains a unigram SentencePiece model with byte fallback on `texts` (strs) into `path`
    (the .model file) -> path. Deterministic: one thread, every sentence, no shuffling; ids 0
    and 1 are <pad> and <unk> as in the word tokenizer; text is NFKC-normalised and case-folded
    by the model itself."""
    import sentencepiece
    texts = sorted(set(t.strip() for t in texts if t.strip()))
    if not texts:
        raise ValueError("train_sentencepiece needs at least one non-empty text")
    model = io.BytesIO()
    sentencepiece.SentencePieceTrainer.Train(
        sentence_iterator=iter(texts), model_writer=model, vocab_size=int(vocab_size),
        model_type=MODEL_TYPE, byte_fallback=True, character_coverage=1.0,
        normalization_rule_name="nmt_nfkc_cf", pad_id=PAD_ID, unk_id=UNK_ID, bos_id=-1,
        eos_id=-1, num_threads=1, input_sentence_size=0, shuffle_input_sentence=False,
        hard_vocab_limit=False, minloglevel=2)
    with open(path, "wb") as f:
        f.write(model.getvalue())
    return path


KINDS = {"words": Tokenizer, "sentencepiece": SentencePieceTokenizer}
DEFAULT_KIND = "sentencepiece"


def load(kind: str = DEFAULT_KIND, path: str | None = None):
    """The tokenizer `kind` ("words" | "sentencepiece") read from `path` (None: the packaged
    file of that kind)."""
    if kind not in KINDS:
        raise ValueError(f"unknown tokenizer {kind!r}; known: {', '.join(KINDS)}")
    return KINDS[kind].load(path)


def from_config(cfg):
    """The tokenizer of a run's config (data.tokenizer, data.tokenizer_path)."""
    return load(cfg.data.tokenizer, cfg.data.get("tokenizer_path") or None)
