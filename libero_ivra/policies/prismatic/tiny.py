"""What the tiny random OpenVLA and OpenVLA-OFT checkpoints share: the released ``config.json``
at tiny widths, the weight scales that keep a random model informative, the support files
(generation and preprocessor configs) and a character-level Llama-2 style tokenizer.

The tiny widths keep the real architecture's 32 LLM layers (so the paper's IVRA layer 20
exists) and vocab 32064 (so the token maths is the real one), with hidden size 64 and
three-block ViTs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import torch
from tokenizers import Tokenizer, decoders, models, normalizers, processors
from torch import nn
from transformers import PreTrainedTokenizerFast

from libero_ivra.policies.prismatic.config import DINOSIGLIP_TIMM_IDS, FUSED_ARCH_SPECIFIER, OpenVLAConfig

Model = TypeVar("Model", bound=nn.Module)

TINY_TIMM_OVERRIDES = {
    DINOSIGLIP_TIMM_IDS[0]: {"embed_dim": 32, "depth": 3, "num_heads": 2},
    DINOSIGLIP_TIMM_IDS[1]: {"embed_dim": 32, "depth": 3, "num_heads": 2},
}
#: Fields the official save_pretrained writes into text_config (4.40.1 defaults omitted).
TINY_TEXT_CONFIG = {
    "hidden_size": 64,
    "intermediate_size": 128,
    "model_type": "llama",
    "num_attention_heads": 2,
    "num_hidden_layers": 32,
    "num_key_value_heads": 2,
    "pad_token_id": 32000,
    "torch_dtype": "float32",
    "vocab_size": 32064,
}
#: Placeholder action statistics (the released libero_spatial ones).
TINY_ACTION_STATS = {
    "q01": [-0.74547, -0.66161, -0.9375, -0.10714, -0.20679, -0.18429, 0.0],
    "q99": [0.9375, 0.87589, 0.93214, 0.10393, 0.17679, 0.14571, 1.0],
    "mask": [True, True, True, True, True, True, False],
}
LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
#: Released preprocessor_config.json normalization: DINOv2's ImageNet statistics bf16-rounded.
_NORMALIZE = [
    {"inplace": False, "mean": [0.484375, 0.455078125, 0.40625], "std": [0.228515625, 0.2236328125, 0.224609375]},
    {"inplace": False, "mean": [0.5, 0.5, 0.5], "std": [0.5, 0.5, 0.5]},
]
_CHARS = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789.,:;?!'\"-_()/\n"


def tiny_config_dict(norm_stats: dict) -> dict:
    """A released-style ``config.json`` at the tiny widths, with ``norm_stats``."""
    return {
        "architectures": ["OpenVLAForActionPrediction"],
        "arch_specifier": FUSED_ARCH_SPECIFIER,
        "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "image_resize_strategy": "resize-naive",
        "image_sizes": [224, 224],
        "llm_backbone_id": "llama2-7b-pure",
        "llm_max_length": 2048,
        "model_type": "openvla",
        "n_action_bins": 256,
        "norm_stats": norm_stats,
        "output_projector_states": False,
        "pad_to_multiple_of": 64,
        "pad_token_id": 32000,
        "text_config": dict(TINY_TEXT_CONFIG),
        "timm_model_ids": list(DINOSIGLIP_TIMM_IDS),
        "timm_override_act_layers": [None, None],
        "timm_overrides": TINY_TIMM_OVERRIDES,
        "torch_dtype": "float32",
        "use_fused_vision_backbone": True,
        "vision_backbone_id": "dinosiglip-vit-so-224px",
    }


def initialise(model: nn.Module, generator: torch.Generator) -> None:
    """Scales that keep a random model informative: unit-variance activations, sharp LLM attention.

    Linear and convolution weights N(0, 1/fan_in) (q and k projections three times that
    scale), biases N(0, 0.02); embeddings N(0, 1); ViT position embeddings and prefix tokens
    N(0, 0.5); LayerScale 0.1; norms keep their unit weights.
    """

    def normal(t: torch.Tensor, std: float) -> None:
        t.copy_(torch.randn(t.shape, generator=generator) * std)

    with torch.no_grad():
        for name, module in model.named_modules():
            if isinstance(module, (nn.Linear, nn.Conv2d)):
                fan_in = module.weight[0].numel()
                gain = 3.0 if name.endswith(("q_proj", "k_proj")) else 1.0
                normal(module.weight, gain / math.sqrt(fan_in))
                if module.bias is not None:
                    normal(module.bias, 0.02)
            elif isinstance(module, nn.Embedding):
                normal(module.weight, 1.0)
        for name, param in model.named_parameters():
            if name.endswith(("pos_embed", "cls_token", "reg_token", "latent")):
                normal(param, 0.5)
            elif name.endswith("gamma"):
                param.fill_(0.1)


def random_tiny(build: Callable[[OpenVLAConfig], Model], config: dict, seed: int) -> tuple[Model, torch.Generator]:
    """``build(config)`` under ``seed`` (the global RNG left as it was), then ``initialise``d from a
    generator seeded alike; the generator is returned for any further draws."""
    generator = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = build(OpenVLAConfig.from_dict(config))
    initialise(model, generator)
    return model, generator


def tiny_tokenizer() -> PreTrainedTokenizerFast:
    """Character-level, Llama-2 style: "▁" marks spaces and the start, ``<s>`` (id 1) is prepended."""
    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2, "\u2581": 3}
    vocab.update({c: i + 4 for i, c in enumerate(_CHARS)})
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token="<unk>", fuse_unk=True))
    tok.normalizer = normalizers.Sequence([normalizers.Prepend("\u2581"), normalizers.Replace(" ", "\u2581")])
    tok.decoder = decoders.Sequence([decoders.Replace("\u2581", " "), decoders.Fuse(), decoders.Strip(" ", 1, 0)])
    tok.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[("<s>", 1)])
    return PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<s>", eos_token="</s>", unk_token="<unk>")


def write_support_files(out: Path, config: dict, dataset_statistics: dict) -> None:
    """``config.json``, ``dataset_statistics.json``, the generation and preprocessor configs and the tokenizer."""
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    (out / "dataset_statistics.json").write_text(json.dumps(dataset_statistics, indent=2) + "\n")
    generation = {"bos_token_id": 1, "eos_token_id": 2, "pad_token_id": 32000}
    (out / "generation_config.json").write_text(json.dumps(generation, indent=2) + "\n")
    preprocessor = {
        "image_processor_type": "PrismaticImageProcessor",
        "image_resize_strategy": "resize-naive",
        "input_sizes": [[3, 224, 224], [3, 224, 224]],
        "interpolations": ["bicubic", "bicubic"],
        "means": [[0.485, 0.456, 0.406], [0.5, 0.5, 0.5]],
        "stds": [[0.229, 0.224, 0.225], [0.5, 0.5, 0.5]],
        "tvf_normalize_params": _NORMALIZE,
        "tvf_do_letterbox": False,
        "use_fused_vision_backbone": True,
    }
    (out / "preprocessor_config.json").write_text(json.dumps(preprocessor, indent=2) + "\n")
    tiny_tokenizer().save_pretrained(str(out))
