"""Loading builds the models without random initialisation and ends with the same tensors as a normal build."""

from __future__ import annotations

import pytest
import torch

from libero_ivra.policies import flower, openvla
from libero_ivra.policies.flower.loading import load_flower
from libero_ivra.policies.openvla.loading import load_config, load_from_folder


def draws_random_numbers(build) -> bool:
    """Whether ``build()`` draws from torch's CPU generator (any random initialisation on CPU does)."""
    torch.manual_seed(0)
    before = torch.random.get_rng_state()
    build()
    return not torch.equal(before, torch.random.get_rng_state())


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    openvla.make_tiny_checkpoint(root / "openvla", seed=0)
    flower.make_tiny_checkpoint(root / "flower", seed=0)
    return root


def built_normally(kind: str, config) -> torch.nn.Module:
    with torch.device("cpu"):
        return openvla.OpenVLA(config) if kind == "openvla" else flower.FLOWER(config)


@pytest.mark.parametrize("kind", ["openvla", "flower"])
def test_load_draws_no_random_numbers_and_keeps_computed_buffers(kind, tiny, torch_one_thread):
    folder = tiny / kind
    loaded = {}

    def load():
        loaded["model"] = load_from_folder(folder, load_config(folder)) if kind == "openvla" else load_flower(folder)[0]

    assert not draws_random_numbers(load)
    model = loaded["model"]
    config = model.config
    assert draws_random_numbers(lambda: built_normally(kind, config))  # the check above can fail
    reference = built_normally(kind, config)
    buffers = dict(model.named_buffers())
    computed = {name: b for name, b in reference.named_buffers() if name != "flow_embedding"}
    assert computed and set(computed) <= set(buffers)
    for name, buffer in computed.items():  # rotary inv_freq, RoPE tables, position tables
        assert buffer.dtype == buffers[name].dtype, name
        torch.testing.assert_close(buffers[name], buffer, rtol=0, atol=0, msg=name)
    assert all(t.device.type == "cpu" for t in [*model.parameters(), *model.buffers()])
