"""The instruction tokenizers: the word-level one over the packaged LIBERO vocabulary, and the
subword one (SentencePiece, byte fallback) that loses no word."""
import json
import os

import jax
import numpy as np
import pytest

from freqfm_jax.model import tokenizer as tokenizer_lib
from freqfm_jax.model.tokenizer import PAD_ID, UNK_ID, SentencePieceTokenizer, Tokenizer
from freqfm_jax.sim import language
from freqfm_jax.sim import libero_source
from freqfm_jax.sim import tasks

LIBERO_EXAMPLES = [
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "open the middle drawer of the cabinet",
    "put the wine bottle on top of the cabinet",
    "pick up the alphabet soup and place it in the basket",
    "put the yellow and white mug in the microwave and close it",
]


@pytest.fixture(scope="module")
def tok():
    return Tokenizer.load()


def test_vocab_layout(tok):
    assert tok.words[PAD_ID] == "<pad>" and tok.words[UNK_ID] == "<unk>"
    assert tok.vocab_size == len(tok.words) > 50


def test_round_trip_covers_libero_instructions(tok):
    for text in LIBERO_EXAMPLES:
        ids, mask = tok.encode(text, 24)
        assert ids.dtype == np.int32 and mask.dtype == bool and ids.shape == mask.shape == (24,)
        assert UNK_ID not in ids[mask]
        assert tok.decode(ids, mask) == text


def test_normalisation_unknown_padding_truncation(tok):
    ids, mask = tok.encode("Put the BOWL, on the plate!", 8)
    assert tok.decode(ids, mask) == "put the bowl on the plate"
    assert mask.tolist() == [True] * 6 + [False] * 2 and ids[6:].tolist() == [PAD_ID, PAD_ID]
    ids, mask = tok.encode("put the zebra on the plate", 8)
    assert ids[2] == UNK_ID and mask[2]
    ids, mask = tok.encode("put the bowl on the plate", 3)
    assert tok.decode(ids, mask) == "put the bowl" and mask.all()
    ids, mask = tok.encode("", 4)
    assert not mask.any() and (ids == PAD_ID).all()


def test_encode_batch(tok):
    ids, mask = tok.encode_batch(["turn on the stove", "put the bowl on the plate"], 5)
    assert ids.shape == mask.shape == (2, 5) and ids.dtype == np.int32
    assert mask.sum(1).tolist() == [4, 5]
    np.testing.assert_array_equal(ids[0], tok.encode("turn on the stove", 5)[0])


def test_bad_input(tok, tmp_path):
    with pytest.raises(ValueError, match="max_len"):
        tok.encode("turn on the stove", 0)
    with pytest.raises(ValueError, match="does not exist"):
        Tokenizer.load(str(tmp_path / "missing.txt"))
    bad = tmp_path / "bad.txt"
    bad.write_text("hello\nworld\n")
    with pytest.raises(ValueError, match="<pad>"):
        Tokenizer.load(str(bad))


# --- the subword tokenizer (SentencePiece, the default of new runs) --------------------------
@pytest.fixture(scope="module")
def sp():
    return tokenizer_lib.load("sentencepiece")


def _libero_instructions():
    return sorted({libero_source.benchmark_instruction(n) for s in libero_source.SUITES
                   for n in libero_source.task_names(s)})


def test_packaged_model_is_small_and_holds_every_libero_word_as_one_piece(sp):
    assert sp.vocab_size == tokenizer_lib.SENTENCEPIECE_VOCAB
    assert sp.processor.IdToPiece(PAD_ID) == "<pad>" and sp.processor.IdToPiece(UNK_ID) == "<unk>"
    assert os.path.getsize(tokenizer_lib.DEFAULT_SENTENCEPIECE) < 300_000
    texts = _libero_instructions() + [t.instruction for t in tasks.TASKS]
    assert len(texts) >= 112
    for text in texts:
        ids, mask = sp.encode(text, 24)
        assert mask.sum() == len(text.split()), text  # one piece per word: no longer than words
        assert UNK_ID not in ids[mask]
        assert sp.decode(ids, mask) == text


def test_no_word_is_lost(sp):
    # Words, letters and symbols the instructions never use: pieces or bytes, never <unk>.
    text = "Put the Zebra-shaped mug (ÄÖ 😀) into the refrigerator, bitte!"
    ids, mask = sp.encode(text, 64)
    assert mask.sum() > len(text.split()) and UNK_ID not in ids[mask]
    assert sp.decode(ids, mask) == text.lower()  # the model case-folds
    assert "<unk>" not in sp.pieces(text)
    words = Tokenizer.load()
    w_ids, w_mask = words.encode(text, 64)
    assert UNK_ID in w_ids[w_mask]  # what the word tokenizer loses


def test_sentencepiece_interface_matches_the_word_tokenizer(sp):
    ids, mask = sp.encode("put the bowl on the plate", 8)
    assert ids.dtype == np.int32 and mask.dtype == bool and ids.shape == (8,)
    assert mask.tolist() == [True] * 6 + [False] * 2 and (ids[6:] == PAD_ID).all()
    ids, mask = sp.encode("put the bowl on the plate", 3)
    assert mask.all() and sp.decode(ids, mask) == "put the bowl"
    ids, mask = sp.encode("", 4)
    assert not mask.any() and (ids == PAD_ID).all()
    batch, batch_mask = sp.encode_batch(["turn on the stove", "put the bowl on the plate"], 5)
    assert batch.shape == batch_mask.shape == (2, 5) and batch_mask.sum(1).tolist() == [4, 5]
    np.testing.assert_array_equal(batch[0], sp.encode("turn on the stove", 5)[0])
    with pytest.raises(ValueError, match="max_len"):
        sp.encode("turn on the stove", 0)
    assert set(sp.files) == {"tokenizer.model"} and set(Tokenizer.load().files) == {"vocab.txt"}


def test_the_packaged_model_is_what_its_command_trains(tmp_path):
    # scripts/train_tokenizer.py's training, repeated: the same bytes as the committed file.
    path = tokenizer_lib.train_sentencepiece(language.training_texts(),
                                             str(tmp_path / "again.model"))
    with open(path, "rb") as a, open(tokenizer_lib.DEFAULT_SENTENCEPIECE, "rb") as b:
        assert a.read() == b.read()


def test_any_sentencepiece_model_file_loads(tmp_path):
    # A model trained here with SentencePiece's own defaults (unk 0, bos 1, eos 2, no pad, no
    # byte fallback), as a foreign tokenizer.model (PaliGemma's, say) is: same class, padding
    # still PAD_ID under a False mask.
    import sentencepiece
    path = tmp_path / "foreign.model"
    with open(path, "wb") as f:
        sentencepiece.SentencePieceTrainer.Train(
            sentence_iterator=iter(["open the drawer", "close the drawer", "turn on the stove",
                                    "put the bowl on the plate"] * 4), model_writer=f,
            vocab_size=20, num_threads=1, minloglevel=2)
    tok = SentencePieceTokenizer.load(str(path))
    assert tok.vocab_size == 20 and tok.files == {"tokenizer.model": str(path)}
    ids, mask = tok.encode("open the stove", 24)
    assert 0 < mask.sum() < 24 and (ids[~mask] == PAD_ID).all()
    assert ids[0] == tok.processor.bos_id() == 1  # the model's BOS first, as openpi's prompts
    assert tok.decode(ids, mask) == "open the stove"
    bad = tmp_path / "bad.model"
    bad.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a SentencePiece model"):
        SentencePieceTokenizer.load(str(bad))
    with pytest.raises(ValueError, match="does not exist"):
        SentencePieceTokenizer.load(str(tmp_path / "missing.model"))
    with pytest.raises(ValueError, match="unknown tokenizer 'bpe'"):
        tokenizer_lib.load("bpe")


def test_a_sentencepiece_file_from_the_config_travels_in_the_bundle(tmp_path):
    # A tokenizer.model as PaliGemma's is made (pad 0, eos 1, bos 2, unk 3, byte fallback),
    # trained here, named by data.tokenizer_path: the run's tokenizer, copied into the bundle
    # and read back from it by the policy; words it never saw are spelt, never dropped.
    import sentencepiece
    from flax import nnx

    from configs import debug
    from freqfm_jax import bundle, config as config_lib, embodiment, policy as policy_lib
    from freqfm_jax import spectrum
    from freqfm_jax.model import ActionExpert, ModelConfig

    def train(path, byte_fallback):
        with open(path, "wb") as f:
            sentencepiece.SentencePieceTrainer.Train(
                sentence_iterator=iter(language.training_texts()), model_writer=f,
                vocab_size=300 if byte_fallback else 200, byte_fallback=byte_fallback,
                pad_id=0, eos_id=1, bos_id=2, unk_id=3, num_threads=1, minloglevel=2)
        return str(path)

    cfg = debug.get_config()
    cfg.data.tokenizer_path = train(tmp_path / "paligemma_like.model", byte_fallback=True)
    config_lib.validate(cfg)
    tok = tokenizer_lib.from_config(cfg)
    assert isinstance(tok, SentencePieceTokenizer) and tok.vocab_size == 300
    text = "put the zebra in the Kühlschrank 😀"
    ids, mask = tok.encode(text, 48)
    assert ids[0] == 2 and 3 not in ids[mask]  # BOS first; no <unk>: bytes for the unseen
    assert mask.sum() > len(text.split()) and tok.decode(ids, mask) == text
    # Without byte fallback an unseen character is <unk>, a real token, not a dropped one.
    plain = SentencePieceTokenizer.load(train(tmp_path / "plain.model", byte_fallback=False))
    plain_ids, plain_mask = plain.encode("put the 😀 on the plate", 48)
    assert 3 in plain_ids[plain_mask] and plain_mask.sum() >= 6

    model_cfg = ModelConfig.from_config(cfg, tok.vocab_size)
    abstract = nnx.split(nnx.eval_shape(lambda: ActionExpert(model_cfg, rngs=nnx.Rngs(0))))[1]
    state = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), abstract)
    rng = np.random.default_rng(0)
    stats = spectrum.compute_stats(
        iter([{"actions": rng.normal(size=(16, cfg.data.horizon, embodiment.ACTION_DIM)),
               "state": rng.normal(size=(16, embodiment.STATE_DIM))}]),
        embodiment.SMOOTH_DIMS, cfg.data.normalization, cfg.data.horizon)
    written = bundle.write(tmp_path / "export", state, json.loads(cfg.to_json()), stats,
                           tok.files)
    loaded = policy_lib.load(written).tokenizer
    assert loaded.path == os.path.join(written, bundle.TOKENIZER_DIR, "tokenizer.model")
    with open(loaded.path, "rb") as a, open(cfg.data.tokenizer_path, "rb") as b:
        assert a.read() == b.read()
    np.testing.assert_array_equal(loaded.encode(text, 48)[0], ids)

