"""What tiny FLOWER and X-VLA checkpoints share: Florence-2-large's layout at tiny widths and a
byte-level BPE tokenizer in the BART layout (specials ``<s>`` 0, ``<pad>`` 1, ``</s>`` 2, ``<unk>`` 3,
``<mask>`` 4; every text wrapped as ``<s> ... </s>``), trained on the texts the model will read."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
from torch import nn

from libero_ivra.policies.florence2.sizes import FLORENCE2_LARGE_TEXT, FLORENCE2_LARGE_VISION

# Florence-2-large's layout at tiny widths (every structural setting kept, the 12 encoder layers too).
TINY_VISION = {
    **FLORENCE2_LARGE_VISION,
    "embed_dim": [16, 32, 48, 64],
    "num_heads": [1, 2, 3, 4],
    "num_groups": [1, 2, 3, 4],
    "depths": [1, 1, 1, 1],
    "projection_dim": 32,
}
TINY_TEXT = {**FLORENCE2_LARGE_TEXT, "d_model": 32, "encoder_attention_heads": 2, "encoder_ffn_dim": 64}

#: A few LIBERO instructions: the tokenizer's training texts and the strings tiny-model tests read.
LIBERO_TEXTS = (
    "open the middle drawer of the cabinet",
    "put the bowl on the plate",
    "pick up the black bowl next to the ramekin and place it on the plate",
    "turn on the stove and put the moka pot on it",
    "put both the alphabet soup and the tomato sauce in the basket",
    "push the plate to the front of the stove",
    "put the cream cheese in the bowl",
    "put the wine bottle on top of the cabinet",
)
SPECIALS = ("<s>", "<pad>", "</s>", "<unk>", "<mask>")


def make_tokenizer(texts: Sequence[str], vocab_size: int = 360) -> Tokenizer:
    """A byte-level BPE in the BART layout trained on ``texts``."""
    tok = Tokenizer(models.BPE(unk_token=None))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(SPECIALS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(list(texts), trainer=trainer)
    tok.post_processor = processors.RobertaProcessing(("</s>", 2), ("<s>", 0), add_prefix_space=False)
    return tok


def randomize(model: nn.Module, gen: torch.Generator) -> None:
    """Stand-in "pretrained" weights: norms near 1, matrices at 1/sqrt(fan_in), embeddings N(0, 0.5)."""

    def normal(p: torch.Tensor, std: float, mean: float = 0.0) -> None:
        p.copy_(torch.randn(p.shape, generator=gen) * std + mean)

    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, (nn.LayerNorm, nn.RMSNorm)):
                normal(module.weight, 0.1, 1.0)
                if getattr(module, "bias", None) is not None:
                    normal(module.bias, 0.05)
            elif isinstance(module, (nn.Linear, nn.Conv2d)):
                fan_in = module.weight[0].numel()
                normal(module.weight, 1.0 / math.sqrt(fan_in))
                if module.bias is not None:
                    normal(module.bias, 0.05)
            elif isinstance(module, nn.Embedding):
                normal(module.weight, 0.5)
