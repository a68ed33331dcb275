"""The ``<Flow>`` embedding from the base Florence-2 table, its fallback, and its place in the spec."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from libero_ivra.errors import UserError
from libero_ivra.options import ExecutionOptions
from libero_ivra.policies import build_policy
from libero_ivra.policies.flower import load_flower, make_tiny_checkpoint
from libero_ivra.spec import build_spec

FIXTURE = Path(__file__).parent / "fixtures" / "flower_tiny"
COMMIT = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, torch_one_thread) -> Path:
    return make_tiny_checkpoint(tmp_path_factory.mktemp("flower") / "tiny", seed=1)


@pytest.fixture(scope="module")
def rows(checkpoint) -> int:
    model, _ = load_flower(str(checkpoint))
    return model.vlm.encoder.embed_tokens.weight.shape[0] - 1


def base_table(rows: int, padded: int = 0) -> torch.Tensor:
    """A stand-in "pretrained" table, clearly off the checkpoint's rows; ``padded`` extra rows at the end
    (as a conversion padding the vocabulary to a multiple of 64 adds) must not enter the mean."""
    gen = torch.Generator().manual_seed(7)
    table = torch.randn((rows + padded, 32), generator=gen) + 3.0
    table[rows:] = 100.0
    return table.to(torch.float16)  # microsoft/Florence-2-large stores float16 weights


def table_folder(root: Path, table: torch.Tensor, key: str = "language_model.model.shared.weight") -> Path:
    root.mkdir(parents=True, exist_ok=True)
    save_file({key: table, "language_model.model.encoder.layers.0.fc1.weight": torch.zeros(2, 2)},
              str(root / "model.safetensors"))
    return root


def flower_spec(checkpoint: Path, source: str | None):
    return build_spec(suite="goal", model="flower", checkpoint=str(checkpoint), tasks=(0,), trials=1,
                      flow_embedding_source=source)


def built(spec):
    return build_policy(spec, ExecutionOptions(device="cpu"))


def test_mean_of_the_base_table_from_a_local_folder(checkpoint, rows, tmp_path):
    table = base_table(rows, padded=5)
    folder = table_folder(tmp_path / "florence", table, key="model.language_model.shared.weight")
    spec = flower_spec(checkpoint, str(folder))
    assert spec.preset.model["flow_embedding_source"] == str((folder / "model.safetensors").resolve())
    model = built(spec).model
    assert torch.equal(model.flow_embedding, table[:rows].float().mean(0))
    stand_in = built(flower_spec(checkpoint, "checkpoint")).model
    assert stand_in.flow_embedding.sub(model.flow_embedding).abs().max() > 1.0
    # The table used is part of the policy configuration, hence of its hash.
    assert spec.policy_hash != flower_spec(checkpoint, "checkpoint").policy_hash
    assert spec.protocol_hash == flower_spec(checkpoint, "checkpoint").protocol_hash


def test_a_pickle_is_read_with_weights_only(checkpoint, rows, tmp_path):
    table = base_table(rows)
    folder = tmp_path / "pickled"
    folder.mkdir()
    torch.save({"language_model.model.shared.weight": table}, folder / "pytorch_model.bin")
    model = built(flower_spec(checkpoint, str(folder))).model
    assert torch.equal(model.flow_embedding, table.float().mean(0))
    torch.save({"language_model.model.shared.weight": table, "extra": logging.getLogger("x")}, folder / "pytorch_model.bin")
    with pytest.raises(UserError, match="not a plain tensor file"):
        built(flower_spec(checkpoint, str(folder)))


def test_a_table_that_does_not_fit_is_refused(checkpoint, rows, tmp_path):
    with pytest.raises(UserError, match="do not fit"):
        built(flower_spec(checkpoint, str(table_folder(tmp_path / "short", base_table(rows - 1)))))
    with pytest.raises(UserError, match="no Florence-2 token embeddings"):
        built(flower_spec(checkpoint, str(table_folder(tmp_path / "keys", base_table(rows), key="shared"))))
    with pytest.raises(UserError, match="holds none of"):
        flower_spec(checkpoint, str(tmp_path))


def test_hub_ids_go_through_the_cache_and_fall_back_with_one_warning(checkpoint, rows, tmp_path, monkeypatch, caplog):
    from huggingface_hub import constants

    cache = tmp_path / "hub"
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    with caplog.at_level(logging.WARNING, logger="libero_ivra.spec"):
        fallback = flower_spec(checkpoint, None)  # the preset's microsoft/Florence-2-large, not cached
    assert fallback.preset.model["flow_embedding_source"] == "checkpoint"
    (warning,) = [r.getMessage() for r in caplog.records]
    assert "microsoft/Florence-2-large" in warning and "HF_HUB_OFFLINE" in warning and "\n" not in warning
    assert fallback.policy_hash == flower_spec(checkpoint, "checkpoint").policy_hash
    # Cached: the snapshot's file, named with its commit.
    repo = cache / "models--microsoft--Florence-2-large"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(COMMIT)
    table = base_table(rows)
    table_folder(repo / "snapshots" / COMMIT, table)
    spec = flower_spec(checkpoint, None)
    assert spec.preset.model["flow_embedding_source"] == f"microsoft/Florence-2-large@{COMMIT}/model.safetensors"
    assert torch.equal(built(spec).model.flow_embedding, table.float().mean(0))


def test_the_fixture_flow_embedding_is_the_mean_of_its_base_table(tmp_path):
    """The golden run's prompt_embeds came from its freshly built Florence-2 table (rows 0-1383)."""
    import numpy as np
    from safetensors import safe_open

    with safe_open(FIXTURE / "model.safetensors", framework="pt") as f:
        shared = f.get_tensor("vlm.language_model.model.shared.weight")
    folder = table_folder(tmp_path / "base", shared[:-1].clone())
    model, report = load_flower(str(FIXTURE), flow_table=folder / "model.safetensors")
    want = torch.from_numpy(np.load(FIXTURE / "inputs.npz")["prompt_embeds"]).reshape(-1)
    assert torch.equal(model.flow_embedding, want) and report.flow_embedding_source.endswith("model.safetensors")
