"""Results store: SQLite in WAL mode, one writer, each episode committed when it ends.

Tables:
- ``meta``: marks the file as a libero-ivra store (and its schema version).
- ``runs``: one row per run: spec (JSON), spec/policy/protocol hashes, environment
  fingerprint (JSON: versions, git commit, machine, GPU), start and end times.
- ``episodes``: keyed by ``(run, suite, task_id, trial)``: success, steps, wall seconds, error,
  seed, the actions taken (zlib-compressed float64 ``[steps, 7]``) and their digest, a hash of
  the first rendered frames, and a video path.
- ``episode_nodes``: which Ray node ran an episode (node id, IP address, host name), for runs on
  the Ray backend. It only says where an episode ran, never what it found: no hash, resume or
  comparison reads it. Added with the first episode that carries a node, so older stores stay
  as they are (schema version 1 either way).

One process writes a store at a time: a writer holds ``results.sqlite.lock`` beside the real
file (links resolved; an ``flock`` that the kernel releases when the process ends, however it
ends; the file names the holder).
A new store is built under a temporary name (in rollback-journal mode, so that every byte of it
is in the one file when its transaction commits) and linked into place, so no reader ever sees a
half-created one; a creation that fails, a full disk included, leaves nothing behind. SQLite
failures are told apart: a full disk, a read-only file, an empty file and a corrupt file each
get their own one-line message.

An episode stored with an error is not done: resuming runs it again, and the new attempt takes
its place. An episode stored without an error is never overwritten.

The store never sees torch.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import shutil
import socket
import sqlite3
import time
import uuid
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from libero_ivra.errors import UserError
from libero_ivra.spec import EpisodeKey, StoredSpec

SCHEMA = "libero-ivra"
SCHEMA_VERSION = 1

_DDL = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    run TEXT PRIMARY KEY,
    spec TEXT NOT NULL,
    spec_hash TEXT NOT NULL,
    policy_hash TEXT NOT NULL,
    protocol_hash TEXT NOT NULL,
    fingerprint TEXT NOT NULL,
    started_at REAL NOT NULL,
    ended_at REAL
);
CREATE INDEX IF NOT EXISTS runs_by_spec ON runs (spec_hash, started_at);
CREATE TABLE IF NOT EXISTS episodes (
    run TEXT NOT NULL REFERENCES runs (run),
    suite TEXT NOT NULL,
    task_id INTEGER NOT NULL,
    trial INTEGER NOT NULL,
    success INTEGER NOT NULL,
    steps INTEGER NOT NULL,
    wall_s REAL NOT NULL,
    error TEXT,
    seed INTEGER NOT NULL,
    actions BLOB NOT NULL,
    action_digest TEXT NOT NULL,
    first_frame_hash TEXT,
    video_path TEXT,
    finished_at REAL NOT NULL,
    PRIMARY KEY (run, suite, task_id, trial)
);
"""

_NODES_DDL = """
CREATE TABLE IF NOT EXISTS episode_nodes (
    run TEXT NOT NULL,
    suite TEXT NOT NULL,
    task_id INTEGER NOT NULL,
    trial INTEGER NOT NULL,
    node_id TEXT NOT NULL,
    ip TEXT NOT NULL,
    host TEXT NOT NULL,
    PRIMARY KEY (run, suite, task_id, trial)
)
"""


#: Each table's columns, as ``_DDL`` makes them: a store lacking one is refused when opened.
_COLUMNS = {
    "runs": ("run", "spec", "spec_hash", "policy_hash", "protocol_hash", "fingerprint", "started_at", "ended_at"),
    "episodes": ("run", "suite", "task_id", "trial", "success", "steps", "wall_s", "error", "seed", "actions",
                 "action_digest", "first_frame_hash", "video_path", "finished_at"),
}


def encode_actions(actions: np.ndarray) -> bytes:
    return zlib.compress(np.ascontiguousarray(actions, dtype="<f8").tobytes(), 6)


def decode_actions(blob: bytes) -> np.ndarray:
    return np.frombuffer(zlib.decompress(blob), dtype="<f8").reshape(-1, 7)


def action_digest(actions: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(actions, dtype="<f8").tobytes()).hexdigest()[:16]


STORE_NAME = "results.sqlite"


def store_path(out: Path) -> Path:
    """The store of an output folder (``OUT/results.sqlite``); a path that is not a folder is the store file itself."""
    return out if out.suffix == ".sqlite" or (out.exists() and not out.is_dir()) else out / STORE_NAME


@dataclass(frozen=True)
class Node:
    """A Ray node that ran episodes: its id (hex), its IP address and its host name."""

    node_id: str
    ip: str
    host: str

    @property
    def label(self) -> str:
        """Short and unique on a cluster (several nodes may share a host and an address)."""
        return f"{self.host} {self.node_id[:8]}"


@dataclass(frozen=True)
class EpisodeRecord:
    key: EpisodeKey
    success: bool
    steps: int
    wall_s: float
    error: str | None
    seed: int
    actions: np.ndarray  # [steps, 7] float64: the policy's actions (the settle phase is not included)
    first_frame_hash: str | None = None
    video_path: str | None = None
    node: Node | None = None  # the Ray node that ran it (not part of any hash)

    @property
    def digest(self) -> str:
        return action_digest(self.actions)


@dataclass(frozen=True)
class RunRow:
    run: str
    spec: dict[str, Any]
    spec_hash: str
    policy_hash: str
    protocol_hash: str
    fingerprint: dict[str, Any]
    started_at: float
    ended_at: float | None

    @property
    def stored_spec(self) -> StoredSpec:
        """The spec, typed."""
        return StoredSpec.from_dict(self.spec)


@dataclass(frozen=True)
class EpisodeRow:
    run: str
    suite: str
    task_id: int
    trial: int
    success: bool
    steps: int
    wall_s: float
    error: str | None
    seed: int
    action_digest: str
    first_frame_hash: str | None
    video_path: str | None

    @property
    def key(self) -> EpisodeKey:
        return EpisodeKey(self.suite, self.task_id, self.trial)


def no_space(exc: BaseException) -> bool:
    """True for a full disk: ``OSError(ENOSPC)`` or SQLite's ``SQLITE_FULL``."""
    if isinstance(exc, OSError):
        return exc.errno in (errno.ENOSPC, errno.EDQUOT)
    return isinstance(exc, sqlite3.Error) and getattr(exc, "sqlite_errorname", "") == "SQLITE_FULL"


def _low_on_space(folder: Path) -> bool:
    try:
        return shutil.disk_usage(folder).free < 1 << 20
    except OSError:
        return False


def store_error(path: Path, exc: BaseException) -> UserError:
    """One line for a failed store operation: no space, read-only, corrupt, or what SQLite said."""
    name = getattr(exc, "sqlite_errorname", "")
    if no_space(exc) or (name.startswith(("SQLITE_IOERR", "SQLITE_CANTOPEN")) and _low_on_space(path.parent)):
        return UserError(f"no space left on the device of {path}; free some space and rerun")
    if name.startswith("SQLITE_READONLY") or (isinstance(exc, OSError) and exc.errno in (errno.EROFS, errno.EACCES)):
        return UserError(f"{path} is read-only; make it writable or choose another --out")
    if name.startswith(("SQLITE_CORRUPT", "SQLITE_NOTADB")):
        return UserError(f"{path} is corrupt or not a libero-ivra results store ({exc}); move it away or choose another --out")
    return UserError(f"cannot use the results store {path}: {exc}")


@contextmanager
def writer_lock(path: Path, wait: bool = False, on_wait: Callable[[str], None] | None = None) -> Iterator[None]:
    """Hold the store's writer lock; another holder is a UserError naming it (or, with ``wait``, awaited).

    ``on_wait`` hears, once, whom a waiting writer waits for. The holder removes the lock file
    before it lets go, so a folder is left as it was found; a process that locked a file already
    removed tries again on the new one. The lock sits beside the real file, links resolved, so two
    paths to one store (a symlinked ``results.sqlite`` or output folder) share one lock.
    """
    real = path.resolve()
    lock = real.with_name(real.name + ".lock")
    told = False
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise store_error(lock, e) from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
                if not wait:
                    raise UserError(f"{path} is being written by {holder}; wait for it to finish, or pass --wait") from None
                if on_wait and not told:
                    on_wait(f"waiting for {holder} to finish writing {path}")
                    told = True
                fcntl.flock(fd, fcntl.LOCK_EX)
        except BaseException:
            os.close(fd)
            raise
        try:
            current = os.stat(lock).st_ino
        except FileNotFoundError:
            current = None
        if current == os.fstat(fd).st_ino:
            break
        os.close(fd)  # its holder removed this file while we waited: lock the new one
    try:
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%H:%M:%S')}".encode(), 0)
        except OSError as e:
            raise store_error(path, e) from None
        yield
    finally:
        lock.unlink(missing_ok=True)
        os.close(fd)  # releases the lock


def _read_only_uri(path: Path) -> str | None:
    """The URI to open a store that cannot be written, or None when it can.

    A file that is not writable opens ``mode=ro``; one in a folder that is not writable (a
    read-only mount, an archive) opens ``immutable=1``, since SQLite could not create the WAL
    index beside it, so ``results`` and the reports read archived stores. Writing one then fails
    with the read-only line (``store_error``).
    """
    folder_writable = _folder_writable(path)
    if folder_writable and os.access(path, os.W_OK):
        return None
    return reader_uri(path)


def _folder_writable(path: Path) -> bool:
    return os.access(path.parent, os.W_OK | os.X_OK) and not _on_read_only_mount(path.parent)


def reader_uri(path: Path) -> str:
    """The URI a reader opens ``path`` with: ``mode=ro``, or ``immutable=1`` where its folder cannot be
    written (SQLite could not create the WAL index a read-only open of a WAL store needs)."""
    from urllib.parse import quote

    return f"file:{quote(str(path.resolve()))}?{'mode=ro' if _folder_writable(path) else 'immutable=1'}"


def _on_read_only_mount(folder: Path) -> bool:
    try:
        return bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def _remove_with_journals(path: Path) -> None:
    for name in (path.name, f"{path.name}-journal", f"{path.name}-wal", f"{path.name}-shm"):
        path.with_name(name).unlink(missing_ok=True)


class Store:
    """A libero-ivra results database. Open with :meth:`open` (validates) or :meth:`create`."""

    def __init__(self, conn: sqlite3.Connection, path: Path, created: bool = False) -> None:
        self._conn = conn
        self.path = path
        self._created = created  # this handle made the file (see discard)
        self._has_nodes: bool | None = None  # whether the episode_nodes table exists (asked once)

    @classmethod
    def open(cls, path: str | Path, create: bool = False) -> "Store":
        """Open an existing store; with ``create``, make a new one when the file is absent.

        A file that is not SQLite, SQLite without our ``meta`` marker, or a store with a
        damaged page, is refused with a UserError and left untouched.
        """
        path = Path(path)
        created = False
        if not path.exists():
            if not create:
                raise UserError(f"no results store at {path}")
            created = cls._initialise(path)
        try:
            cls._check_foreign(path)
            try:
                readonly = _read_only_uri(path) if not created else None
                if readonly:  # an archived store: read it without writing journals beside it
                    conn = sqlite3.connect(readonly, uri=True, timeout=30.0)
                else:
                    conn = sqlite3.connect(path, timeout=30.0)
                    conn.execute("PRAGMA journal_mode=WAL")
                conn.execute("PRAGMA foreign_keys=ON")
            except sqlite3.DatabaseError as e:
                raise store_error(path, e) from None
        except BaseException:
            if created:  # nobody has used the store this call linked into place: leave nothing behind
                _remove_with_journals(path)
            raise
        return cls(conn, path, created)

    @staticmethod
    def _check_foreign(path: Path) -> None:
        try:
            empty = path.stat().st_size == 0
        except OSError as e:
            raise store_error(path, e) from None
        if empty:
            raise UserError(f"{path} is an empty file (as `sqlite3 {path.name}` leaves one), not a libero-ivra "
                            "results store; remove it or choose another --out")
        try:
            conn = sqlite3.connect(reader_uri(path), uri=True, timeout=30.0)
            try:
                row = conn.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
                version = conn.execute("SELECT value FROM meta WHERE key='version'").fetchone()
                damage = conn.execute("PRAGMA quick_check(1)").fetchone()[0] if row and row[0] == SCHEMA else "ok"
                columns = {t: {r[1] for r in conn.execute(f"PRAGMA table_info({t})")} for t in _COLUMNS}
            finally:
                conn.close()
        except sqlite3.DatabaseError as e:
            if getattr(e, "sqlite_errorname", "").startswith(("SQLITE_CORRUPT", "SQLITE_NOTADB", "SQLITE_ERROR")):
                raise UserError(f"{path} is corrupt or not a libero-ivra results store; move it away or choose another --out") from None
            raise store_error(path, e) from None
        if row is None or row[0] != SCHEMA:
            raise UserError(f"{path} is not a libero-ivra results store; move it away or choose another --out")
        if damage != "ok":
            detail = " ".join(line for line in damage.splitlines() if not line.startswith("***"))
            raise UserError(f"{path} is damaged ({detail}); copy it away and recover it with `sqlite3 {path.name} .recover`")
        if version is None or version[0] != str(SCHEMA_VERSION):
            raise UserError(f"{path} has store schema version {version and version[0]!r}, expected {SCHEMA_VERSION}")
        for table, wanted in _COLUMNS.items():
            lacking = [c for c in wanted if c not in columns[table]]
            if lacking:
                what = f"no {table} table" if not columns[table] else f"table {table} lacks column {lacking[0]}"
                raise UserError(f"{path} is a damaged libero-ivra results store ({what}); move it away or choose "
                                "another --out")

    @staticmethod
    def _initialise(path: Path) -> bool:
        """Build a new store under a temporary name, then link it into place (never replacing one).

        The new file is written in rollback-journal mode: its commit fails loudly when the disk is
        full, where closing a WAL database would checkpoint into a full disk and lose the schema
        silently. A concurrent creator that links first wins and its store is used (False is
        returned); a failure leaves nothing behind.
        """
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
        try:
            conn = sqlite3.connect(tmp)
            try:
                with conn:
                    conn.executescript(_DDL)
                    conn.executemany(
                        "INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
                        [("schema", SCHEMA), ("version", str(SCHEMA_VERSION))],
                    )
            finally:
                conn.close()
            try:
                os.link(tmp, path)
                return True
            except FileExistsError:
                return False
        except (sqlite3.Error, OSError) as e:
            raise store_error(path, e) from None
        finally:
            _remove_with_journals(tmp)

    def close(self) -> None:
        self._conn.close()

    def discard(self) -> None:
        """Close, and remove the file when this handle created it and it holds no run (a run that
        stopped before its first episode, or whose first commit failed, leaves no store behind)."""
        try:
            empty = self._created and self._conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0] == 0
        except sqlite3.Error:
            empty = self._created
        self.close()
        if empty:
            _remove_with_journals(self.path)

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- runs ---------------------------------------------------------------------------------

    def create_run(self, run: str, spec: dict[str, Any], spec_hash: str, policy_hash: str, protocol_hash: str,
                   fingerprint: dict[str, Any], first: EpisodeRecord | None = None,
                   started_at: float | None = None) -> None:
        """Add a run; with ``first``, together with its first episode (one transaction: a run row
        never exists without an episode when the first commit fails). ``started_at`` is when the run
        itself started (the command's start, before its set-up and first episode); default now."""
        with self._conn:
            self._conn.execute(
                "INSERT INTO runs (run, spec, spec_hash, policy_hash, protocol_hash, fingerprint, started_at)"
                " VALUES (?, ?, ?, ?, ?, ?, ?)",
                (run, json.dumps(spec, sort_keys=True), spec_hash, policy_hash, protocol_hash,
                 json.dumps(fingerprint, sort_keys=True), time.time() if started_at is None else started_at),
            )
            if first is not None:
                self._insert_episode(run, first)

    def latest_run(self, spec_hash: str) -> str | None:
        row = self._conn.execute(
            "SELECT run FROM runs WHERE spec_hash=? ORDER BY started_at DESC, rowid DESC LIMIT 1", (spec_hash,)
        ).fetchone()
        return row[0] if row else None

    def run_names(self) -> list[str]:
        return [r[0] for r in self._conn.execute("SELECT run FROM runs ORDER BY started_at, rowid")]

    def get_run(self, run: str) -> RunRow:
        row = self._conn.execute(
            "SELECT run, spec, spec_hash, policy_hash, protocol_hash, fingerprint, started_at, ended_at FROM runs WHERE run=?",
            (run,),
        ).fetchone()
        if row is None:
            known = ", ".join(self.run_names()) or "none"
            raise UserError(f"no run {run!r} in {self.path} (runs: {known})")
        try:
            spec, fingerprint = json.loads(row[1]), json.loads(row[5])
        except (TypeError, ValueError) as e:
            raise UserError(f"run {run!r} in {self.path} is damaged: its spec or fingerprint is not JSON ({e})") from None
        if not isinstance(spec, dict) or not isinstance(fingerprint, dict):
            raise UserError(f"run {run!r} in {self.path} is damaged: its spec or fingerprint is not a JSON object")
        return RunRow(row[0], spec, row[2], row[3], row[4], fingerprint, row[6], row[7])

    def runs(self) -> list[RunRow]:
        return [self.get_run(r) for r in self.run_names()]

    def mark_ended(self, run: str) -> None:
        with self._conn:
            self._conn.execute("UPDATE runs SET ended_at=? WHERE run=?", (time.time(), run))

    def update_fingerprint(self, run: str, fingerprint: dict[str, Any]) -> None:
        with self._conn:
            self._conn.execute("UPDATE runs SET fingerprint=? WHERE run=?", (json.dumps(fingerprint, sort_keys=True), run))

    # -- episodes -----------------------------------------------------------------------------

    def finished_keys(self, run: str) -> set[EpisodeKey]:
        """Every stored episode of ``run``, error episodes included."""
        rows = self._conn.execute("SELECT suite, task_id, trial FROM episodes WHERE run=?", (run,))
        return {EpisodeKey(s, t, i) for s, t, i in rows}

    def done_keys(self, run: str) -> set[EpisodeKey]:
        """The episodes of ``run`` stored without an error: those a resumed run skips."""
        rows = self._conn.execute("SELECT suite, task_id, trial FROM episodes WHERE run=? AND error IS NULL", (run,))
        return {EpisodeKey(s, t, i) for s, t, i in rows}

    def add_episode(self, run: str, rec: EpisodeRecord) -> None:
        """Commit one finished episode, in place of a stored error of the same key.

        A key already stored for this run without an error is an IntegrityError, never overwritten.
        """
        with self._conn:
            self._insert_episode(run, rec)

    def _insert_episode(self, run: str, rec: EpisodeRecord) -> None:
        where = (run, rec.key.suite, rec.key.task_id, rec.key.trial)
        self._conn.execute("DELETE FROM episodes WHERE run=? AND suite=? AND task_id=? AND trial=? AND error IS NOT NULL",
                           where)
        self._conn.execute(
            "INSERT INTO episodes (run, suite, task_id, trial, success, steps, wall_s, error, seed, actions,"
            " action_digest, first_frame_hash, video_path, finished_at) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (run, rec.key.suite, rec.key.task_id, rec.key.trial, int(rec.success), rec.steps, rec.wall_s,
             rec.error, rec.seed, encode_actions(rec.actions), rec.digest, rec.first_frame_hash,
             rec.video_path, time.time()),
        )
        try:
            if rec.node is not None and not self._nodes_table():
                self._conn.execute(_NODES_DDL)  # inside this episode's transaction
                self._has_nodes = True
            if self._nodes_table():  # the node of the stored error this episode replaces goes with it
                self._conn.execute("DELETE FROM episode_nodes WHERE run=? AND suite=? AND task_id=? AND trial=?", where)
                if rec.node is not None:
                    self._conn.execute("INSERT INTO episode_nodes (run, suite, task_id, trial, node_id, ip, host)"
                                       " VALUES (?,?,?,?,?,?,?)", (*where, rec.node.node_id, rec.node.ip, rec.node.host))
        except BaseException:
            self._has_nodes = None  # the transaction rolls back, a table it created included
            raise

    def episodes(self, run: str) -> list[EpisodeRow]:
        rows = self._conn.execute(
            "SELECT run, suite, task_id, trial, success, steps, wall_s, error, seed, action_digest,"
            " first_frame_hash, video_path FROM episodes WHERE run=? ORDER BY suite, task_id, trial",
            (run,),
        )
        return [EpisodeRow(r[0], r[1], r[2], r[3], bool(r[4]), r[5], r[6], r[7], r[8], r[9], r[10], r[11]) for r in rows]

    def _nodes_table(self) -> bool:
        if not self._has_nodes:
            self._has_nodes = self._conn.execute(
                "SELECT 1 FROM sqlite_master WHERE type='table' AND name='episode_nodes'").fetchone() is not None
        return self._has_nodes

    def episode_nodes(self, run: str) -> dict[EpisodeKey, Node]:
        """Which Ray node ran each episode of ``run`` (empty for runs on the local backend)."""
        if not self._nodes_table():
            return {}
        rows = self._conn.execute("SELECT suite, task_id, trial, node_id, ip, host FROM episode_nodes WHERE run=?", (run,))
        return {EpisodeKey(s, t, i): Node(n, ip, h) for s, t, i, n, ip, h in rows}

    def episode_actions(self, run: str, key: EpisodeKey) -> np.ndarray:
        row = self._conn.execute(
            "SELECT actions FROM episodes WHERE run=? AND suite=? AND task_id=? AND trial=?",
            (run, key.suite, key.task_id, key.trial),
        ).fetchone()
        if row is None:
            raise UserError(f"run {run!r} has no episode {key.suite} task {key.task_id} trial {key.trial}")
        return decode_actions(row[0])



def stored_counts(path: Path, runs: list[str]) -> dict[str, int] | None:
    """How many episodes each of ``runs`` holds in the store at ``path`` (read-only; None when it cannot be read)."""
    try:
        if not runs or not path.exists() or path.stat().st_size == 0:  # an empty file holds nothing
            return {r: 0 for r in runs}
    except OSError:
        return None
    try:
        conn = sqlite3.connect(reader_uri(path), uri=True, timeout=30.0)
        try:
            marks = ",".join("?" * len(runs))
            counts = dict(conn.execute(f"SELECT run, COUNT(*) FROM episodes WHERE run IN ({marks}) GROUP BY run", runs))
        finally:
            conn.close()
    except sqlite3.OperationalError as e:
        if "no such table" in str(e):  # SQLite without our tables (not a store, or one not yet created): nothing held
            return {r: 0 for r in runs}
        return None
    except sqlite3.Error:
        return None
    return {r: counts.get(r, 0) for r in runs}


def stored_text(path: Path, runs: list[str]) -> str:
    """What ``runs`` hold, for the line a stopped command prints: ``3 episodes of run R``, ``""`` when nothing."""
    counts = stored_counts(path, runs)
    if counts is None:
        return "the episodes committed before" + (f" of run {runs[0]}" if len(runs) == 1 else "")
    held = [(r, n) for r, n in counts.items() if n]
    if not held:
        return ""
    if len(held) == 1:
        (run, n), = held
        return f"{n} episode{'s' if n != 1 else ''} of run {run}"
    total = sum(n for _, n in held)
    names = [r for r, _ in held]
    return f"{total} episodes of runs {', '.join(names[:-1])} and {names[-1]}"
