"""Checkpoint folders and weights files from a local path or a Hugging Face hub id.

A hub id is looked up in the Hugging Face cache first and fetched only when it is not cached
and ``HF_HUB_OFFLINE`` is not set. Every model kind resolves its checkpoints here, so a value
means the same thing on every command.

``locate_weights`` finds one weights file (a local file, a folder's ``model.safetensors`` or
``pytorch_model.bin``, or a hub repo's) and names it by a stable ``identity``: the absolute
path, or ``owner/name@<commit>/<file>``; locating an identity again gives the same file, so it
fits a run spec and its hash.
"""

from __future__ import annotations

import os
import re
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


WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")
_HUB_FILE = re.compile(r"(?P<repo>[\w.-]+/[\w.-]+)@(?P<commit>[0-9a-f]{40})/(?P<file>[\w.-]+)")


@dataclass(frozen=True)
class Located:
    path: Path
    identity: str


class Unavailable(Exception):
    """A hub repo's weights are neither cached nor fetchable; the message says why (one line)."""


def _in_folder(folder: Path, source: str) -> Located:
    for name in WEIGHT_FILES:
        if (folder / name).is_file():
            path = (folder / name).resolve()
            return Located(path, str(path))
    raise UserError(f"{source!r} holds none of {', '.join(WEIGHT_FILES)}")


def _from_hub(repo: str, names: tuple[str, ...], revision: str | None) -> Located:
    from huggingface_hub import hf_hub_download, try_to_load_from_cache
    from huggingface_hub.errors import EntryNotFoundError, HfHubHTTPError, LocalEntryNotFoundError, OfflineModeIsEnabled

    def located(path: str, name: str) -> Located:
        commit = Path(path).parent.name  # .../snapshots/<commit>/<file>
        return Located(Path(path), f"{repo}@{commit}/{name}")

    for name in names:
        cached = try_to_load_from_cache(repo, name, revision=revision)
        if isinstance(cached, str):
            return located(cached, name)
    if offline():
        raise Unavailable(f"{repo} is not in the Hugging Face cache and HF_HUB_OFFLINE is set")
    for name in names:
        try:
            return located(hf_hub_download(repo, name, revision=revision), name)
        except (LocalEntryNotFoundError, OfflineModeIsEnabled):  # LocalEntryNotFoundError is an EntryNotFoundError
            raise Unavailable(f"{repo} is not in the Hugging Face cache and the hub cannot be reached") from None
        except EntryNotFoundError:
            continue
        except HfHubHTTPError as e:
            raise Unavailable(f"cannot fetch {repo}: {str(e).splitlines()[0]}") from None
    raise Unavailable(f"{repo} has none of {', '.join(names)}")


def locate_weights(source: str) -> Located:
    """The weights file a source names; ``UserError`` for a bad path, ``Unavailable`` for the hub."""
    path = Path(source).expanduser()
    if path.is_file():
        resolved = path.resolve()
        return Located(resolved, str(resolved))
    if path.is_dir():
        return _in_folder(path, source)
    hub_file = _HUB_FILE.fullmatch(source)
    if hub_file:
        return _from_hub(hub_file["repo"], (hub_file["file"],), hub_file["commit"])
    if is_hub_id(source):
        return _from_hub(source, WEIGHT_FILES, None)
    raise UserError(f"weights source {source!r} is neither a file, a folder nor a hub id (owner/name)")
