"""A tiny random SmolVLA checkpoint in LeRobot's released layout, for plumbing tests and demos.

Everything a released folder holds (``config.json``, ``model.safetensors`` under LeRobot's names
with the unused ``lm_head``, both processor pipelines and their normaliser files) plus the base
VLM's stand-in folder ``smolvlm2_tiny/`` (a ``SmolVLMConfig`` and a byte-level BPE tokenizer trained
on LIBERO words) that ``vlm_model_name`` names. Real structure at tiny widths: 512-pixel images in
16-pixel patches (64 tokens per camera after the 4x pixel shuffle), 32 text layers as in the
``HuggingFaceVLA/smolvla_libero`` layout, so the preset's IVRA layer 20 exists, expert width 0.5.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import save_file

from libero_ivra.policies.lerobot.normalize import DEFAULT_EPS
from libero_ivra.policies.smolvla.config import SmolVLAConfig, base_config
from libero_ivra.policies.smolvla.loading import IGNORED, PREFIX
from libero_ivra.policies.smolvla.modeling import SmolVLA

BASE = "smolvlm2_tiny"
_WORDS = ("pick up the alphabet soup and place it in the basket put bowl on top of cabinet open middle drawer "
          "turn on stove push plate to front wine bottle rack cream cheese black ketchup tomato sauce butter milk "
          "orange juice salad dressing bbq between next left right close microwave mug moka pots both book caddy "
          "back compartment white yellow red green chocolate pudding frying pan")
SPECIALS = ("<|endoftext|>", "<|im_start|>", "<|im_end|>")
EXTRA = ("<end_of_utterance>", "<fake_token_around_image>", "<global-img>", "<image>")


def _vlm_config() -> dict:
    return {
        "architectures": ["SmolVLMForConditionalGeneration"], "model_type": "smolvlm", "image_token_id": 403,
        "pad_token_id": 2, "scale_factor": 4, "tie_word_embeddings": False, "use_cache": True,
        "text_config": {"model_type": "llama", "hidden_size": 64, "intermediate_size": 128, "num_attention_heads": 4,
                        "num_key_value_heads": 2, "head_dim": 16, "num_hidden_layers": 32, "hidden_act": "silu",
                        "rms_norm_eps": 1e-5, "rope_theta": 100000.0, "vocab_size": 404, "pad_token_id": 2,
                        "max_position_embeddings": 8192, "attention_bias": False, "mlp_bias": False},
        "vision_config": {"model_type": "smolvlm_vision", "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2,
                          "num_attention_heads": 2, "image_size": 512, "patch_size": 16, "num_channels": 3,
                          "hidden_act": "gelu_pytorch_tanh", "layer_norm_eps": 1e-6},
    }


def _write_tokenizer(folder: Path) -> None:
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=400, special_tokens=list(SPECIALS), show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator([_WORDS, _WORDS.replace(" ", "\n")], trainer=trainer)
    tok.add_special_tokens(list(EXTRA))
    tok.save(str(folder / "tokenizer.json"))
    (folder / "tokenizer_config.json").write_text(json.dumps({
        "tokenizer_class": "PreTrainedTokenizerFast", "bos_token": "<|im_start|>", "eos_token": "<end_of_utterance>",
        "pad_token": "<|im_end|>", "unk_token": "<|endoftext|>", "padding_side": "right", "model_max_length": 8192,
        "extra_special_tokens": {"fake_image_token": "<fake_token_around_image>", "global_image_token": "<global-img>",
                                 "image_token": "<image>", "end_of_utterance_token": "<end_of_utterance>"}}, indent=2))


def _policy_config(n_action_steps: int) -> dict:
    visual = {"type": "VISUAL", "shape": [3, 256, 256]}
    return {
        "type": "smolvla", "n_obs_steps": 1,
        "input_features": {"observation.images.image": visual, "observation.images.image2": visual,
                           "observation.state": {"type": "STATE", "shape": [8]}},
        "output_features": {"action": {"type": "ACTION", "shape": [7]}},
        "device": "cpu", "use_amp": False, "chunk_size": 50, "n_action_steps": n_action_steps,
        "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"},
        "max_state_dim": 32, "max_action_dim": 32, "resize_imgs_with_padding": [512, 512], "empty_cameras": 0,
        "tokenizer_max_length": 48, "num_steps": 10, "use_cache": True, "vlm_model_name": BASE,
        "load_vlm_weights": False, "add_image_special_tokens": False, "attention_mode": "cross_attn",
        "prefix_length": -1, "pad_language_to": "longest", "num_expert_layers": -1, "num_vlm_layers": 32,
        "self_attn_every_n_layers": 2, "expert_width_multiplier": 0.5, "min_period": 0.004, "max_period": 4.0,
    }


#: LIBERO-like statistics (made up).
_STATS = {
    "observation.state": {"mean": [-0.05, 0.03, 1.05, 2.96, -0.1, -0.05, 0.026, -0.027],
                          "std": [0.1, 0.14, 0.1, 0.41, 0.61, 0.25, 0.013, 0.013]},
    "action": {"mean": [0.06, 0.09, -0.1, 0.004, 0.006, -0.004, -0.05], "std": [0.33, 0.38, 0.44, 0.04, 0.06, 0.08, 1.0]},
}


def _write_processors(folder: Path) -> None:
    features = {"observation.images.image": {"type": "VISUAL", "shape": [3, 256, 256]},
                "observation.images.image2": {"type": "VISUAL", "shape": [3, 256, 256]},
                "observation.state": {"type": "STATE", "shape": [8]}, "action": {"type": "ACTION", "shape": [7]}}
    norm_map = {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"}
    stats = {f"{k}.{s}": torch.tensor(v, dtype=torch.float32) for k, d in _STATS.items() for s, v in d.items()}
    pre_state, post_state = "policy_preprocessor_step_5_normalizer_processor.safetensors", \
        "policy_postprocessor_step_0_unnormalizer_processor.safetensors"
    save_file(stats, str(folder / pre_state))
    save_file(stats, str(folder / post_state))
    pre = {"name": "policy_preprocessor", "steps": [
        {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
        {"registry_name": "to_batch_processor", "config": {}},
        {"registry_name": "smolvla_new_line_processor", "config": {}},
        {"registry_name": "tokenizer_processor", "config": {"max_length": 48, "task_key": "task", "padding_side": "right",
                                                            "padding": "longest", "truncation": True, "tokenizer_name": BASE}},
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}},
        {"registry_name": "normalizer_processor", "config": {"eps": DEFAULT_EPS, "features": features, "norm_map": norm_map},
         "state_file": pre_state}]}
    post = {"name": "policy_postprocessor", "steps": [
        {"registry_name": "unnormalizer_processor",
         "config": {"eps": DEFAULT_EPS, "features": {"action": features["action"]}, "norm_map": norm_map},
         "state_file": post_state},
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}}]}
    (folder / "policy_preprocessor.json").write_text(json.dumps(pre, indent=2))
    (folder / "policy_postprocessor.json").write_text(json.dumps(post, indent=2))


def make_tiny_checkpoint(out: Path, seed: int = 0, n_action_steps: int = 10) -> Path:
    """Write a tiny random SmolVLA checkpoint folder to ``out``; returns it."""
    out = Path(out)
    base = out / BASE
    base.mkdir(parents=True, exist_ok=True)
    (base / "config.json").write_text(json.dumps(_vlm_config(), indent=2))
    _write_tokenizer(base)
    config = _policy_config(n_action_steps)
    (out / "config.json").write_text(json.dumps(config, indent=4))
    cfg = SmolVLAConfig.from_dict(config, str(out / "config.json"))
    torch.manual_seed(seed)
    model = SmolVLA(cfg, base_config(base, cfg))
    generator = torch.Generator().manual_seed(seed)
    tensors = {}
    for name, param in model.state_dict().items():
        if name.endswith(("norm.weight", "layernorm.weight", "layer_norm1.weight", "layer_norm2.weight")):
            value = 1 + 0.1 * torch.randn(param.shape, generator=generator)
        elif param.dim() >= 2:
            value = torch.randn(param.shape, generator=generator) / max(param[0].numel(), 1) ** 0.5
        else:
            value = 0.02 * torch.randn(param.shape, generator=generator)
        tensors[PREFIX + name] = value.contiguous()
    text = model.vlm_config.text_config
    tensors[IGNORED[0]] = 0.02 * torch.randn((text.vocab_size, text.hidden_size), generator=generator)
    save_file(tensors, str(out / "model.safetensors"))
    _write_processors(out)
    return out
