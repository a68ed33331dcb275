"""Loading builds the models without random initialisation and ends with the tensors the former load gave."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file

from libero_ivra.policies import flower, openvla
from libero_ivra.policies.flower import keymap
from libero_ivra.policies.flower.loading import _read_weights, load_flower
from libero_ivra.policies.oft import OpenVLAOFT, load_oft
from libero_ivra.policies.oft.loading import HEADS, head_file
from libero_ivra.policies.openvla.loading import load_config, load_from_folder
from libero_ivra.policies.prismatic.loading import from_official_key


def draws_random_numbers(build) -> bool:
    """Whether ``build()`` draws from torch's CPU generator (any random initialisation on CPU does)."""
    torch.manual_seed(0)
    before = torch.random.get_rng_state()
    build()
    return not torch.equal(before, torch.random.get_rng_state())


def built_normally(kind: str, config) -> torch.nn.Module:
    with torch.device("cpu"):
        return openvla.OpenVLA(config) if kind == "openvla" else flower.FLOWER(config)


def loaded_the_former_way(kind: str, folder, config) -> torch.nn.Module:
    """Random init, then the checkpoint copied in (what loading did before)."""
    model = built_normally(kind, config)
    if kind == "openvla":
        tensors = {from_official_key(k): v for k, v in load_file(str(folder / "model.safetensors")).items()}
    else:
        tensors = {k: v for k, v in keymap.remap(_read_weights(folder)).tensors.items() if k != "flow_embedding"}
    model.load_state_dict(tensors, strict=False)
    if kind == "flower":
        model.use_vocabulary_mean_flow_embedding()
    return model


@pytest.mark.parametrize("kind", ["openvla", "flower"])
def test_load_draws_no_random_numbers_and_gives_the_former_tensors(kind, tiny_checkpoints, torch_one_thread):
    folder = tiny_checkpoints / kind
    loaded = {}

    def load():
        loaded["model"] = load_from_folder(folder, load_config(folder)) if kind == "openvla" else load_flower(folder)[0]

    assert not draws_random_numbers(load)
    model = loaded["model"]
    assert draws_random_numbers(lambda: built_normally(kind, model.config))  # the check above can fail
    former = loaded_the_former_way(kind, folder, model.config).state_dict()
    got = model.state_dict()
    assert set(got) == set(former)
    for name, tensor in former.items():
        assert got[name].dtype == tensor.dtype and got[name].device == tensor.device, name
        torch.testing.assert_close(got[name], tensor, rtol=0, atol=0, msg=name)
    computed = {n: b for n, b in built_normally(kind, model.config).named_buffers() if n not in former}
    assert computed or kind == "flower"  # OpenVLA: the rotary inverse frequencies
    for name, buffer in computed.items():  # non-persistent buffers, computed at construction
            torch.testing.assert_close(dict(model.named_buffers())[name], buffer, rtol=0, atol=0, msg=name)
    assert all(t.device.type == "cpu" for t in [*model.parameters(), *model.buffers()])


def test_oft_load_draws_no_random_numbers_and_gives_the_files_tensors(tiny_checkpoints, torch_one_thread):
    """The Prismatic network from model.safetensors and both heads from their .pt files, all built on meta."""
    folder = tiny_checkpoints / "oft"
    built = {}
    assert not draws_random_numbers(lambda: built.setdefault("loaded", load_oft(folder)))
    model = built["loaded"]
    assert draws_random_numbers(lambda: built.setdefault("normal", OpenVLAOFT(model.config)))  # the check can fail
    files = {from_official_key(k): v for k, v in load_file(str(folder / "model.safetensors")).items()}
    for head in HEADS:
        state = torch.load(head_file(folder, head), weights_only=True)
        files.update({f"{head}.{k.removeprefix('module.')}": v for k, v in state.items()})
    got = model.state_dict()
    assert set(got) == set(files) and any(k.startswith("action_head.") for k in got)
    for name, tensor in files.items():
        torch.testing.assert_close(got[name], tensor, rtol=0, atol=0, msg=name)
    rotary = [m.language_model.model.rotary_emb.inv_freq for m in (model, built["normal"])]
    torch.testing.assert_close(*rotary, rtol=0, atol=0)  # computed at construction, as in a normal build
