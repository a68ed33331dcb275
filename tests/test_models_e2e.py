"""Every policy kind through the CLI as a user runs it: no optional flag but a (tiny) checkpoint.

No ``--device``: the default ``auto`` must resolve for every model. The models run with IVRA
off and on, each with its preset's own IVRA setting.
"""

import pytest

from libero_ivra.cli import main
from libero_ivra.store import STORE_NAME, Store


def run_args(model: str, out, *extra: str) -> list[str]:
    return ["run", "--suite", "goal", "--model", model, "--tasks", "0", "--trials", "1", "--out", str(out), *extra]


@pytest.mark.parametrize("model", ["zero", "random"])
def test_plumbing_policies_run_with_the_defaults(tmp_path, model):
    out = tmp_path / "out"
    main(run_args(model, out, "--max-steps", "3"))
    with Store.open(out / STORE_NAME) as store:
        (run,) = store.runs()
        (ep,) = store.episodes(run.run)
        assert (ep.error, ep.steps) == (None, 3)


# Chunking models run past their first chunk (FLOWER 10 actions, OpenVLA-OFT 8, the tiny SmolVLA 10, π0.5 10,
# the tiny X-VLA 6).
# OpenVLA takes this path in test_new_user.py, as the README's first commands: make-tiny, then compare (IVRA off and on).
# OpenVLA-OFT's IVRA-off episode is also run rendering every step: the same record (render on demand,
# test_render_on_demand.py; OFT's two cameras and state are read only when it replans, before steps 1 and 9).
@pytest.mark.parametrize("model, steps", [("oft", 9), ("flower", 12), ("smolvla", 11), ("pi05", 12),
                                          ("xvla", 8)])
def test_tiny_checkpoint_runs_with_and_without_ivra(tmp_path, capsys, model, steps):
    ckpt, out = tmp_path / "ckpt", tmp_path / "out"
    main(["make-tiny", model, str(ckpt)])
    common = run_args(model, out, "--checkpoint", str(ckpt), "--max-steps", str(steps))
    main(common)
    main(common + ["--ivra"])
    assert capsys.readouterr().out.count(" + IVRA (layers") == 1  # the per-task table of the second run
    with Store.open(out / STORE_NAME) as store:
        runs = store.runs()
        assert len(runs) == 2
        off, on = sorted(runs, key=lambda r: r.spec["policy"]["ivra"]["enabled"])
        assert off.protocol_hash == on.protocol_hash and off.policy_hash != on.policy_hash
        assert on.spec["policy"]["ivra"]["enabled"] and not off.spec["policy"]["ivra"]["enabled"]
        assert on.spec["policy"]["ivra"]["spans"] == {"openvla": "patches", "oft": "patches", "flower": "released",
                                                        "smolvla": "patches", "pi05": "patches", "xvla": "patches"}[model]
        if model == "flower":
            # The hub is offline in the tests: the <Flow> stand-in, recorded as such.
            assert {r.spec["policy"]["model_settings"]["flow_embedding_source"] for r in runs} == {"checkpoint"}
        for r in (off, on):
            (ep,) = store.episodes(r.run)
            assert (ep.error, ep.steps, ep.task_id, ep.trial) == (None, steps, 0, 0)
        if model == "oft":
            every = tmp_path / "every-step"
            main(run_args(model, every, "--checkpoint", str(ckpt), "--max-steps", str(steps), "--render-every-step"))
            with Store.open(every / STORE_NAME) as rendered:
                (run,) = rendered.runs()
                assert [record(e) for e in rendered.episodes(run.run)] == [record(e) for e in store.episodes(off.run)]


def record(ep) -> tuple:
    return ep.success, ep.steps, ep.action_digest, ep.first_frame_hash, ep.error
