"""Word-level tokenizer over the packaged LIBERO vocabulary."""
import numpy as np
import pytest

from freqfm_jax.model.tokenizer import PAD_ID, UNK_ID, Tokenizer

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
