"""The OpenVLA prompt layout with the built-in byte tokenizer and a real SentencePiece model."""

import numpy as np
import pytest

from evla_jax.actions import tokenizer as tok
from tests.require import require_modules


def test_byte_tokenizer_layout():
    t = tok.ByteTokenizer()
    tokens, mask, start = tok.build_tokens(t, ["Pick up the BALL", "stack"], 56, max_len=160)
    for i, instr in enumerate(["pick up the ball", "stack"]):
        text = f"In: What action should the robot take to {instr}?\nOut:"
        expect = [1] + [3 + b for b in text.encode()]
        n = len(expect)
        assert start[i] == n
        np.testing.assert_array_equal(tokens[i, :n], expect)
        assert tokens[i, n + 56] == 2  # </s> after the 56 slots
        assert mask[i].sum() == n + 57 and mask[i, : n + 57].all()
        assert (tokens[i, n + 57 :] == 0).all()
    assert t.decode(tokens[1, 1 : start[1]]) == "In: What action should the robot take to stack?\nOut:"


def test_too_long_instruction_is_a_clear_error():
    with pytest.raises(ValueError, match="max_tokens"):
        tok.build_tokens(tok.ByteTokenizer(), ["x" * 500], 56, max_len=128)
    with pytest.raises(TypeError):
        tok.build_tokens(tok.ByteTokenizer(), "not a list", 56, max_len=128)


def test_sentencepiece_tokenizer_appends_space_marker(tmp_path):
    (spm,) = require_modules("sentencepiece", hint="pip install -e .")
    corpus = tmp_path / "corpus.txt"
    lines = [
        "In: What action should the robot take to pick up the block?",
        "Out: place it away from the robot. open the drawer. stack the blocks.",
    ] * 50
    corpus.write_text("\n".join(lines))
    spm.SentencePieceTrainer.train(
        input=str(corpus), model_prefix=str(tmp_path / "tokenizer"), vocab_size=60,
        model_type="bpe", byte_fallback=False, bos_id=1, eos_id=2, unk_id=0, pad_id=-1,
        user_defined_symbols=["\u2581"],
    )
    t = tok.get_tokenizer(str(tmp_path))
    ids = tok.prompt_ids(t, "Pick up the block")
    assert ids[0] == t.bos_id and ids[-1] == t.space_marker_id
    assert t.decode(ids[1:]).startswith("In: What action should the robot take to pick up the block?")
    with pytest.raises(FileNotFoundError, match="tokenizer.model"):
        tok.get_tokenizer(str(tmp_path / "missing"))


def test_bare_prompt_layout_and_its_errors():
    """prompt="bare": [BOS] + the lowercased instruction + newline, then the slots and </s>."""
    t = tok.ByteTokenizer()
    tokens, mask, start = tok.build_tokens(t, ["Open the DRAWER "], 56, max_len=80, prompt="bare")
    expect = [1] + [3 + b for b in b"open the drawer\n"]
    assert start[0] == len(expect) == 17
    np.testing.assert_array_equal(tokens[0, :17], expect)
    assert tokens[0, 17 + 56] == 2 and mask[0].sum() == 17 + 57
    with pytest.raises(ValueError, match="unknown prompt layout 'short'"):
        tok.build_tokens(t, ["x"], 56, max_len=80, prompt="short")
    from evla_jax.models.config import get_model_config

    with pytest.raises(ValueError, match="prompt='short'"):
        get_model_config("debug", prompt="short")
    # the OpenVLA layout stays the default everywhere (the 7B weights were trained on it)
    assert get_model_config("7b").prompt == "openvla" and get_model_config("small").prompt == "openvla"


def _reference_word_ids(text: str) -> list:
    """An independent reading of WordTokenizer's rule for text of lowercase words separated by
    single spaces, ending in a newline: each known word one id (259 + its index), others bytes."""
    words = text[:-1].split(" ")
    ids = []
    for k, w in enumerate(words):
        piece = w if k == 0 else " " + w
        if w in tok.WORDS:
            ids.append(259 + tok.WORDS.index(w))
        else:
            ids.extend(3 + b for b in piece.encode())
    return ids + [3 + ord("\n")]


def test_word_tokenizer_matches_a_reference_and_keeps_the_byte_ids():
    t = tok.WordTokenizer()
    assert t.num_ids == 259 + len(tok.WORDS) and (t.bos_id, t.eos_id, t.pad_id) == (1, 2, 0)
    for text in ["pick up the block and place it away from the robot\n", "open the drawer\n",
                 "stack the red block on the blue block\n", "put the zebra in the basket\n",
                 "pickup the ball\n", "the\n"]:
        assert t.encode(text) == _reference_word_ids(text), text
    # "pick up the ball": 4 word ids; a word glued to letters, a capital or a non-space before it is bytes
    assert t.encode("pick up the ball") == [259 + tok.WORDS.index(w) for w in ("pick", "up", "the", "ball")]
    assert t.encode("theball") == [3 + b for b in b"theball"]
    assert t.encode("The") == [3 + b for b in b"The"]
    assert t.encode("(the)") == [3 + b for b in b"(the)"]
    assert t.encode(" the") == [3 + 32] + [3 + b for b in b"the"]  # a leading space is not absorbed at the start
    assert t.encode("é") == tok.ByteTokenizer().encode("é")


def test_word_tokenizer_round_trips_every_string():
    t = tok.WordTokenizer()
    rng = np.random.default_rng(0)
    alphabet = list("the pickupblo\né,") + [" the", " pick", " up", "drawer", "  "]
    for _ in range(300):
        text = "".join(rng.choice(alphabet, size=rng.integers(0, 12)))
        ids = t.encode(text)
        assert t.decode(ids) == text, (text, ids)
        assert all(3 <= i < t.num_ids for i in ids)


def test_every_instruction_of_the_twin_is_short_with_words():
    """Every suite's instruction in the bare prompt: 4-13 tokens with words (16-57 with bytes), so
    76 text positions hold the longest with its 56 action slots (bytes need 116)."""
    from evla_jax.sim import tasks

    t = tok.get_tokenizer("builtin:words")
    instructions = sorted({task.instruction for s in tasks.SUITES for task in tasks.suite(s)})
    lengths = [len(tok.prompt_ids(t, i, "bare")) - 1 for i in instructions]
    assert max(lengths) <= 13 and min(lengths) >= 4  # "open the drawer\n": 3 words + the newline
    assert max(len(tok.prompt_ids(tok.ByteTokenizer(), i, "bare")) - 1 for i in instructions) == 57
    tokens, mask, start = tok.build_tokens(t, instructions, 56, 76, prompt="bare")
    assert (tokens[np.arange(len(instructions)), start + 56] == t.eos_id).all()
    for i, text in enumerate(instructions):
        assert t.decode(tokens[i, 1:start[i]]) == text.lower() + "\n"


def test_builtin_names_and_the_bins_check():
    assert isinstance(tok.get_tokenizer(None), tok.ByteTokenizer)
    assert isinstance(tok.get_tokenizer("builtin:bytes"), tok.ByteTokenizer)
    assert isinstance(tok.get_tokenizer("builtin:words"), tok.WordTokenizer)
    assert tok.is_builtin("builtin:words") and tok.is_builtin(None) and not tok.is_builtin("/x/tokenizer.model")
    with pytest.raises(ValueError, match="builtin:words"):
        tok.get_tokenizer("builtin:word")
    from evla_jax.actions import bins

    tok.check_fits(tok.ByteTokenizer(), bins.first_bin_id(515))
    with pytest.raises(ValueError, match=f"vocab_size to at least {259 + len(tok.WORDS) + 256}"):
        tok.check_fits(tok.WordTokenizer(), bins.first_bin_id(515))
    tok.check_fits(tok.WordTokenizer(), bins.first_bin_id(259 + len(tok.WORDS) + 256))
