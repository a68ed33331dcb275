"""LeRobot checkpoints (SmolVLA, π0.5) are checked when loaded: every config field the model reads, and
the normaliser statistics, with one line and exit 2 before any episode."""

import json
import re
import shutil
from pathlib import Path

import pytest

from libero_ivra.errors import UserError

FIXTURES = Path(__file__).parent / "fixtures"


def _copy(kind: str, tmp_path: Path) -> Path:
    folder = tmp_path / kind
    shutil.copytree(FIXTURES / f"{kind}_tiny", folder, ignore=shutil.ignore_patterns("*.npz", "*.md", "fixture_meta.json"))
    return folder


def _edit_config(folder: Path, **fields) -> None:
    config = json.loads((folder / "config.json").read_text())
    config.update(fields)
    (folder / "config.json").write_text(json.dumps(config))


def _read_config(kind: str, folder: Path):
    """The config as each kind's loader reads it (``load_smolvla`` / ``build_policy`` start with it)."""
    if kind == "pi05":
        from libero_ivra.policies.pi05.config import read_config

        return read_config(folder)
    from libero_ivra.policies.lerobot import read_config
    from libero_ivra.policies.smolvla.config import SmolVLAConfig

    return SmolVLAConfig.from_dict(read_config(folder, "smolvla"), str(folder / "config.json"))


# -- issue 35 point 6: mistyped or out-of-range config fields --------------------------------------

@pytest.mark.parametrize("kind, field, value, message", [
    ("smolvla", "chunk_size", "50", "chunk_size is '50', not an integer"),
    ("smolvla", "n_action_steps", "10", "n_action_steps is '10', not an integer"),
    ("smolvla", "empty_cameras", "x", "empty_cameras is 'x', not an integer"),
    ("pi05", "empty_cameras", "x", "empty_cameras is 'x', not an integer"),
    ("pi05", "num_inference_steps", 0, "num_inference_steps 0 must be >= 1"),
    ("pi05", "num_inference_steps", -1, "num_inference_steps -1 must be >= 1"),
    ("pi05", "min_period", 0, "min_period 0.0 must be > 0"),
    ("smolvla", "min_period", 0, "min_period 0.0 must be > 0"),
    ("smolvla", "chunk_size", 1e9, "chunk_size is 1000000000.0, not an integer"),
    ("pi05", "chunk_size", 10**9, "chunk_size 1000000000 must be >= 1 and <= 1000"),
    ("smolvla", "num_steps", 2.5, "num_steps is 2.5, not an integer"),
    ("smolvla", "use_cache", 1, "use_cache is 1, not true or false"),
    ("smolvla", "resize_imgs_with_padding", [512], "resize_imgs_with_padding is [512], not a list of 2 values"),
    ("pi05", "image_resolution", [224, "224"], "image_resolution[1] is '224', not an integer"),
    ("smolvla", "max_period", 0.001, "max_period 0.001 must exceed min_period 0.004"),
])
def test_a_mistyped_lerobot_config_field_is_one_line(tmp_path, kind, field, value, message):
    folder = _copy(kind, tmp_path)
    _edit_config(folder, **{field: value})
    with pytest.raises(UserError, match=re.escape(message)) as error:
        _read_config(kind, folder)
    assert str(folder / "config.json") in str(error.value) and "\n" not in str(error.value)


def test_both_kinds_read_their_fixture_config_as_written():
    smolvla, pi05 = _read_config("smolvla", FIXTURES / "smolvla_tiny"), _read_config("pi05", FIXTURES / "pi05_tiny")
    assert (smolvla.chunk_size, smolvla.n_action_steps, smolvla.num_steps) == (50, 10, 10)
    assert smolvla.resize_imgs_with_padding == (512, 512) and smolvla.tokenizer_max_length == 48
    assert pi05.image_keys == ("observation.images.image", "observation.images.image2") and pi05.empty_cameras == 1
    assert pi05.tokenizer_max_length == 200 and pi05.num_inference_steps == 10


def _build(kind: str, folder: Path, **model):
    """The policy of a kind's preset (with ``model`` settings added) on ``folder``, on the CPU."""
    import dataclasses

    import torch

    from libero_ivra.hub import Checkpoint
    from libero_ivra.policies import pi05, smolvla
    from libero_ivra.presets import IVRAConfig, load_policy_preset, load_suite

    preset = load_policy_preset(kind)
    preset = dataclasses.replace(preset, model={**preset.model, **model})
    module = pi05 if kind == "pi05" else smolvla
    return module.build_policy(preset, suite=load_suite("goal"), checkpoint=Checkpoint(folder, True),
                               ivra=IVRAConfig(), device=torch.device("cpu"))


@pytest.mark.parametrize("kind, setting, value, message", [
    ("smolvla", "n_action_steps", 0, "n_action_steps 0 must be >= 1"),
    ("smolvla", "num_steps", 0, "num_steps 0 must be >= 1"),
    ("smolvla", "n_action_steps", "10", "n_action_steps is '10', not an integer"),
    ("pi05", "n_action_steps", 0, "n_action_steps 0 must be >= 1"),
    ("pi05", "n_action_steps", 51, "n_action_steps 51 must lie in 1..chunk_size 50"),
])
def test_a_preset_step_count_is_read_as_the_config_field(kind, setting, value, message, torch_one_thread):
    with pytest.raises(UserError, match=re.escape(f"model preset {kind!r}: {message}")):
        _build(kind, FIXTURES / f"{kind}_tiny", **{setting: value})


# -- issue 35 point 2: the normaliser statistics ---------------------------------------------------

def _edit_stats(folder: Path, key: str, edit) -> None:
    """``edit(values)`` applied in place to statistic ``key`` in both pipelines' state files."""
    from safetensors.numpy import load_file, save_file

    for path in folder.glob("*normalizer_processor.safetensors"):
        tensors = load_file(path)
        if key in tensors:
            values = tensors[key].copy()
            edited = edit(values)
            tensors[key] = values if edited is None else edited
            save_file(tensors, path)


def _use_mode(folder: Path, mode: str) -> None:
    """Both pipelines normalise the state and the action in ``mode``."""
    for name in ("policy_preprocessor.json", "policy_postprocessor.json"):
        pipeline = json.loads((folder / name).read_text())
        for step in pipeline["steps"]:
            if "norm_map" in step.get("config", {}):
                step["config"]["norm_map"].update(STATE=mode, ACTION=mode)
        (folder / name).write_text(json.dumps(pipeline))


def _set(index, value):
    def edit(values):
        values[index] = value
    return edit


@pytest.mark.parametrize("kind, key, edit, message", [
    ("smolvla", "action.std", _set(slice(None), 0.0), "action.std is 0 in every dimension"),
    ("smolvla", "action.std", _set(3, -0.5), "action.std[3] is -0.5: a std cannot be negative"),
    ("smolvla", "observation.state.std", _set(2, float("nan")),
     "observation.state.std[2] must be a finite number, got nan"),
    ("smolvla", "action.mean", _set(0, float("inf")), "action.mean[0] must be a finite number, got inf"),
    ("smolvla", "action.std", lambda v: v[:5], "action.std has 5 values, the feature 7"),
    ("pi05", "action.q01", _set(1, 5.0), "action.q01[1] 5 exceeds q99[1]"),
    ("pi05", "observation.state.q99", _set(0, float("nan")), "observation.state.q99[0] must be a finite number"),
])
def test_bad_normaliser_statistics_are_refused_at_load(tmp_path, kind, key, edit, message):
    from libero_ivra.policies.lerobot import read_processors

    folder = _copy(kind, tmp_path)
    if kind == "pi05":
        _use_mode(folder, "QUANTILES")  # LeRobot's π0.5 default (configuration_pi05.py)
        read_processors(folder)  # the fixture's quantiles are fine
    _edit_stats(folder, key, edit)
    with pytest.raises(UserError, match=re.escape(message)):
        read_processors(folder)


def test_a_negative_std_is_one_line_and_exit_2_through_the_cli(tmp_path, capsys):
    from libero_ivra.cli import main

    folder, out = _copy("smolvla", tmp_path), tmp_path / "out"
    _edit_stats(folder, "action.std", _set(0, -1.0))
    with pytest.raises(SystemExit) as exc:
        main(["run", "--suite", "goal", "--model", "smolvla", "--checkpoint", str(folder), "--tasks", "0",
              "--trials", "1", "--max-steps", "2", "--out", str(out)])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.strip().splitlines() == [
        f"error: {folder}/policy_preprocessor.json: action.std[0] is -1: a std cannot be negative"]
    assert not out.exists()


def test_a_std_of_zero_in_some_dimensions_is_said_once_naming_them(tmp_path, caplog):
    from libero_ivra.policies.lerobot import read_processors

    folder = _copy("smolvla", tmp_path)
    _edit_stats(folder, "action.std", _set([1, 4], 0.0))
    with caplog.at_level("WARNING"):
        processors = read_processors(folder)
    notes = [r.getMessage() for r in caplog.records]
    assert notes == [f"LeRobot checkpoint {folder}: action.std is 0 in dimension(s) 1, 4: LeRobot divides by "
                     "std + 1e-08, so those dimensions are constant"]
    assert processors.unnormalizer.stats["action"]["std"][1].item() == 0.0  # kept as LeRobot keeps it


# -- issue 35 point 9: fidelity found by an unseen LeRobot fixture ---------------------------------

def test_smolvla_accepts_the_empty_camera_keys_lerobot_writes(tmp_path, torch_one_thread):
    """LeRobot names ``observation.images.empty_camera_i`` in input_features when ``empty_cameras > 0``;
    they are filled with -1 images and mask 0, after the cameras (modeling_smolvla.py:403-443)."""
    import torch

    folder = _copy("smolvla", tmp_path)
    config = json.loads((folder / "config.json").read_text())
    config["input_features"]["observation.images.empty_camera_0"] = {"type": "VISUAL", "shape": [3, 256, 256]}
    _edit_config(folder, empty_cameras=1, input_features=config["input_features"])
    policy = _build("smolvla", folder)
    assert policy.views == ("agentview", "robot0_eye_in_hand") and policy.model.config.empty_cameras == 1
    images, masks = policy.model.prepare_images([torch.rand(1, 3, 256, 256), torch.rand(1, 3, 256, 256)])
    assert len(images) == 3 and (images[2] == -1).all() and [bool(m) for m in masks] == [True, True, False]


def test_pi05_centres_a_non_square_frame_and_smolvla_pads_top_left():
    """240x320 to 224x224: π0.5 resizes to 168x224 with 28 pad rows above and 28 below (-1 before 2x - 1:
    -3); SmolVLA's padding of the same frame is all on top."""
    import numpy as np
    import torch

    from libero_ivra.policies.lerobot import read_processors
    from libero_ivra.policies.lerobot.images import resize_with_pad
    from libero_ivra.policies.pi05.processing import Pi05Processor

    config = _read_config("pi05", FIXTURES / "pi05_tiny")
    processor = Pi05Processor(config, read_processors(FIXTURES / "pi05_tiny"), tokenizer=None)
    white = np.full((1, 240, 320, 3), 255, dtype=np.uint8)
    images, _ = processor.images({key: white for key in config.image_keys})
    rows = images[0, 0, 0, :, 112]
    assert (rows[:28] == -3).all() and (rows[28:196] == 1).all() and (rows[196:] == -3).all()
    smolvla = resize_with_pad(torch.ones(1, 1, 240, 320), 224, 224, pad_value=0)[0, 0, :, 112]
    assert (smolvla[:56] == 0).all() and (smolvla[56:] == 1).all()
    odd = resize_with_pad(torch.ones(1, 1, 10, 21), 21, 21, pad_value=0, placement="centre")[0, 0, :, 10]
    assert odd.tolist() == [0] * 5 + [1] * 10 + [0] * 6  # the odd row goes below (openpi's divmod)


def test_a_protocol_renders_height_by_width_where_it_asks(tmp_path):
    """``image_size = [H, W]`` (LeRobot's observation_height / observation_width); a side stays a square and
    keeps its stored form (so the protocol hashes of square presets do not move)."""
    from libero_ivra.presets import Protocol, load_policy_preset

    preset = tmp_path / "wide.toml"
    preset.write_text('name = "wide"\nkind = "zero"\n\n[protocol]\nimage_size = [240, 320]\ncameras = ["agentview"]\n'
                      'rotate_180 = true\nwait_steps = 0\nwait_action = [0, 0, 0, 0, 0, 0, -1]\n')
    protocol = load_policy_preset(str(preset)).protocol
    assert protocol.render_shape == (240, 320) and protocol.to_dict()["image_size"] == [240, 320]
    assert Protocol.from_dict(protocol.to_dict()) == protocol
    square = load_policy_preset("smolvla").protocol
    assert square.render_shape == (256, 256) and square.to_dict()["image_size"] == 256
    preset.write_text(preset.read_text().replace("[240, 320]", "[240, 0]"))
    with pytest.raises(UserError, match=re.escape("image_size [height, width] must be two integers from 1 to 1024, "
                                                  "got [240, 0]")):
        load_policy_preset(str(preset))
