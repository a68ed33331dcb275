"""A tiny random X-VLA checkpoint in LeRobot's layout, for plumbing tests and demos.

Everything ``lerobot-train`` leaves in a folder (``config.json`` of type ``xvla`` with the whole
Florence-2 architecture in its remote-code spelling under ``florence_config``, ``model.safetensors``
under LeRobot's names with the unused LM bias, both processor pipelines with the LIBERO domain 3)
plus the stand-in tokenizer folder ``bart_tiny/`` that ``tokenizer_name`` names (a BART-layout BPE
trained on LIBERO words). Real structure at tiny widths: 256-pixel views (an 8 x 8 DaViT grid, 65
tokens per view), the 12 BART encoder layers of Florence-2-large, so the preset's IVRA layer exists.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch
from safetensors.torch import save_file

from libero_ivra.policies.florence2 import tiny as florence2_tiny
from libero_ivra.policies.florence2.tiny import LIBERO_TEXTS, TINY_TEXT, TINY_VISION
from libero_ivra.policies.xvla import keymap
from libero_ivra.policies.xvla.config import xvla_config
from libero_ivra.policies.xvla.modeling import XVLA, DomainAwareLinear

TOKENIZER = "bart_tiny"
LIBERO_DOMAIN = 3
_IDENTITY = {"VISUAL": "IDENTITY", "STATE": "IDENTITY", "ACTION": "IDENTITY"}
_VISUAL = {"type": "VISUAL", "shape": [3, 256, 256]}
_FEATURES = {"observation.images.image": _VISUAL, "observation.images.image2": _VISUAL,
             "observation.state": {"type": "STATE", "shape": [20]}}


def _florence_config(vocab_size: int) -> dict:
    """TINY_VISION / TINY_TEXT in the remote-code spelling LeRobot's config.json carries."""
    v = TINY_VISION
    vision = {"model_type": "davit", "drop_path_rate": 0.1, "patch_size": v["patch_size"], "patch_stride": v["patch_stride"],
              "patch_padding": v["patch_padding"], "patch_prenorm": v["patch_prenorm"], "dim_embed": v["embed_dim"],
              "num_heads": v["num_heads"], "num_groups": v["num_groups"], "depths": v["depths"],
              "window_size": v["window_size"], "projection_dim": v["projection_dim"],
              "visual_temporal_embedding": {"type": "COSINE", "max_temporal_embeddings": v["max_temporal_embeddings"]},
              "image_pos_embed": {"type": "learned_abs_2d", "max_pos_embeddings": v["max_position_embeddings"]},
              "image_feature_source": ["spatial_avg_pool", "temporal_avg_pool"]}
    text = {**TINY_TEXT, "vocab_size": vocab_size, "max_position_embeddings": 160, "decoder_layers": 1,
            "pad_token_id": 1, "bos_token_id": 0, "eos_token_id": 2, "is_encoder_decoder": True}
    return {"vocab_size": vocab_size, "projection_dim": v["projection_dim"], "vision_config": vision, "text_config": text}


def _policy_config(vocab_size: int) -> dict:
    return {
        "type": "xvla", "n_obs_steps": 1, "input_features": _FEATURES,
        "output_features": {"action": {"type": "ACTION", "shape": [20]}}, "device": "cpu", "use_amp": False,
        "chunk_size": 12, "n_action_steps": 6, "dtype": "float32", "normalization_mapping": _IDENTITY,
        "florence_config": _florence_config(vocab_size), "tokenizer_name": TOKENIZER, "tokenizer_max_length": 64,
        "tokenizer_padding_side": "right", "pad_language_to": "max_length", "hidden_size": 48, "depth": 2,
        "num_heads": 4, "mlp_ratio": 2.0, "num_domains": 5, "len_soft_prompts": 8, "dim_time": 16, "max_len_seq": 256,
        "use_hetero_proj": False, "action_mode": "ee6d", "num_denoising_steps": 10, "use_proprio": True,
        "max_state_dim": 32, "max_action_dim": 20, "domain_feature_key": None, "resize_imgs_with_padding": None,
        "num_image_views": 2, "empty_cameras": 0,
    }


def _pipelines() -> tuple[dict, dict]:
    features = {**_FEATURES, "action": {"type": "ACTION", "shape": [20]}}
    norm = {"eps": 1e-8, "features": features, "norm_map": _IDENTITY}
    pre = {"name": "policy_preprocessor", "steps": [
        {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
        {"registry_name": "to_batch_processor", "config": {}},
        {"registry_name": "tokenizer_processor", "config": {"max_length": 64, "task_key": "task", "padding_side": "right",
                                                             "padding": "max_length", "truncation": True,
                                                             "tokenizer_name": TOKENIZER}},
        {"registry_name": "xvla_add_domain_id", "config": {"domain_id": LIBERO_DOMAIN}},
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}},
        {"registry_name": "normalizer_processor", "config": norm}]}
    post = {"name": "policy_postprocessor", "steps": [
        {"registry_name": "unnormalizer_processor", "config": {**norm, "features": {"action": features["action"]}}},
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}}]}
    return pre, post


def _write_tokenizer(folder: Path) -> int:
    folder.mkdir(parents=True, exist_ok=True)
    tok = florence2_tiny.make_tokenizer(LIBERO_TEXTS)
    tok.save(str(folder / "tokenizer.json"))
    (folder / "tokenizer_config.json").write_text(json.dumps({
        "tokenizer_class": "BartTokenizer", "bos_token": "<s>", "eos_token": "</s>", "cls_token": "<s>",
        "sep_token": "</s>", "pad_token": "<pad>", "unk_token": "<unk>", "mask_token": "<mask>",
        "add_prefix_space": False, "model_max_length": 1024}, indent=2))
    return tok.get_vocab_size()


def _randomize(model: XVLA, gen: torch.Generator) -> None:
    """Florence-2's stand-in weights (florence2/tiny.py), then X-VLA's own tables at scales that keep
    every path alive: domain-aware weights N(0, 1/sqrt(in)), soft prompts N(0, 1), pos_emb N(0, 0.5)."""
    florence2_tiny.randomize(model, gen)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, DomainAwareLinear):
                module.fc.weight.copy_(torch.randn(module.fc.weight.shape, generator=gen) / math.sqrt(module.input_size))
                module.bias.weight.copy_(torch.randn(module.bias.weight.shape, generator=gen) * 0.05)
        tf = model.transformer
        tf.soft_prompt_hub.weight.copy_(torch.randn(tf.soft_prompt_hub.weight.shape, generator=gen))
        tf.pos_emb.copy_(torch.randn(tf.pos_emb.shape, generator=gen) * 0.5)


def make_tiny_checkpoint(directory: str | Path, seed: int = 0) -> Path:
    """Write a tiny random X-VLA checkpoint to ``directory``; returns the folder."""
    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    vocab = _write_tokenizer(folder / TOKENIZER)
    raw = _policy_config(vocab)
    model = XVLA(xvla_config(raw, "tiny X-VLA"))
    _randomize(model, torch.Generator().manual_seed(seed))
    tensors = keymap.to_lerobot(model.state_dict())
    tensors["model.vlm.language_model.final_logits_bias"] = torch.zeros(1, vocab)  # left by the deleted lm_head
    save_file({k: v.detach().clone().contiguous() for k, v in tensors.items()}, str(folder / "model.safetensors"))
    (folder / "config.json").write_text(json.dumps(raw, indent=2), encoding="utf-8")
    pre, post = _pipelines()
    (folder / "policy_preprocessor.json").write_text(json.dumps(pre, indent=2), encoding="utf-8")
    (folder / "policy_postprocessor.json").write_text(json.dumps(post, indent=2), encoding="utf-8")
    return folder
