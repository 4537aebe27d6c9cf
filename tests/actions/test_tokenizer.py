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
