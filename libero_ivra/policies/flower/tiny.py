"""Tiny random FLOWER checkpoints in the released layout, for tests and smoke runs.

The folder looks like a released one (``model.safetensors`` with the key names of the released
files, or another naming of keymap.py; a Hydra ``config.yaml``; the first flow block's RoPE
tables of wavelength 1000, as the blocks taken from pretraining carry) plus what released
repos leave to microsoft/Florence-2-large: a
``florence2_config.json`` with the tiny sizes and a tiny BART-layout ``tokenizer.json``. The
state dict includes the keys the loader must skip (the LM bias, the two other action types,
the action-space embedder), so the whole key map is exercised. The text encoder keeps
Florence-2-large's 12 layers, as the preset's IVRA layer -1 (the last) assumes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch
import yaml
from safetensors.torch import save_file
from tokenizers import Tokenizer
from torch import nn

from libero_ivra.policies.florence2 import tiny as florence2_tiny
from libero_ivra.policies.florence2.tiny import LIBERO_TEXTS, TINY_TEXT, TINY_VISION
from libero_ivra.policies.flower import keymap
from libero_ivra.policies.flower.config import CLIP_MEAN, CLIP_STD, PROMPT_TEMPLATE, FlowerConfig
from libero_ivra.policies.flower.flow_head import rope_tables
from libero_ivra.policies.flower.modeling import FLOWER

TINY_HEAD = {"dit_dim": 48, "n_heads": 2, "n_layers": 2}
TINY_IMAGE_SIZE = 112
MAX_POSITIONS = 256
#: The other action types of the released head (FVC ``ActionIndex``), present but unused on LIBERO.
OTHER_ACTION_TYPES = {"joint_single": 8, "bimanual_nav": 16}
#: RoPE wavelength of the flow blocks that come from pretraining (blocks 0-11 of the released 18).
PRETRAINED_ROPE_THETA = 1000.0


def make_tokenizer() -> Tokenizer:
    """The BART-layout tokenizer trained on FLOWER's prompts and their instructions."""
    return florence2_tiny.make_tokenizer([PROMPT_TEMPLATE.format(instruction=s) for s in LIBERO_TEXTS] + list(LIBERO_TEXTS))


def tiny_config(vocab_rows: int) -> FlowerConfig:
    text = dict(TINY_TEXT, vocab_size=vocab_rows, max_position_embeddings=MAX_POSITIONS, pad_token_id=1,
                bos_token_id=0, eos_token_id=2)
    return FlowerConfig(vision=dict(TINY_VISION), text=text, **TINY_HEAD)


def _unused_released_tensors(cfg: FlowerConfig, vocab_rows: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    d = cfg.dit_dim
    out = {"vlm.language_model.final_logits_bias": torch.zeros(1, vocab_rows)}
    for name, dim in OTHER_ACTION_TYPES.items():
        out[f"adaln.{name}.modCX.1.weight"] = torch.randn(9 * d, d, generator=gen) / math.sqrt(d)
        out[f"action_encoders.{name}.fc1.weight"] = torch.randn(d, dim, generator=gen) / math.sqrt(dim)
        out[f"action_encoders.{name}.fc1.bias"] = torch.zeros(d)
        out[f"action_encoders.{name}.fc2.weight"] = torch.randn(d, d, generator=gen) / math.sqrt(d)
        out[f"action_encoders.{name}.fc2.bias"] = torch.zeros(d)
        out[f"action_decoders.{name}.weight"] = torch.randn(dim, d, generator=gen) / math.sqrt(d)
        out[f"action_decoders.{name}.bias"] = torch.zeros(dim)
    out["action_space_embedder.action_embeddings"] = torch.randn(3, 256, generator=gen) * 0.5
    out["action_space_embedder.mlp.0.weight"] = torch.randn(d, 256, generator=gen) / 16.0
    out["action_space_embedder.mlp.0.bias"] = torch.zeros(d)
    out["action_space_embedder.mlp.2.weight"] = torch.randn(d, d, generator=gen) / math.sqrt(d)
    out["action_space_embedder.mlp.2.bias"] = torch.zeros(d)
    return out


def _hydra_config(cfg: FlowerConfig) -> dict:
    transform = [
        {"_target_": "torchvision.transforms.Resize", "size": TINY_IMAGE_SIZE, "antialias": True},
        {"_target_": "flower.utils.transforms.ScaleImageTensor"},
        {"_target_": "torchvision.transforms.Normalize", "mean": list(CLIP_MEAN), "std": list(CLIP_STD)},
    ]
    model = {
        "_target_": "flower.models.flower.FLOWERVLA",
        "vlm_path": "microsoft/Florence-2-large",
        "multistep": 10,
        "num_sampling_steps": cfg.sampling_steps,
        "action_dim": cfg.action_dim,
        "act_window_size": cfg.act_window_size,
        "use_second_view": True,
        "second_view_key": "image_wrist",
        "action_type_adaln": True,
        "use_causal_attention": True,
        "use_cross_attn": True,
        "use_adaln_cond": False,
        "use_readout_token": False,
        "use_proprio": False,
        "dit_dim": cfg.dit_dim,
        "n_heads": cfg.n_heads,
        "n_layers": cfg.n_layers,
        "use_rope": True,
        "use_nope": False,
        "query_seq_len": cfg.query_seq_len,
        "rope_theta": cfg.rope_theta,
        "load_pretrained": True,
        "pretrained_model_path": "model.safetensors",
    }
    return {"model": model, "datamodule": {"transforms": {"val": {"rgb_static": transform, "rgb_gripper": transform}}}}


def make_tiny_checkpoint(directory: str | Path, seed: int = 0, naming: str = "hub") -> Path:
    """Write a tiny random FLOWER checkpoint to ``directory``; returns the folder.

    naming (keymap.py): ``hub``, the spelling of the mbreuss/flower_libero_* files
    (``vlm.language_encoder.*``, ``vlm.language_shared.weight``); ``module``, FLOWERVLA's
    ``state_dict()`` names; or ``legacy`` (``mlp.c_fc1``, the encoder's copy of the embedding only).
    """
    if naming not in keymap.NAMINGS:
        raise ValueError(f"naming must be one of {keymap.NAMINGS}, got {naming!r}")
    folder = Path(directory)
    folder.mkdir(parents=True, exist_ok=True)
    tokenizer = make_tokenizer()
    vocab_rows = tokenizer.get_vocab_size() + 1  # + <Flow>, added by FLOWER's resize
    cfg = tiny_config(vocab_rows)
    gen = torch.Generator().manual_seed(seed)
    model = FLOWER(cfg)
    florence2_tiny.randomize(model, gen)  # the shared adaLN controller random too, so the global adaLN path matters
    attn = model.head.blocks[0].self_attn
    cos, sin = rope_tables(attn.head_dim, cfg.query_seq_len, PRETRAINED_ROPE_THETA)
    attn.cos.copy_(cos)
    attn.sin.copy_(sin)
    native = {k: v for k, v in model.state_dict().items() if k != "flow_embedding"}
    tensors = keymap.to_released(native, naming)
    tensors.update({keymap.spell(k, naming): v for k, v in _unused_released_tensors(cfg, vocab_rows, gen).items()})
    save_file({k: v.detach().clone().contiguous() for k, v in tensors.items()}, str(folder / "model.safetensors"))
    (folder / "config.yaml").write_text(yaml.safe_dump(_hydra_config(cfg), sort_keys=False), encoding="utf-8")
    florence = {"vision_config": TINY_VISION, "text_config": dict(TINY_TEXT, vocab_size=vocab_rows - 1,
                                                                   max_position_embeddings=MAX_POSITIONS)}
    (folder / "florence2_config.json").write_text(json.dumps(florence, indent=2), encoding="utf-8")
    tokenizer.save(str(folder / "tokenizer.json"))
    return folder
