"""The PaliGemma tokenizer of π0.5's prompts: BOS first, right padding to 200 (``processor_pi05.py:144-149``).

LeRobot loads ``google/paligemma-3b-pt-224`` with ``AutoTokenizer`` (a Gemma fast tokenizer that adds
BOS and no EOS) and calls it with ``padding="max_length"``, ``max_length=200``, ``truncation=True``.
The same ``tokenizer.json`` is read here with the ``tokenizers`` library, BOS is put first and the
ids are padded with ``<pad>`` on the right; the mask is True on BOS and the prompt's tokens.
A ``tokenizer.json`` next to the checkpoint's weights wins (tiny checkpoints); else the hub
repo, which is gated: a missing licence or token is one line naming the fix.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tokenizers import Tokenizer

from libero_ivra.errors import UserError
from libero_ivra import hub

TOKENIZER_REPO = "google/paligemma-3b-pt-224"
TOKENIZER_FILE = "tokenizer.json"
HOW_TO_GET = (f"accept the PaliGemma licence at https://huggingface.co/{TOKENIZER_REPO} and log in "
              "(`hf auth login`, or set HF_TOKEN), or put its tokenizer.json next to the checkpoint")


class PromptTokenizer:
    def __init__(self, tokenizer: Tokenizer, max_length: int = 200):
        self.tokenizer = tokenizer
        self.max_length = max_length
        vocab = tokenizer.get_vocab()
        missing = [t for t in ("<bos>", "<pad>") if t not in vocab]
        if missing:
            raise UserError(f"the π0.5 tokenizer lacks {', '.join(missing)}; it is not PaliGemma's")
        self.bos_id = vocab["<bos>"]
        self.pad_id = vocab["<pad>"]

    def __call__(self, prompts: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """Token ids ``[B, max_length]`` int64 and mask ``[B, max_length]`` bool."""
        ids = np.full((len(prompts), self.max_length), self.pad_id, dtype=np.int64)
        mask = np.zeros((len(prompts), self.max_length), dtype=bool)
        for row, prompt in enumerate(prompts):
            tokens = [self.bos_id, *self.tokenizer.encode(prompt, add_special_tokens=False).ids][: self.max_length]
            ids[row, : len(tokens)] = tokens
            mask[row, : len(tokens)] = True
        return ids, mask


def tokenizer_source(folder: Path) -> hub.Checkpoint | None:
    """The PaliGemma repo's snapshot the tokenizer comes from; None when it lies beside the weights."""
    if (Path(folder) / TOKENIZER_FILE).is_file():
        return None
    try:
        return hub.resolve(TOKENIZER_REPO, [TOKENIZER_FILE], "PaliGemma tokenizer")
    except UserError as error:
        raise UserError(f"π0.5 needs the gated PaliGemma tokenizer ({TOKENIZER_REPO}): {HOW_TO_GET} ({error})") from None


def tokenizer_path(folder: Path) -> Path:
    source = tokenizer_source(folder)
    path = Path(folder) / TOKENIZER_FILE if source is None else source.folder / TOKENIZER_FILE
    if not path.is_file():
        raise UserError(f"π0.5 needs {TOKENIZER_REPO}/{TOKENIZER_FILE}, which the cache lacks: {HOW_TO_GET}")
    return path


def load_tokenizer(folder: Path, max_length: int = 200) -> PromptTokenizer:
    path = tokenizer_path(folder)
    try:
        return PromptTokenizer(Tokenizer.from_file(str(path)), max_length)
    except Exception as error:  # tokenizers raises a bare Exception on a malformed file
        if isinstance(error, UserError):
            raise
        raise UserError(f"π0.5 tokenizer {path} is unreadable: {error}") from None
