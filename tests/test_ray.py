"""The Ray backend: a local 2-actor cluster on CPU gives the records of a local run; bad addresses fail cleanly."""

from __future__ import annotations

from pathlib import Path

import pytest

from libero_ivra.cli import main
from libero_ivra.options import ExecutionOptions
from libero_ivra.run.runner import execute
from libero_ivra.spec import build_spec
from libero_ivra.store import STORE_NAME, Store

QUICK_RANDOM = Path(__file__).parent / "fixtures" / "quick-random.toml"  # 96 px, 2 settle steps


def records(out: Path, run: str) -> dict:
    with Store.open(out / STORE_NAME) as store:
        rows = store.episodes(run)
    return {r.key: (r.success, r.steps, r.action_digest, r.seed, r.first_frame_hash, r.error) for r in rows}


def test_two_local_actors_give_the_records_of_a_local_run(tmp_path):
    spec = build_spec(suite="goal", model=str(QUICK_RANDOM), tasks=(0,), trials=2, max_steps=5)
    local_run, _ = execute(spec, tmp_path / "local", ExecutionOptions(workers=1))
    ray_run, _ = execute(spec, tmp_path / "ray", ExecutionOptions(workers=1, backend="ray", ray_actors=2))
    expected = records(tmp_path / "local", local_run)
    assert len(expected) == 2
    assert records(tmp_path / "ray", ray_run) == expected
    # Resume: nothing left to do, nothing written twice.
    again, plan = execute(spec, tmp_path / "ray", ExecutionOptions(workers=1, backend="ray", ray_actors=2))
    assert again == ray_run and plan.todo == []


@pytest.mark.parametrize("address, message", [
    ("127.0.0.1:1", "cannot reach the Ray cluster at 127.0.0.1:1"),
    ("ray://127.0.0.1:1", "cannot reach the Ray cluster"),
    ("not-an-address", "Ray address must be host:port"),
])
def test_unreachable_ray_address_is_one_line_and_exit_2(address, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--trials", "1", "--out", str(tmp_path),
              "--backend", "ray", "--ray-address", address])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert not (tmp_path / STORE_NAME).exists()


def test_ray_options_need_the_ray_backend(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", "--suite", "goal", "--model", "zero", "--out", str(tmp_path), "--ray-address", "127.0.0.1:1"])
    assert exc.value.code == 2
    assert "need --backend ray" in capsys.readouterr().err
