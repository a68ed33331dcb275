"""Tiny random π0.5 checkpoints in LeRobot's layout (``make-tiny pi05``), for tests and demos.

The folder holds what ``PI05Policy.save_pretrained`` and the processor pipelines write
(``config.json``, ``model.safetensors`` under LeRobot's names with the tied embedding left out,
``policy_{pre,post}processor.json`` and their normaliser statistics), plus ``libero_ivra_shape.json``
(the tiny sizes; the variant names in ``config.json`` stay LeRobot's) and a word-level
``tokenizer.json`` in PaliGemma's special-token layout, which stands in for the gated PaliGemma
tokenizer. The VLM and expert have 10 layers so that the preset's IVRA layer (9) exists; heads
and widths are small so that a chunk takes well under a second on a CPU.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import save_file
from tokenizers import Regex, Tokenizer, models, pre_tokenizers

from libero_ivra.policies.pi05.config import CONFIG_FILE, SHAPE_FILE, GemmaShape, Pi05Shape, SiglipShape, read_config
from libero_ivra.policies.pi05.loading import TIED_KEY, WEIGHTS
from libero_ivra.policies.pi05.modeling import PI05Model, tie_embeddings

TINY_SHAPE = Pi05Shape(
    vlm=GemmaShape(width=32, depth=10, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16),
    expert=GemmaShape(width=16, depth=10, mlp_dim=32, num_heads=2, num_kv_heads=1, head_dim=16),
    vision=SiglipShape(hidden=16, layers=1, heads=2, mlp=32, patch=14, image=224),
    vocab=0,  # the tokenizer's size, set below
)
_SPECIALS = ["<pad>", "<eos>", "<bos>", "<unk>"]  # PaliGemma's ids 0..3
_PIECES = r"[A-Za-z]+|\d|\s|[^\w\s]"
_WORDS = ("Task State Action pick up the black bowl between plate and ramekin place it on next to put open "
          "middle drawer of cabinet turn stove moka pot both alphabet soup tomato sauce in basket push front "
          "cream cheese wine bottle top rack").split()
_STATS = {  # 8-D state, 7-D action; MEAN_STD (LeRobot also stores min/max/q01/q99)
    "observation.state": ([0.0, 0.0, 1.0, 3.0, 0.0, 0.0, 0.03, -0.03], [0.1, 0.25, 0.25, 0.3, 0.5, 0.3, 0.01, 0.01]),
    "action": ([0.06, 0.09, -0.1, 0.0, 0.0, 0.0, -0.05], [0.3, 0.35, 0.4, 0.04, 0.06, 0.08, 0.99]),
}
_NORM_MAP = {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"}


def make_tokenizer() -> Tokenizer:
    vocab = {t: i for i, t in enumerate(_SPECIALS)}
    for piece in [*_WORDS, *"0123456789", " ", "\n", *",;:-.'"]:
        vocab.setdefault(piece, len(vocab))
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Split(Regex(_PIECES), behavior="isolated")
    return tok


def _features() -> dict:
    return {
        "observation.images.image": {"type": "VISUAL", "shape": [3, 256, 256]},
        "observation.images.image2": {"type": "VISUAL", "shape": [3, 256, 256]},
        "observation.state": {"type": "STATE", "shape": [8]},
        "observation.images.empty_camera_0": {"type": "VISUAL", "shape": [3, 224, 224]},
    }


def _config() -> dict:
    return {
        "type": "pi05", "n_obs_steps": 1, "input_features": _features(),
        "output_features": {"action": {"type": "ACTION", "shape": [7]}},
        "device": "cpu", "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m", "dtype": "float32",
        "chunk_size": 50, "n_action_steps": 50, "max_state_dim": 32, "max_action_dim": 32, "num_inference_steps": 10,
        "min_period": 0.004, "max_period": 4.0, "image_resolution": [224, 224], "empty_cameras": 1,
        "tokenizer_max_length": 200, "normalization_mapping": _NORM_MAP,
    }


def _stats_tensors() -> dict[str, torch.Tensor]:
    out = {}
    for key, (mean, std) in _STATS.items():
        m, s = torch.tensor(mean), torch.tensor(std)
        out.update({f"{key}.mean": m, f"{key}.std": s, f"{key}.min": m - 3 * s, f"{key}.max": m + 3 * s,
                    f"{key}.q01": m - 2.3 * s, f"{key}.q99": m + 2.3 * s})
    return out


def _pipelines(folder: Path) -> None:
    features = {**_features(), "action": {"type": "ACTION", "shape": [7]}}
    norm = {"eps": 1e-8, "features": features, "norm_map": _NORM_MAP}
    pre_state = "policy_preprocessor_step_2_normalizer_processor.safetensors"
    post_state = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"
    pre = {"name": "policy_preprocessor", "steps": [
        {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
        {"registry_name": "to_batch_processor", "config": {}},
        {"registry_name": "normalizer_processor", "config": norm, "state_file": pre_state},
        {"registry_name": "pi05_prepare_state_tokenizer_processor_step", "config": {}},
        {"registry_name": "tokenizer_processor", "config": {
            "max_length": 200, "task_key": "task", "padding_side": "right", "padding": "max_length",
            "truncation": True, "tokenizer_name": "google/paligemma-3b-pt-224"}},
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}},
    ]}
    post = {"name": "policy_postprocessor", "steps": [
        {"registry_name": "unnormalizer_processor", "config": {**norm, "features": {"action": features["action"]}},
         "state_file": post_state},
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}},
    ]}
    (folder / "policy_preprocessor.json").write_text(json.dumps(pre, indent=2))
    (folder / "policy_postprocessor.json").write_text(json.dumps(post, indent=2))
    save_file(_stats_tensors(), str(folder / pre_state))
    save_file(_stats_tensors(), str(folder / post_state))


@torch.no_grad()
def _randomize(model: PI05Model, gen: torch.Generator) -> None:
    """Non-degenerate weights: linear N(0, 1/fan_in), biases and norm weights small, SigLIP norms near 1."""
    for name, param in model.named_parameters():
        if name.endswith("layernorm.weight") or name.endswith("layer_norm1.weight") or name.endswith("layer_norm2.weight"):
            if "vision_tower" in name:
                param.copy_(1 + 0.1 * torch.randn(param.shape, generator=gen))
                continue
        if param.dim() >= 2:
            fan_in = param[0].numel()
            scale = 0.5 if ".dense." in name else 1.0
            param.copy_(scale * torch.randn(param.shape, generator=gen) / fan_in ** 0.5)
        else:
            param.copy_(0.05 * torch.randn(param.shape, generator=gen))


def make_tiny_checkpoint(directory: str | Path, seed: int = 0) -> Path:
    """Write a tiny random π0.5 checkpoint to ``directory``; returns the folder."""
    import dataclasses

    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    tokenizer = make_tokenizer()
    tokenizer.save(str(folder / "tokenizer.json"))
    shape = dataclasses.replace(TINY_SHAPE, vocab=tokenizer.get_vocab_size())
    (folder / SHAPE_FILE).write_text(shape.to_json())
    (folder / CONFIG_FILE).write_text(json.dumps(_config(), indent=4))
    _pipelines(folder)
    model = PI05Model(read_config(folder))
    tie_embeddings(model)
    _randomize(model, torch.Generator().manual_seed(seed))
    tensors = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items() if k != TIED_KEY}
    save_file(tensors, str(folder / WEIGHTS), metadata={TIED_KEY: "model.paligemma_with_expert.paligemma.lm_head.weight"})
    return folder
