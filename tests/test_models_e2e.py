"""The model policies through the whole runner on a real LIBERO task, IVRA off and on."""

import pytest

from libero_ivra.cli import main
from libero_ivra.store import STORE_NAME, Store


@pytest.mark.parametrize("model, steps", [("openvla", 3), ("flower", 12)])
def test_tiny_checkpoint_runs_with_and_without_ivra(tmp_path, capsys, model, steps):
    ckpt, out = tmp_path / "ckpt", tmp_path / "out"
    main(["make-tiny", model, str(ckpt)])
    common = ["run", "--suite", "goal", "--model", model, "--checkpoint", str(ckpt), "--tasks", "0",
              "--trials", "1", "--max-steps", str(steps), "--out", str(out), "--device", "cpu"]
    main(common + ["--no-ivra"])
    main(common + ["--ivra"])
    assert capsys.readouterr().out.count(" + IVRA (layers") == 1  # the per-task table of the second run
    with Store.open(out / STORE_NAME) as store:
        runs = store.runs()
        assert len(runs) == 2
        off, on = sorted(runs, key=lambda r: r.spec["policy"]["ivra"]["enabled"])
        assert off.protocol_hash == on.protocol_hash and off.policy_hash != on.policy_hash
        assert on.spec["policy"]["ivra"]["enabled"] and not off.spec["policy"]["ivra"]["enabled"]
        for r in (off, on):
            (ep,) = store.episodes(r.run)
            assert (ep.error, ep.steps, ep.task_id, ep.trial) == (None, steps, 0, 0)
