"""A run's checkpoint fingerprint covers everything its model loads (issue 35 point 1): every file of
the checkpoint, a LeRobot kind's base VLM and tokenizer, local or from the hub. Its digest is what a
resumed run compares (tests/test_reliability.py: a changed checkpoint folder is not resumed)."""

import json
import os
import shutil
from pathlib import Path

import pytest

KINDS = ("openvla", "oft", "flower", "smolvla", "pi05", "xvla")


@pytest.fixture
def hash_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))


def _digest(kind: str, folder: Path) -> str:
    from libero_ivra.run.runner import checkpoint_content
    from libero_ivra.spec import build_spec

    spec = build_spec(suite="goal", model=kind, checkpoint=str(folder), tasks=(0,), trials=1, max_steps=2)
    return checkpoint_content(spec)["digest"]


@pytest.mark.parametrize("kind", KINDS)
def test_each_file_a_kind_loads_is_in_its_fingerprint(tmp_path, hash_cache, tiny_checkpoints, kind):
    folder = tmp_path / kind
    shutil.copytree(tiny_checkpoints / kind, folder)
    files = sorted(p for p in folder.rglob("*") if p.is_file())  # a tiny checkpoint holds only what is loaded
    assert kind != "smolvla" or folder / "smolvlm2_tiny" / "config.json" in files
    assert kind != "xvla" or folder / "bart_tiny" / "tokenizer.json" in files
    seen = [_digest(kind, folder)]
    for path in files:  # one file at a time, each still readable: text gains a space, a weight's last byte flips
        data = path.read_bytes()
        path.write_bytes(data + b" " if path.suffix in (".json", ".yaml") else data[:-1] + bytes([data[-1] ^ 1]))
        seen.append(_digest(kind, folder))
        assert seen[-1] not in seen[:-1], f"{path.relative_to(folder)} is not in the {kind} fingerprint"


def _hub_repo(cache: Path, repo: str, revision: str, files: dict[str, bytes]) -> None:
    """A Hugging Face cache entry of ``repo`` at ``revision`` (main): snapshot links to content-named blobs."""
    import hashlib

    root = cache / f"models--{repo.replace('/', '--')}"
    (root / "refs").mkdir(parents=True, exist_ok=True)
    (root / "blobs").mkdir(exist_ok=True)
    (root / "refs" / "main").write_text(revision)
    snapshot = root / "snapshots" / revision
    snapshot.mkdir(parents=True)
    for name, data in files.items():
        blob = hashlib.sha256(data).hexdigest()
        (root / "blobs" / blob).write_bytes(data)
        os.symlink(f"../../blobs/{blob}", snapshot / name)


@pytest.fixture
def hub_cache(tmp_path, monkeypatch):
    """An empty Hugging Face cache for this test (offline, as every test is)."""
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    return tmp_path / "hub"


def test_a_base_vlm_from_the_hub_is_in_the_fingerprint_by_its_revision(tmp_path, hash_cache, hub_cache,
                                                                       tiny_checkpoints):
    cache = hub_cache
    folder = tmp_path / "smolvla"
    shutil.copytree(tiny_checkpoints / "smolvla", folder)
    base = folder / "smolvlm2_tiny"
    files = {p.name: p.read_bytes() for p in base.iterdir()}
    shutil.rmtree(base)
    config = json.loads((folder / "config.json").read_text())
    config["vlm_model_name"] = "tiny-org/smolvlm2-tiny"
    (folder / "config.json").write_text(json.dumps(config))
    pipeline = json.loads((folder / "policy_preprocessor.json").read_text())
    for step in pipeline["steps"]:
        if step["registry_name"] == "tokenizer_processor":
            step["config"]["tokenizer_name"] = "tiny-org/smolvlm2-tiny"
    (folder / "policy_preprocessor.json").write_text(json.dumps(pipeline))
    _hub_repo(cache, "tiny-org/smolvlm2-tiny", "a" * 40, files)
    first = _digest("smolvla", folder)
    text = json.loads(files["config.json"])
    text["text_config"]["rope_theta"] = 2 * text["text_config"].get("rope_theta", 10000.0)
    _hub_repo(cache, "tiny-org/smolvlm2-tiny", "b" * 40, {**files, "config.json": json.dumps(text).encode()})
    assert _digest("smolvla", folder) != first


def test_the_pi05_tokenizer_from_its_repository_is_in_the_fingerprint(tmp_path, hash_cache, hub_cache,
                                                                      tiny_checkpoints):
    from libero_ivra.policies.pi05.tokenizer import TOKENIZER_REPO

    cache = hub_cache
    folder = tmp_path / "pi05"
    shutil.copytree(tiny_checkpoints / "pi05", folder)
    tokenizer = (folder / "tokenizer.json").read_bytes()
    (folder / "tokenizer.json").unlink()
    _hub_repo(cache, TOKENIZER_REPO, "c" * 40, {"tokenizer.json": tokenizer})
    first = _digest("pi05", folder)
    _hub_repo(cache, TOKENIZER_REPO, "d" * 40, {"tokenizer.json": tokenizer + b" "})
    assert _digest("pi05", folder) != first


def test_an_edit_in_place_with_its_mtime_set_back_is_seen(tmp_path, hash_cache):
    """Point 10: the hash cache's stamp holds the ctime, which no user call sets back (make and rsync miss this)."""
    from libero_ivra.fingerprint import checkpoint_fingerprint

    folder = tmp_path / "ckpt"
    folder.mkdir()
    weights = folder / "model.safetensors"
    weights.write_bytes(b"\0" * 1000)
    first = checkpoint_fingerprint(folder, True, ("*.safetensors",))
    before = weights.stat()
    with open(weights, "r+b") as f:  # same size, other bytes, same inode
        f.write(b"\1")
    os.utime(weights, ns=(before.st_atime_ns, before.st_mtime_ns))
    after = weights.stat()
    assert (after.st_size, after.st_mtime_ns, after.st_ino) == (before.st_size, before.st_mtime_ns, before.st_ino)
    assert checkpoint_fingerprint(folder, True, ("*.safetensors",))["digest"] != first["digest"]
