"""Results store: SQLite in WAL mode, one writer, each episode committed when it ends.

Tables:
- ``meta``: marks the file as a libero-ivra store (and its schema version).
- ``runs``: one row per run: spec (JSON), spec/policy/protocol hashes, environment
  fingerprint (JSON: versions, git commit, machine, GPU), start and end times.
- ``episodes``: keyed by ``(run, suite, task_id, trial)``: success, steps, wall seconds, error,
  seed, the actions taken (zlib-compressed float64 ``[steps, 7]``) and their digest, a hash of
  the first rendered frames, and a video path.

The store never sees torch.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import time
import zlib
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


class Store:
    """A libero-ivra results database. Open with :meth:`open` (validates) or :meth:`create`."""

    def __init__(self, conn: sqlite3.Connection, path: Path) -> None:
        self._conn = conn
        self.path = path

    @classmethod
    def open(cls, path: str | Path, create: bool = False) -> "Store":
        """Open an existing store; with ``create``, make a new one when the file is absent.

        A file that is not SQLite, or SQLite without our ``meta`` marker, is refused with a
        UserError and left untouched.
        """
        path = Path(path)
        if not path.exists():
            if not create:
                raise UserError(f"no results store at {path}")
            return cls._initialise(path)
        cls._check_foreign(path)
        try:
            conn = sqlite3.connect(path, timeout=30.0)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA foreign_keys=ON")
        except sqlite3.DatabaseError as e:
            raise UserError(f"{path} is not a usable results store ({e})") from None
        return cls(conn, path)

    @staticmethod
    def _check_foreign(path: Path) -> None:
        try:
            conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=30.0)
            try:
                row = conn.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
                version = conn.execute("SELECT value FROM meta WHERE key='version'").fetchone()
            finally:
                conn.close()
        except sqlite3.DatabaseError:
            raise UserError(f"{path} is corrupt or not a libero-ivra results store; move it away or choose another --out") from None
        if row is None or row[0] != SCHEMA:
            raise UserError(f"{path} is not a libero-ivra results store; move it away or choose another --out")
        if version is None or int(version[0]) != SCHEMA_VERSION:
            raise UserError(f"{path} has store schema version {version and version[0]}, expected {SCHEMA_VERSION}")

    @classmethod
    def _initialise(cls, path: Path) -> "Store":
        conn = sqlite3.connect(path, timeout=30.0)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA foreign_keys=ON")
        with conn:
            conn.executescript(_DDL)
            conn.executemany(
                "INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
                [("schema", SCHEMA), ("version", str(SCHEMA_VERSION))],
            )
        return cls(conn, path)

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- runs ---------------------------------------------------------------------------------

    def create_run(self, run: str, spec: dict[str, Any], spec_hash: str, policy_hash: str, protocol_hash: str,
                   fingerprint: dict[str, Any]) -> None:
        with self._conn:
            self._conn.execute(
                "INSERT INTO runs (run, spec, spec_hash, policy_hash, protocol_hash, fingerprint, started_at)"
                " VALUES (?, ?, ?, ?, ?, ?, ?)",
                (run, json.dumps(spec, sort_keys=True), spec_hash, policy_hash, protocol_hash,
                 json.dumps(fingerprint, sort_keys=True), time.time()),
            )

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
        return RunRow(row[0], json.loads(row[1]), row[2], row[3], row[4], json.loads(row[5]), row[6], row[7])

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
        rows = self._conn.execute("SELECT suite, task_id, trial FROM episodes WHERE run=?", (run,))
        return {EpisodeKey(s, t, i) for s, t, i in rows}

    def add_episode(self, run: str, rec: EpisodeRecord) -> None:
        """Commit one finished episode. A key already stored for this run is an error, never overwritten."""
        with self._conn:
            self._conn.execute(
                "INSERT INTO episodes (run, suite, task_id, trial, success, steps, wall_s, error, seed, actions,"
                " action_digest, first_frame_hash, video_path, finished_at) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (run, rec.key.suite, rec.key.task_id, rec.key.trial, int(rec.success), rec.steps, rec.wall_s,
                 rec.error, rec.seed, encode_actions(rec.actions), rec.digest, rec.first_frame_hash,
                 rec.video_path, time.time()),
            )

    def episodes(self, run: str) -> list[EpisodeRow]:
        rows = self._conn.execute(
            "SELECT run, suite, task_id, trial, success, steps, wall_s, error, seed, action_digest,"
            " first_frame_hash, video_path FROM episodes WHERE run=? ORDER BY suite, task_id, trial",
            (run,),
        )
        return [EpisodeRow(r[0], r[1], r[2], r[3], bool(r[4]), r[5], r[6], r[7], r[8], r[9], r[10], r[11]) for r in rows]

    def episode_actions(self, run: str, key: EpisodeKey) -> np.ndarray:
        row = self._conn.execute(
            "SELECT actions FROM episodes WHERE run=? AND suite=? AND task_id=? AND trial=?",
            (run, key.suite, key.task_id, key.trial),
        ).fetchone()
        if row is None:
            raise UserError(f"run {run!r} has no episode {key.suite} task {key.task_id} trial {key.trial}")
        return decode_actions(row[0])

