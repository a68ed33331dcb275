"""Checkpoint folders and weights files from a local path or a Hugging Face hub id.

A hub id is looked up in the Hugging Face cache first and fetched only when it is not cached
and the hub may be asked: ``HF_HUB_OFFLINE`` is not set, and no request of this process has
found the hub unreachable. The first request that gets no answer (no connection, a timeout,
the hub down) makes every later lookup of the process cache-only, so a command without a
network waits for one failed request, not for the client's retries on every file. Every
request has a deadline, to connect and for each read (``$LIBERO_IVRA_HUB_TIMEOUT_S``, default
15 s): the hub client has none of its own, so a hub that accepts a connection and never answers
would hold a command forever; past the deadline it counts as unreachable, as does a connection
the hub drops without an answer. Every
model kind resolves its checkpoints here, so a value means the same thing on every command.

``locate_weights`` finds one weights file (a local file, a folder's ``model.safetensors`` or
``pytorch_model.bin``, or a hub repo's) and names it by a stable ``identity``: the absolute
path, or ``owner/name@<commit>/<file>``; locating an identity again gives the same file, so it
fits a run spec and its hash.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from libero_ivra.errors import UserError
from libero_ivra.options import seconds_from_env

log = logging.getLogger(__name__)

#: Why the hub did not answer, once a request of this process has found it unreachable.
_unreachable: str | None = None
_said_offline = False  # the one line saying the process goes on without the hub
_deadlines_set = False

TIMEOUT_ENV = "LIBERO_IVRA_HUB_TIMEOUT_S"
_TIMEOUT_S = 15.0
_TIMEOUT_RANGE_S = (0.1, 3600.0)


def hub_timeout_s() -> float:
    """Seconds a hub request may take to connect and between reads: ``$LIBERO_IVRA_HUB_TIMEOUT_S``, checked."""
    return seconds_from_env(TIMEOUT_ENV, _TIMEOUT_S, *_TIMEOUT_RANGE_S)


def _set_deadlines() -> None:
    """Give the hub client's requests a connect and read deadline (it has none by default)."""
    global _deadlines_set
    if _deadlines_set:
        return
    import httpx2
    from huggingface_hub import set_client_factory
    from huggingface_hub.utils._http import default_client_factory

    seconds = hub_timeout_s()

    def deadlines(request: httpx2.Request) -> None:
        # The client passes timeout=None on some calls (repo_info), which no client default
        # overrides: every phase left without a deadline gets ours, a shorter one stays.
        given = dict(request.extensions.get("timeout") or {})
        request.extensions["timeout"] = {k: seconds if given.get(k) is None else given[k]
                                         for k in ("connect", "read", "write", "pool")}

    def client() -> httpx2.Client:
        made = default_client_factory()
        made.event_hooks = {**made.event_hooks, "request": [*made.event_hooks["request"], deadlines]}
        return made

    set_client_factory(client)
    _deadlines_set = True


def is_hub_id(value: str) -> bool:
    """Exactly ``owner/name``: a relative path with ./ ../ or ~, an absolute path or more slashes is not."""
    parts = value.split("/")
    return len(parts) == 2 and all(parts) and not value.startswith((".", "~")) and "\\" not in value


def _offline_reason() -> str | None:
    """Why no request goes to the hub (``HF_HUB_OFFLINE``, or an earlier request got no answer), or None."""
    from huggingface_hub import constants

    if constants.HF_HUB_OFFLINE or os.environ.get("HF_HUB_OFFLINE", "").upper() in {"1", "ON", "YES", "TRUE"}:
        return "HF_HUB_OFFLINE is set"
    return _unreachable


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def _fetch(repo: str, patterns: Sequence[str], revision: str | None = None) -> Path | None:
    """The snapshot of ``repo`` holding the files ``patterns`` match, fetched; None when the hub gives no answer.

    Without a revision the first request asks for the repo's current commit, which the client
    does not retry, so an unreachable hub is known after one request; from then on the process
    is offline (``_offline_reason``).
    """
    global _unreachable
    import httpx2
    from huggingface_hub import constants, snapshot_download
    from huggingface_hub.errors import LocalEntryNotFoundError

    _set_deadlines()
    try:
        return Path(snapshot_download(repo, allow_patterns=list(patterns), revision=revision))
    except (LocalEntryNotFoundError, httpx2.TransportError) as e:  # online and not cached, but no answer
        cause = e.__cause__ if isinstance(e, LocalEntryNotFoundError) and e.__cause__ else e
        _unreachable = f"the Hugging Face hub ({constants.ENDPOINT}) cannot be reached ({_why(cause)})"
        return None


def _why(error: BaseException) -> str:
    """A transport failure in words: a timeout names the deadline, a dropped connection says so."""
    import httpx2

    if isinstance(error, httpx2.TimeoutException):
        return f"no answer within {hub_timeout_s():g} s ({TIMEOUT_ENV})"
    if isinstance(error, (httpx2.ReadError, httpx2.RemoteProtocolError)):
        return "the connection was closed without an answer"
    return _first_line(error)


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
    reason = _offline_reason()
    if reason is None:
        try:
            folder = _fetch(value, patterns)
        except (HfHubHTTPError, OSError) as e:
            raise UserError(f"{what} {value!r} is not cached and could not be downloaded: {_first_line(e)}") from None
        if folder is not None:
            return Checkpoint(folder, False)
        reason = _offline_reason()
    raise UserError(f"{what} {value!r} is not in the Hugging Face cache ({constants.HF_HUB_CACHE}) and {reason}; "
                    "download it once online or pass a local folder")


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


def _fetch_first(repo: str, names: tuple[str, ...], revision: str | None) -> Path | None:
    """The first of ``names`` that the repo has, fetched (a name it lacks is skipped); None when the hub
    does not answer."""
    from huggingface_hub.errors import HfHubHTTPError

    for name in names:
        try:
            folder = _fetch(repo, (name,), revision)
        except HfHubHTTPError as e:
            raise Unavailable(f"cannot fetch {repo}: {_first_line(e)}") from None
        if folder is None:
            return None
        if (folder / name).is_file():
            return folder / name
    raise Unavailable(f"{repo} has none of {', '.join(names)}")


def _from_hub(repo: str, names: tuple[str, ...], revision: str | None) -> Located:
    """The first of ``names`` that the repo has, from the cache, else fetched.

    When the hub cannot be reached, one line says (once) that the process goes on offline; the
    caller decides what missing file means (``Unavailable``).
    """
    global _said_offline
    from huggingface_hub import try_to_load_from_cache

    def located(path: Path) -> Located:
        return Located(path, f"{repo}@{path.parent.name}/{path.name}")  # .../snapshots/<commit>/<file>

    for name in names:
        cached = try_to_load_from_cache(repo, name, revision=revision)
        if isinstance(cached, str):
            return located(Path(cached))
    if _offline_reason() is None:
        path = _fetch_first(repo, names, revision)
        if path is not None:
            return located(path)
    if _unreachable is None:
        raise Unavailable(f"{repo} is not in the Hugging Face cache and {_offline_reason()}")
    if not _said_offline:
        log.warning("%s; going on offline: only files already in the Hugging Face cache are used", _unreachable)
        _said_offline = True
    raise Unavailable(f"{repo} is not in the Hugging Face cache")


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
