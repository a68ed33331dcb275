"""The SQLite results store: schema marker, refusal of foreign files, one row per episode."""

import sqlite3

import numpy as np
import pytest

from libero_ivra.errors import UserError
from libero_ivra.spec import EpisodeKey
from libero_ivra.store import STORE_NAME, EpisodeRecord, Store, action_digest


def _record(trial: int, success: bool = False, steps: int = 3) -> EpisodeRecord:
    key = EpisodeKey("libero_goal", 0, trial)
    actions = np.arange(steps * 7, dtype=np.float64).reshape(steps, 7) / 10 + trial
    return EpisodeRecord(key, success, steps, 0.5, None, key.seed(), actions, "abc")


def _new(path):
    store = Store.open(path, create=True)
    store.create_run("r1", {"x": 1}, "h", "p", "q", {"versions": {}})
    return store


def test_episodes_round_trip_with_actions(tmp_path):
    with _new(tmp_path / "results.sqlite") as store:
        rec = _record(0, success=True)
        store.add_episode("r1", rec)
        (row,) = store.episodes("r1")
        assert (row.success, row.steps, row.seed, row.first_frame_hash) == (True, 3, rec.seed, "abc")
        assert row.action_digest == action_digest(rec.actions)
        np.testing.assert_array_equal(store.episode_actions("r1", rec.key), rec.actions)
        assert store.finished_keys("r1") == {rec.key}
        assert store.latest_run("h") == "r1" and store.latest_run("other") is None


def test_wal_mode_and_schema_marker(tmp_path):
    path = tmp_path / "results.sqlite"
    _new(path).close()
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert dict(conn.execute("SELECT key, value FROM meta")) == {"schema": "libero-ivra", "version": "1"}
    cols = [r[1] for r in conn.execute("PRAGMA table_info(episodes)")]
    assert cols[:4] == ["run", "suite", "task_id", "trial"]


def test_an_episode_is_never_written_twice(tmp_path):
    with _new(tmp_path / "results.sqlite") as store:
        store.add_episode("r1", _record(0))
        with pytest.raises(sqlite3.IntegrityError):
            store.add_episode("r1", _record(0, success=True))
        assert [r.success for r in store.episodes("r1")] == [False]


def test_foreign_and_corrupt_files_are_refused_untouched(tmp_path):
    corrupt = tmp_path / "corrupt.sqlite"
    corrupt.write_bytes(b"not a database at all" * 100)
    foreign = tmp_path / "foreign.sqlite"
    conn = sqlite3.connect(foreign)
    conn.execute("CREATE TABLE t (x)")
    conn.commit()
    conn.close()
    before = {p: p.read_bytes() for p in (corrupt, foreign)}
    for path in (corrupt, foreign):
        with pytest.raises(UserError, match="not a libero-ivra results store"):
            Store.open(path)
    assert {p: p.read_bytes() for p in (corrupt, foreign)} == before


def test_unknown_run_lists_the_known_ones(tmp_path):
    with _new(tmp_path / "results.sqlite") as store:
        with pytest.raises(UserError, match=r"no run 'r2'.*runs: r1"):
            store.get_run("r2")


def test_a_run_from_another_environment_is_not_resumed(tmp_path):
    from libero_ivra.fingerprint import environment_fingerprint
    from libero_ivra.run.runner import execute
    from libero_ivra.spec import build_spec

    spec = build_spec(suite="goal", model="zero", tasks=(0,), trials=2, max_steps=2)
    old = environment_fingerprint(spec.preset.protocol.simulator)
    old["versions"]["mujoco"] = "3.3.3"
    with Store.open(tmp_path / STORE_NAME, create=True) as store:
        store.create_run("r1", spec.to_dict(), spec.spec_hash, spec.policy_hash, spec.protocol_hash, old)
        store.add_episode("r1", EpisodeRecord(EpisodeKey("libero_goal", 0, 0), False, 2, 0.1, None, 1, np.zeros((2, 7))))
    before = (tmp_path / STORE_NAME).read_bytes()
    with pytest.raises(UserError, match=r"run r1 was recorded in another environment \(mujoco 3.3.3 -> 3.3.2\).*--fresh"):
        execute(spec, tmp_path)
    with Store.open(tmp_path / STORE_NAME) as store:
        assert [r.trial for r in store.episodes("r1")] == [0]
    assert (tmp_path / STORE_NAME).read_bytes() == before
