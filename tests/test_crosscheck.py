"""crosscheck: a tiny SmolVLA against itself shows no difference; against a served copy whose action
mean is moved by 0.25 in x it shows exactly that change, in x only, from the first step."""

import json
import shutil

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from libero_ivra.campaigns.crosscheck import crosscheck
from libero_ivra.options import ExecutionOptions
from libero_ivra.report.crosscheck import write
from libero_ivra.serving.hosting import policy_server
from libero_ivra.spec import build_spec

SHIFT = 0.25
UNNORMALIZER = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"


def spec_for(checkpoint=None, server=None):
    return build_spec(suite="goal", model="smolvla", tasks=(0,), trials=1, max_steps=11,
                      checkpoint=None if server else str(checkpoint), server=server)


@pytest.fixture(scope="module")
def shifted(tiny_checkpoints, tmp_path_factory):
    folder = tmp_path_factory.mktemp("shifted") / "smolvla"
    shutil.copytree(tiny_checkpoints / "smolvla", folder)
    stats = load_file(folder / UNNORMALIZER)
    stats["action.mean"] = stats["action.mean"] + np.array([SHIFT, 0, 0, 0, 0, 0, 0], dtype=stats["action.mean"].dtype)
    save_file(stats, folder / UNNORMALIZER)
    return folder


def test_crosscheck_shows_nothing_against_itself_and_the_change_against_a_perturbed_server(
        tiny_checkpoints, shifted, tmp_path, torch_one_thread):
    mine = spec_for(tiny_checkpoints / "smolvla")
    same = crosscheck(mine, spec_for(tiny_checkpoints / "smolvla"), ExecutionOptions())
    (task,) = same.tasks
    assert same.agree and task.first_parting is None and task.max_abs == (0.0,) * 7 and task.chunks == 2
    assert task.gripper_agreement == 1.0 and task.actions == 20

    server = policy_server(spec_for(shifted), port=0)
    server.start()
    try:
        moved = crosscheck(mine, spec_for(server=f"ws://127.0.0.1:{server.port}"), ExecutionOptions())
    finally:
        server.stop()
    (task,) = moved.tasks
    assert not moved.agree and task.first_parting == 0 and task.chunks == 2 and not task.errors
    std = float(load_file(shifted / UNNORMALIZER)["action.std"][0])
    assert task.max_abs[0] == pytest.approx(SHIFT, rel=1e-5) and task.mean_abs[0] == pytest.approx(SHIFT, rel=1e-5)
    assert task.max_abs[1:] == (0.0,) * 6, "only x was moved"
    assert std != 1.0  # MEAN_STD unnormalisation: the mean moves the action by the shift itself, whatever the std

    page = write(tmp_path, moved)
    doc = json.loads((tmp_path / "crosscheck.json").read_text())
    assert doc["kind"] == "crosscheck" and doc["agree"] is False and doc["tasks"][0]["first_parting"] == 0
    html = page.read_text()
    assert "they part" in html and "step 0" in html and f"{SHIFT:.3g} | {SHIFT:.3g}" in html
