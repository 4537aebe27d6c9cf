"""The prompt: tokenizers and the OpenVLA(-OFT) token layout of one example.

  [BOS] "In: What action should the robot take to {instruction lowercased}?\nOut:" [29871?]
        <K*D action slots> [</s>] <right padding>

(prompt "openvla"; "bare" puts the lowercased instruction and a newline in place of the template).

Three tokenizers share one interface (`bos_id`, `eos_id`, `pad_id`, `num_ids`,
`encode(text) -> list[int]` without BOS/EOS, `space_marker_id`):
- `LlamaTokenizer`: the real Llama-2 SentencePiece model from a checkpoint's tokenizer.model.
  Llama emits the lone space marker (id 29871) after "Out:" only sometimes; OpenVLA appends it
  when missing, and so do we.
- `ByteTokenizer`: built in, for models trained from scratch (no download). Its ids follow
  Llama's own layout for special and byte-fallback tokens: 0 <unk>, 1 <s>, 2 </s>, 3..258 the
  UTF-8 bytes; the bins are the last 256 ids of the model's base vocabulary (>= 515).
- `WordTokenizer`: built in too: the byte tokenizer's ids plus one id per word of a fixed list
  (`WORDS`: every word of the twin's instructions and common manipulation words), a word taking
  the space before it as SentencePiece's "\u2581word" pieces do; anything else falls back to
  bytes. An instruction of the twin is 3-12 tokens instead of 15-56, so a from-scratch model's
  decoder runs 40 fewer positions (configs/sim.py:cpu).

A model config's `tokenizer` names one: None or "builtin:bytes", "builtin:words", or the path of
a SentencePiece tokenizer.model (or of a folder holding one). The name travels in the
checkpoint's config and in the exported manifest.

This file knows nothing of models or datasets; it only turns strings into ids.
"""

from __future__ import annotations

import os
import re
from typing import Protocol, Sequence

import numpy as np

PROMPT_TEMPLATE = "In: What action should the robot take to {instruction}?\nOut:"
# Named prompt layouts (a model config's `prompt`): "openvla" is OpenVLA's, which the 7B weights
# were trained on; "bare" is the instruction alone, for models trained from scratch with the byte
# tokenizer, where the 46 constant bytes of OpenVLA's template are 46 decoder tokens of no
# information (a third of the CPU default's sequence).
PROMPTS = {"openvla": PROMPT_TEMPLATE, "bare": "{instruction}\n"}
LLAMA_SPACE_MARKER_ID = 29871


class Tokenizer(Protocol):
    bos_id: int
    eos_id: int
    pad_id: int
    num_ids: int  # ids are 0 .. num_ids - 1: a model's action bins must start at or after it
    space_marker_id: int | None

    def encode(self, text: str) -> list[int]: ...


class ByteTokenizer:
    """UTF-8 bytes at ids 3..258, Llama-style specials; needs no file."""

    bos_id = 1
    eos_id = 2
    pad_id = 0
    space_marker_id = None
    num_ids = 259

    def encode(self, text: str) -> list[int]:
        return [3 + b for b in text.encode("utf-8")]

    def decode(self, ids: Sequence[int]) -> str:
        return bytes(int(i) - 3 for i in ids if 3 <= int(i) < 259).decode("utf-8", errors="replace")


# The words of WordTokenizer, in id order (259 + index). Append only: a trained model's embeddings
# are indexed by these ids, so reordering or removing one silently changes what a checkpoint reads.
WORDS = (
    # every word of the twin's instructions (sim/tasks.py, all five suites)
    "and", "away", "ball", "block", "blue", "close", "cube", "drawer", "from", "green", "it",
    "left", "on", "open", "pick", "place", "purple", "red", "right", "robot", "rock", "stack",
    "the", "to", "up",
    # common words of tabletop instructions (LIBERO, BridgeData, the arm's own tasks)
    "a", "in", "into", "of", "onto", "put", "top", "bowl", "plate", "cup", "mug", "box",
    "basket", "table", "shelf", "cabinet", "stove", "microwave", "turn", "move", "push", "pull",
    "lift", "grasp", "front", "back", "middle", "yellow", "white", "black", "orange", "small",
)
BYTE_IDS = 259  # 3 specials + 256 bytes: where WordTokenizer's words begin
_LOWER_WORD = re.compile(r"[a-z]+")
_WORD_IDS = {w: BYTE_IDS + i for i, w in enumerate(WORDS)}
if len(_WORD_IDS) != len(WORDS) or not all(_LOWER_WORD.fullmatch(w) for w in WORDS):
    raise ValueError("tokenizer.WORDS must be distinct lowercase a-z words")


class WordTokenizer:
    """ByteTokenizer's ids (0 <unk>, 1 <s>, 2 </s>, 3..258 bytes) and one id per word of WORDS
    (259..). A word of WORDS at the start of the text, or after a space (the space absorbed into
    the word's id, as SentencePiece's "\u2581word"), and not followed by another letter, is one
    token; every other character is its UTF-8 bytes. `decode(encode(t)) == t` for every string.
    Words are matched lowercase (prompt_text lowercases the instruction); needs no file."""

    bos_id = 1
    eos_id = 2
    pad_id = 0
    space_marker_id = None
    words = WORDS
    num_ids = BYTE_IDS + len(WORDS)

    def encode(self, text: str) -> list[int]:
        ids, i, n = [], 0, len(text)
        while i < n:
            if i == 0 or text[i] == " ":  # a word begins the text, or follows the space at i
                m = _LOWER_WORD.match(text, i if i == 0 else i + 1)
                if m is not None and m.group(0) in _WORD_IDS:  # [a-z]+ is greedy: m ends at a non-letter
                    ids.append(_WORD_IDS[m.group(0)])
                    i = m.end()
                    continue
            ids.extend(3 + b for b in text[i].encode("utf-8"))
            i += 1
        return ids

    def decode(self, ids: Sequence[int]) -> str:
        out = bytearray()
        for k, t in enumerate(int(i) for i in ids):
            if 3 <= t < BYTE_IDS:
                out.append(t - 3)
            elif BYTE_IDS <= t < self.num_ids:
                out += (b"" if k == 0 else b" ") + self.words[t - BYTE_IDS].encode("ascii")
        return out.decode("utf-8", errors="replace")


BUILTIN = {"builtin:bytes": ByteTokenizer, "builtin:words": WordTokenizer}


class LlamaTokenizer:
    """Llama-2's SentencePiece tokenizer (the tokenizer.model that OpenVLA checkpoints ship)."""

    def __init__(self, model_path: str):
        if not os.path.isfile(model_path):
            raise FileNotFoundError(
                f"no SentencePiece model at {model_path!r}: pass the tokenizer.model file that comes "
                f"with the checkpoint (OpenVLA's Hugging Face folder has one), or None for the "
                f"built-in byte tokenizer"
            )
        import sentencepiece as spm

        self.sp = spm.SentencePieceProcessor(model_file=model_path)
        self.model_path = model_path
        self.bos_id = self.sp.bos_id()
        self.eos_id = self.sp.eos_id()
        pad = self.sp.pad_id()
        self.pad_id = pad if pad >= 0 else 0  # Llama-2 has no pad token; HF pads with 0 (<unk>) too.
        self.num_ids = int(self.sp.get_piece_size())
        # 29871 in Llama-2; found by piece so that small test models behave the same way.
        sid = self.sp.piece_to_id("\u2581")
        self.space_marker_id = sid if sid != self.sp.unk_id() else None

    def encode(self, text: str) -> list[int]:
        return list(self.sp.encode(text))

    def decode(self, ids: Sequence[int]) -> str:
        return self.sp.decode([int(i) for i in ids])


def get_tokenizer(path: str | None) -> Tokenizer:
    """The tokenizer a model config names: None or "builtin:bytes" (ByteTokenizer), "builtin:words"
    (WordTokenizer), else a SentencePiece tokenizer.model file or a folder holding one."""
    if path is None:
        return ByteTokenizer()
    if path in BUILTIN:
        return BUILTIN[path]()
    if path.startswith("builtin:"):
        raise ValueError(f"unknown built-in tokenizer {path!r}; use one of {sorted(BUILTIN)}, or the "
                         f"path of a SentencePiece tokenizer.model")
    return LlamaTokenizer(model_file(path))


def model_file(path: str) -> str:
    """A SentencePiece tokenizer path as configs give it: the file, or a folder holding tokenizer.model."""
    return os.path.join(path, "tokenizer.model") if os.path.isdir(path) else path


def is_builtin(path: str | None) -> bool:
    """Whether a model config's `tokenizer` is one that needs no file (None or a BUILTIN name)."""
    return path is None or path in BUILTIN


def check_fits(tokenizer: Tokenizer, first_bin_id: int, what: str = "the model") -> None:
    """Raises if the tokenizer's ids reach into the action bins (the last 256 ids of the vocab)."""
    n = int(getattr(tokenizer, "num_ids", 0))
    if n > first_bin_id:
        raise ValueError(
            f"{type(tokenizer).__name__} emits ids up to {n - 1} but {what}'s action bins start at id "
            f"{first_bin_id}: set the model's vocab_size to at least {n + 256} (padded_vocab_size at "
            f"least as large), or use a tokenizer with fewer ids")


def prompt_template(prompt: str) -> str:
    if prompt not in PROMPTS:
        raise ValueError(f"unknown prompt layout {prompt!r}; use one of {sorted(PROMPTS)}")
    return PROMPTS[prompt]


def prompt_text(instruction: str, prompt: str = "openvla") -> str:
    return prompt_template(prompt).format(instruction=instruction.strip().lower())


def prompt_ids(tokenizer: Tokenizer, instruction: str, prompt: str = "openvla") -> list[int]:
    """[BOS] + prompt (+ the space marker, as OpenVLA appends it when the tokenizer did not emit it)."""
    ids = [tokenizer.bos_id] + tokenizer.encode(prompt_text(instruction, prompt))
    if tokenizer.space_marker_id is not None and ids[-1] != tokenizer.space_marker_id:
        ids.append(tokenizer.space_marker_id)
    return ids


def build_tokens(
    tokenizer: Tokenizer,
    instructions: Sequence[str],
    num_action_tokens: int,
    max_len: int,
    action_ids: np.ndarray | None = None,
    prompt: str = "openvla",
):
    """Token layout of a batch (`prompt`: a name of PROMPTS, the model config's `prompt`).

    Returns (tokens "B L" int32, token_mask "B L" bool, action_start "B" int32) with L = max_len.
    The action slots hold `action_ids` ("B num_action_tokens", e.g. the training targets, only for
    inspection: the model zeroes their embeddings) or the pad id.
    """
    if isinstance(instructions, str):
        raise TypeError("instructions must be a list of strings (one per example), not a string")
    prompt_template(prompt)
    b = len(instructions)
    tokens = np.full((b, max_len), tokenizer.pad_id, dtype=np.int32)
    mask = np.zeros((b, max_len), dtype=bool)
    start = np.zeros((b,), dtype=np.int32)
    for i, text in enumerate(instructions):
        if isinstance(text, bytes):
            text = text.decode("utf-8")
        ids = prompt_ids(tokenizer, text, prompt)
        n = len(ids) + num_action_tokens + 1
        if n > max_len:
            raise ValueError(
                f"instruction {text!r} needs {n} tokens (prompt {len(ids)} + {num_action_tokens} "
                f"action slots + </s>) but the model's text length is max_len={max_len}: raise the "
                f"model config's max_tokens or shorten the instruction"
            )
        tokens[i, : len(ids)] = ids
        slots = slice(len(ids), len(ids) + num_action_tokens)
        if action_ids is not None:
            tokens[i, slots] = np.asarray(action_ids[i]).reshape(-1)
        tokens[i, len(ids) + num_action_tokens] = tokenizer.eos_id
        mask[i, :n] = True
        start[i] = len(ids)
    return tokens, mask, start
