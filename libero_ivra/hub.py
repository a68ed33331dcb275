"""Find a weights file in a local folder or a Hugging Face repo (through the HF cache); torch-free.

A source is a local file, a local folder, a hub id ``owner/name`` or an already located hub file
``owner/name@<commit>/<file>``. ``locate_weights`` turns it into a ``Located`` file whose
``identity`` is stable (the absolute path, or the hub file with its commit) and so fit for a run
spec and its hash; locating an identity again gives the same file. safetensors files are
preferred over a pickled ``pytorch_model.bin``. Hub ids are looked up in the cache first and
fetched only when ``HF_HUB_OFFLINE`` is unset; ``Unavailable`` says why a hub file could not be had.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from libero_ivra.errors import UserError

WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")
_HUB_ID = re.compile(r"[\w.-]+/[\w.-]+")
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
    from huggingface_hub import constants, hf_hub_download, try_to_load_from_cache
    from huggingface_hub.errors import (
        EntryNotFoundError,
        HfHubHTTPError,
        LocalEntryNotFoundError,
        OfflineModeIsEnabled,
    )

    def located(path: str, name: str) -> Located:
        commit = Path(path).parent.name  # .../snapshots/<commit>/<file>
        return Located(Path(path), f"{repo}@{commit}/{name}")

    for name in names:
        cached = try_to_load_from_cache(repo, name, revision=revision)
        if isinstance(cached, str):
            return located(cached, name)
    if constants.HF_HUB_OFFLINE:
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
    if _HUB_ID.fullmatch(source) and not source.startswith("."):
        return _from_hub(source, WEIGHT_FILES, None)
    raise UserError(f"weights source {source!r} is neither a file, a folder nor a hub id (owner/name)")
