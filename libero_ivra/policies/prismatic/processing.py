"""The Prismatic processor of OpenVLA and OpenVLA-OFT: prompt, tokenizer and per-backbone image
normalization.

Mirrors openvla/openvla ``prismatic/extern/hf/processing_prismatic.py``
(``PrismaticImageProcessor``, ``PrismaticProcessor``; moojink/openvla-oft ships the same file)
and the LIBERO prompt of ``experiments/robot/openvla_utils.py::get_vla_action`` (the same in
both repositories).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from transformers import AutoTokenizer, LlamaConfig, PreTrainedTokenizerBase

from libero_ivra.errors import UserError

PROMPT = "In: What action should the robot take to {instruction}?\nOut:"
#: The SentencePiece piece the reference appends after the prompt (29871 in Llama-2).
EMPTY_PIECE = "\u2581"
#: ImageNet (DINOv2) then SigLIP statistics: the reference defaults when no preprocessor_config.json.
DEFAULT_MEANS = ((0.485, 0.456, 0.406), (0.5, 0.5, 0.5))
DEFAULT_STDS = ((0.229, 0.224, 0.225), (0.5, 0.5, 0.5))
_TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "tokenizer.model")


def prompt_for(instruction: str) -> str:
    """``In: What action should the robot take to {instruction.lower()}?\\nOut:``."""
    return PROMPT.format(instruction=instruction.lower())


def has_tokenizer(folder: Path) -> bool:
    return any((folder / name).is_file() for name in _TOKENIZER_FILES)


def load_tokenizer(folder: Path) -> PreTrainedTokenizerBase:
    """The checkpoint's own tokenizer (transformers ``AutoTokenizer``).

    A Llama config is passed so that ``AutoTokenizer`` does not parse the OpenVLA
    ``config.json``; the class comes from ``tokenizer_config.json`` (Llama when it names none).
    """
    if not has_tokenizer(folder):
        raise UserError(f"checkpoint {folder} has no tokenizer (tokenizer.json / tokenizer_config.json)")
    try:
        return AutoTokenizer.from_pretrained(str(folder), config=LlamaConfig())
    except (OSError, ValueError) as e:
        raise UserError(f"could not load the tokenizer of {folder}: {str(e).splitlines()[0]}") from None


def empty_token_id(tokenizer: PreTrainedTokenizerBase) -> int:
    """Id of the "▁" piece (29871 for the Llama-2 tokenizer)."""
    token_id = tokenizer.convert_tokens_to_ids(EMPTY_PIECE)
    if token_id is None or token_id == tokenizer.unk_token_id:
        raise UserError(f"the checkpoint tokenizer has no {EMPTY_PIECE!r} token")
    return int(token_id)


@dataclass(frozen=True)
class ImageProcessor:
    """Per backbone: bicubic resize to its input size, scale to [0, 1], normalize; stack to 6 channels.

    The released ``preprocessor_config.json`` stores ``tvf_normalize_params`` whose DINOv2 mean
    and std are bf16-rounded (it was written under a bf16 default dtype); the reference applies
    those stored values, so they are read from the file rather than recomputed.
    """

    sizes: tuple[int, int] = (224, 224)
    means: tuple[tuple[float, ...], ...] = DEFAULT_MEANS
    stds: tuple[tuple[float, ...], ...] = DEFAULT_STDS

    @classmethod
    def from_pretrained(cls, folder: Path) -> "ImageProcessor":
        path = folder / "preprocessor_config.json"
        if not path.is_file():
            return cls()
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise UserError(f"{path} is not valid JSON: {e}") from None
        if d.get("image_resize_strategy", "resize-naive") != "resize-naive" or d.get("tvf_do_letterbox", False):
            raise UserError(f"{path}: only the resize-naive image strategy (OpenVLA) is supported")
        if any(i != "bicubic" for i in d.get("interpolations", ["bicubic", "bicubic"])):
            raise UserError(f"{path}: only bicubic interpolation (OpenVLA) is supported")
        sizes = tuple(int(s[-1]) for s in d.get("input_sizes", [[3, 224, 224]] * 2))
        if "tvf_normalize_params" in d:
            means = tuple(tuple(p["mean"]) for p in d["tvf_normalize_params"])
            stds = tuple(tuple(p["std"]) for p in d["tvf_normalize_params"])
        else:
            means = tuple(tuple(m) for m in d.get("means", DEFAULT_MEANS))
            stds = tuple(tuple(s) for s in d.get("stds", DEFAULT_STDS))
        if not len(sizes) == len(means) == len(stds) == 2:
            raise UserError(f"{path}: expected settings for two vision backbones")
        return cls(sizes=sizes, means=means, stds=stds)  # type: ignore[arg-type]

    def _one(self, image: Image.Image) -> torch.Tensor:
        planes = []
        for size, mean, std in zip(self.sizes, self.means, self.stds):
            # TVF.resize on a PIL image is PIL's own bicubic resize (a copy when the size already fits).
            resized = image.resize((size, size), Image.BICUBIC)
            x = torch.from_numpy(np.asarray(resized, dtype=np.uint8).copy()).permute(2, 0, 1)
            x = x.to(torch.float32).div(255)  # TVF.to_tensor
            m = torch.as_tensor(mean, dtype=torch.float32)[:, None, None]
            s = torch.as_tensor(std, dtype=torch.float32)[:, None, None]
            planes.append(x.sub(m).div(s))  # TVF.normalize
        return torch.cat(planes, dim=0)

    def __call__(self, images: Sequence[np.ndarray | Image.Image]) -> torch.Tensor:
        """``[B, 6, 224, 224]`` float32 pixel values from RGB uint8 images (or PIL images)."""
        pil = [im.convert("RGB") if isinstance(im, Image.Image) else Image.fromarray(np.asarray(im, np.uint8)) for im in images]
        return torch.stack([self._one(im) for im in pil])


class PrismaticProcessor:
    """Prompts -> id sequences (BOS first, empty token last) and images -> pixel values."""

    def __init__(self, tokenizer: PreTrainedTokenizerBase, image_processor: ImageProcessor) -> None:
        self.tokenizer = tokenizer
        self.image_processor = image_processor
        self.empty_token_id = empty_token_id(tokenizer)

    @classmethod
    def from_pretrained(cls, folder: str | Path) -> "PrismaticProcessor":
        folder = Path(folder)
        return cls(load_tokenizer(folder), ImageProcessor.from_pretrained(folder))

    def input_ids(self, instructions: Sequence[str]) -> list[torch.Tensor]:
        """One 1-D id tensor per instruction: BOS, the tokenized prompt, then "▁" unless already last."""
        out = []
        for instruction in instructions:
            ids = self.tokenizer(prompt_for(instruction), add_special_tokens=True)["input_ids"]
            if ids[-1] != self.empty_token_id:
                ids = ids + [self.empty_token_id]
            out.append(torch.tensor(ids, dtype=torch.long))
        return out

    def pixel_values(self, images: Sequence[np.ndarray | Image.Image]) -> torch.Tensor:
        return self.image_processor(images)
