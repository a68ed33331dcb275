"""LeRobot's processor pipelines of a checkpoint: ``policy_preprocessor.json`` and
``policy_postprocessor.json`` with their normaliser state files.

``PolicyProcessorPipeline.save_pretrained`` writes each pipeline as JSON (``{"name", "steps":
[{"registry_name", "config", "state_file"?}]}``); a normaliser step's statistics are in its
``state_file`` (``policy_preprocessor_step_<i>_normalizer_processor.safetensors``) under
``<feature key>.<stat>`` (``observation.state.mean``). What is read here: the normaliser of the
preprocessor, the unnormaliser of the postprocessor and the tokenizer step's settings; the other
steps (rename, to-batch, device, a policy's own prompt step) are listed in ``steps`` so that a
policy can check the ones it implements.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from libero_ivra.errors import UserError
from libero_ivra.policies.lerobot.checkpoint import read_json
from libero_ivra.policies.lerobot.normalize import DEFAULT_EPS, Feature, Normalizer, check_statistics

log = logging.getLogger(__name__)

PREPROCESSOR = "policy_preprocessor.json"
POSTPROCESSOR = "policy_postprocessor.json"


@dataclass(frozen=True)
class TokenizerSettings:
    """The ``tokenizer_processor`` step (``lerobot@v0.4.4:src/lerobot/processor/tokenizer_processor.py``)."""

    name: str | None  # tokenizer_name (None: the policy's own default)
    max_length: int
    padding: str  # "longest" or "max_length"
    padding_side: str  # "right" or "left"
    truncation: bool
    task_key: str = "task"


@dataclass(frozen=True)
class Processors:
    """What inference reads of the two pipelines."""

    steps: tuple[str, ...]  # registry names of the preprocessor steps, in order
    post_steps: tuple[str, ...]
    normalizer: Normalizer
    unnormalizer: Normalizer
    tokenizer: TokenizerSettings | None


def _pipeline(folder: Path, name: str) -> list[dict[str, Any]]:
    data = read_json(folder / name, f"LeRobot checkpoint {folder}")
    steps = data.get("steps") if isinstance(data, dict) else None
    if not isinstance(steps, list) or not all(isinstance(s, dict) and "registry_name" in s for s in steps):
        raise UserError(f"{folder / name} is no LeRobot processor pipeline (no list of steps)")
    return steps


def _step(steps: list[dict[str, Any]], registry_name: str, path: Path) -> dict[str, Any]:
    found = [s for s in steps if s["registry_name"] == registry_name]
    if len(found) != 1:
        raise UserError(f"{path} has {len(found)} {registry_name} steps, expected one")
    return found[0]


def _normalizer(folder: Path, step: dict[str, Any], path: Path) -> tuple[Normalizer, list[str]]:
    """A pipeline's (un)normaliser, its statistics checked, and the notes on constant dimensions."""
    config = step.get("config", {})
    norm_map = config.get("norm_map", {})
    features = {key: Feature(key, f["type"], norm_map.get(f["type"], "IDENTITY"))
                for key, f in config.get("features", {}).items()}
    stats: dict[str, dict[str, torch.Tensor]] = {}
    state_file = step.get("state_file")
    if state_file:
        try:
            flat = load_file(folder / state_file)
        except (SafetensorError, FileNotFoundError, OSError) as e:
            raise UserError(f"the normaliser statistics {folder / state_file} cannot be read ({e}); "
                            "download the checkpoint again") from None
        for name, tensor in flat.items():
            key, _, stat = name.rpartition(".")
            stats.setdefault(key, {})[stat] = tensor.to(torch.float32)  # normalize_processor.py:209
    widths = {key: _width(f.get("shape")) for key, f in config.get("features", {}).items()}
    try:
        normalizer = Normalizer(features, stats, float(config.get("eps", DEFAULT_EPS)))
        notes = check_statistics(normalizer, {k: w for k, w in widths.items() if w is not None})
    except ValueError as e:
        raise UserError(f"{path}: {e}") from None
    return normalizer, notes


def _width(shape: Any) -> int | None:
    """The length of a 1-D feature (``[7]``); None for images and anything else."""
    return shape[0] if isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int) else None


def read_processors(folder: Path) -> Processors:
    """The pipelines of a LeRobot checkpoint folder; a missing or malformed file is one line."""
    pre_path, post_path = folder / PREPROCESSOR, folder / POSTPROCESSOR
    pre, post = _pipeline(folder, PREPROCESSOR), _pipeline(folder, POSTPROCESSOR)
    tokenizer = None
    names = [s["registry_name"] for s in pre]
    if "tokenizer_processor" in names:
        c = _step(pre, "tokenizer_processor", pre_path).get("config", {})
        tokenizer = TokenizerSettings(
            name=c.get("tokenizer_name"), max_length=int(c.get("max_length", 512)),
            padding=str(c.get("padding", "max_length")), padding_side=str(c.get("padding_side", "right")),
            truncation=bool(c.get("truncation", True)), task_key=str(c.get("task_key", "task")))
    normalizer, notes = _normalizer(folder, _step(pre, "normalizer_processor", pre_path), pre_path)
    unnormalizer, post_notes = _normalizer(folder, _step(post, "unnormalizer_processor", post_path), post_path)
    for note in dict.fromkeys(notes + post_notes):  # the action statistics are in both pipelines: said once
        log.warning("LeRobot checkpoint %s: %s", folder, note)
    return Processors(steps=tuple(names), post_steps=tuple(s["registry_name"] for s in post),
                      normalizer=normalizer, unnormalizer=unnormalizer, tokenizer=tokenizer)
