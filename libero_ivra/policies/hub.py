"""Checkpoint folders from a local path or a Hugging Face hub id.

A hub id is looked up in the Hugging Face cache first and fetched only when it is not cached
and ``HF_HUB_OFFLINE`` is not set. Every model kind resolves its checkpoints here, so a value
means the same thing on every command.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from libero_ivra.errors import UserError


def is_hub_id(value: str) -> bool:
    """Exactly ``owner/name``: a relative path with ./ ../ or ~, an absolute path or more slashes is not."""
    parts = value.split("/")
    return len(parts) == 2 and all(parts) and not value.startswith((".", "~")) and "\\" not in value


def offline() -> bool:
    from huggingface_hub import constants

    return constants.HF_HUB_OFFLINE or os.environ.get("HF_HUB_OFFLINE", "").upper() in {"1", "ON", "YES", "TRUE"}


@dataclass(frozen=True)
class Checkpoint:
    folder: Path
    local: bool  # given as a local folder rather than a hub id


def resolve(value: str, patterns: Sequence[str], what: str = "checkpoint") -> Checkpoint:
    """The folder ``value`` names: itself when it is one, else the hub snapshot of the files ``patterns`` match."""
    from huggingface_hub import constants, snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError, OfflineModeIsEnabled

    path = Path(value).expanduser()
    if path.is_dir():
        return Checkpoint(path.resolve(), True)
    if path.exists() or not is_hub_id(value):
        raise UserError(f"{what} {value!r} is neither a folder nor a Hugging Face hub id (owner/name)")
    try:
        return Checkpoint(Path(snapshot_download(value, allow_patterns=list(patterns), local_files_only=True)), False)
    except (LocalEntryNotFoundError, OfflineModeIsEnabled):
        pass
    if offline():
        raise UserError(f"{what} {value!r} is not in the Hugging Face cache ({constants.HF_HUB_CACHE}) and "
                        "HF_HUB_OFFLINE is set; download it once online or pass a local folder")
    try:
        return Checkpoint(Path(snapshot_download(value, allow_patterns=list(patterns))), False)
    except (HfHubHTTPError, LocalEntryNotFoundError, OSError) as e:
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(f"{what} {value!r} is not cached and could not be downloaded: {reason}") from None
