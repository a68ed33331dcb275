"""The base VLM a LeRobot checkpoint names (``vlm_model_name``, a tokenizer step's ``tokenizer_name``).

LeRobot passes the name to ``AutoConfig`` / ``AutoTokenizer.from_pretrained``: a hub id
(``HuggingFaceTB/SmolVLM2-500M-Video-Instruct``) or a folder relative to the working directory.
Here a relative folder is looked up next to the checkpoint first (tiny checkpoints ship their
stand-in base folder there), then as given; anything else is a hub id resolved through the
project's hub code (cache first, offline aware). Only config and tokenizer files are fetched:
the base weights are never needed, the checkpoint holds every weight.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from libero_ivra.errors import UserError
from libero_ivra import hub

#: What the model and its tokenizer read of a base VLM repo.
BASE_VLM_FILES = ("config.json", "tokenizer.json", "tokenizer_config.json", "special_tokens_map.json",
                  "added_tokens.json", "vocab.json", "merges.txt", "chat_template.json", "chat_template.jinja",
                  "preprocessor_config.json", "processor_config.json", "generation_config.json")


def resolve_base_vlm(name: str, checkpoint: Path, patterns: Sequence[str] = BASE_VLM_FILES) -> hub.Checkpoint:
    """The folder of the base VLM ``name`` (config and tokenizer files), local or a hub snapshot, or one
    ``UserError`` line."""
    if not isinstance(name, str) or not name.strip():
        raise UserError(f"LeRobot checkpoint {checkpoint} names no base VLM (vlm_model_name)")
    path = Path(name).expanduser()
    for candidate in ([checkpoint / path] if not path.is_absolute() else []) + [path]:
        if candidate.is_dir():
            found = hub.Checkpoint(candidate.resolve(), True)
            break
    else:
        found = hub.resolve(name, patterns, "base VLM")
    if not (found.folder / "config.json").is_file():
        raise UserError(f"base VLM {name!r} ({found.folder}) has no config.json")
    return found
