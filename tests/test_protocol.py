"""Suite protocols and policy presets: the reference values, found by name or path."""

import pytest

from libero_ivra.errors import UserError
from libero_ivra.presets import Protocol, load_policy_preset, load_suite, policy_names, suite_names


def test_five_standard_suites_with_reference_limits():
    suites = {name: load_suite(name) for name in ["spatial", "object", "goal", "long", "90"]}
    assert {n: (s.benchmark, s.n_tasks, s.max_steps, s.trials) for n, s in suites.items()} == {
        "spatial": ("libero_spatial", 10, 220, 50),
        "object": ("libero_object", 10, 280, 50),
        "goal": ("libero_goal", 10, 300, 50),
        "long": ("libero_10", 10, 520, 50),
        "90": ("libero_90", 90, 400, 50),
    }
    assert suite_names()[:5] == ["spatial", "object", "goal", "long", "90"]


def test_libero_pro_variants_use_their_base_suite():
    variants = [n for n in suite_names() if "_" in n and "_plus_" not in n]  # LIBERO-Plus: test_liberoplus.py
    assert len(variants) == 16
    for base, benchmark, steps in [("spatial", "libero_spatial", 220), ("object", "libero_object", 280),
                                   ("goal", "libero_goal", 300), ("long", "libero_10", 520)]:
        for kind in ("lan", "object", "swap", "task"):
            s = load_suite(f"{base}_{kind}")
            assert (s.benchmark, s.base, s.checkpoint_suite, s.max_steps, s.n_tasks) == (
                f"{benchmark}_{kind}", benchmark, benchmark, steps, 10)
    assert load_policy_preset("openvla").checkpoint_for(load_suite("goal_swap")) == "openvla/openvla-7b-finetuned-libero-goal"


def test_openvla_preset_matches_run_libero_eval():
    p = load_policy_preset("openvla")
    assert (p.protocol.image_size, p.protocol.cameras, p.protocol.rotate_180) == (256, ("agentview",), True)
    assert p.protocol.wait_steps == 10 and p.protocol.wait_action == (0, 0, 0, 0, 0, 0, -1)
    assert p.protocol.max_steps is None and p.protocol.env_seed == 0
    assert (p.protocol.layouts, p.protocol.reference_loop, p.protocol.simulator) == ("reference", "openvla", "robosuite-1.4.1")
    assert p.checkpoint_for(load_suite("goal")) == "openvla/openvla-7b-finetuned-libero-goal"
    assert p.checkpoint_for(load_suite("long")) == "openvla/openvla-7b-finetuned-libero-10"
    assert p.checkpoint_for(load_suite("90")) is None  # no released OpenVLA checkpoint for libero_90
    assert (p.ivra.layers, p.ivra.position, p.ivra.lam, p.ivra.clip_negative) == ((20,), "P0", 0.3, True)


def test_flower_preset_matches_flower_eval_libero():
    p = load_policy_preset("flower")
    assert p.protocol.image_size == 224
    assert p.protocol.cameras == ("agentview", "robot0_eye_in_hand")
    assert not p.protocol.rotate_180
    assert p.protocol.wait_steps == 5 and p.protocol.wait_action == (0,) * 7
    assert p.protocol.max_steps == 520
    assert (p.protocol.layouts, p.protocol.reference_loop, p.protocol.simulator) == ("reference", "flower", "robosuite-1.4.0")
    assert p.checkpoint_for(load_suite("90")) == "mbreuss/flower_libero_90"
    assert (p.ivra.position, p.ivra.lam, p.ivra.clip_negative) == ("output", 0.2, False)


@pytest.mark.parametrize("name", ["oft", "oft_combined"])
def test_oft_presets_match_run_libero_eval(name):
    p = load_policy_preset(name)
    assert p.kind == "oft"
    assert p.protocol.image_size == 256 and p.protocol.rotate_180
    assert p.protocol.cameras == ("agentview", "robot0_eye_in_hand")  # third-person first, then the wrist
    assert p.protocol.state == ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
    assert p.protocol.wait_steps == 10 and p.protocol.wait_action == (0, 0, 0, 0, 0, 0, -1)
    assert p.protocol.max_steps is None  # the suite's: 220 / 280 / 300 / 520 (TASK_MAX_STEPS)
    assert (p.protocol.env_seed, p.protocol.layouts, p.protocol.reference_loop, p.protocol.simulator) == (
        0, "reference", "openvla", "robosuite-1.4.1")
    assert p.model["chunk"] == 8 and p.model["center_crop"] and p.model["numerics"] == "strict"
    assert (p.ivra.layers, p.ivra.position, p.ivra.lam, p.ivra.source, p.ivra.clip_negative) == (
        (20,), "P0", 0.3, "dino:-2", True)
    assert p.checkpoint_for(load_suite("90")) is None
    goal = p.checkpoint_for(load_suite("goal"))
    assert goal == ("moojink/openvla-7b-oft-finetuned-libero-goal" if name == "oft"
                    else "moojink/openvla-7b-oft-finetuned-libero-spatial-object-goal-10")


def test_protocol_state_is_stated_only_when_read():
    """Protocols without robot state keep the stored form (and so the hashes) they had before it existed."""
    assert "state" not in load_policy_preset("openvla").protocol.to_dict()
    oft = load_policy_preset("oft").protocol
    assert Protocol.from_dict(oft.to_dict()) == oft


@pytest.mark.parametrize("state", ['["robot0_eef_pos", "robot0_eef_pos"]', '["object-state"]', '"robot0_eef_pos"'])
def test_protocol_state_must_name_distinct_robot_observations(tmp_path, state):
    bad = tmp_path / "bad.toml"
    bad.write_text('kind = "zero"\n[protocol]\nimage_size = 128\ncameras = ["agentview"]\nrotate_180 = false\n'
                   f"wait_steps = 0\nwait_action = [0, 0, 0, 0, 0, 0, 0]\nstate = {state}\n")
    with pytest.raises(UserError, match="state"):
        load_policy_preset(str(bad))


def test_presets_found_by_name_and_by_path(tmp_path):
    assert {"openvla", "flower", "zero", "random"} <= set(policy_names())
    custom = tmp_path / "mine.toml"
    custom.write_text(
        'kind = "zero"\n[protocol]\nimage_size = 128\ncameras = ["agentview"]\nrotate_180 = false\n'
        "wait_steps = 0\nwait_action = [0, 0, 0, 0, 0, 0, 0]\n"
    )
    p = load_policy_preset(str(custom))
    assert (p.name, p.kind, p.protocol.image_size) == ("mine", "zero", 128)


@pytest.mark.parametrize(
    "loader, name, message",
    [(load_suite, "nope", "unknown suite 'nope'"), (load_policy_preset, "nope", "unknown model 'nope'"),
     (load_suite, "/no/such.toml", "suite file not found")],
)
def test_unknown_names_are_user_errors(loader, name, message):
    with pytest.raises(UserError, match=message):
        loader(name)


def test_invalid_preset_is_a_user_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('kind = "zero"\n[protocol]\nimage_size = 128\n')
    with pytest.raises(UserError, match=r"\[protocol\] lacks cameras, rotate_180, wait_steps, wait_action \(required"):
        load_policy_preset(str(bad))


@pytest.mark.parametrize("line, message", [('layouts = "every"', "layouts must be one of reference, first"),
                                           ('simulator = "robosuite-1.5.1"', "simulator must be one of"),
                                           ('reference_loop = "octo"', "reference_loop must be one of")])
def test_unknown_layout_or_simulator_is_a_user_error(tmp_path, line, message):
    bad = tmp_path / "bad.toml"
    bad.write_text('kind = "zero"\n[protocol]\nimage_size = 128\ncameras = ["agentview"]\nrotate_180 = false\n'
                   f"wait_steps = 0\nwait_action = [0, 0, 0, 0, 0, 0, 0]\n{line}\n")
    with pytest.raises(UserError, match=message):
        load_policy_preset(str(bad))


def test_reference_layouts_of_an_earlier_replay_are_another_protocol():
    """Runs stored before the replay counted LIBERO's scene loads read back as revision 1: another
    protocol hash (never resumed or paired with new runs), labelled, and refused when replayed."""
    from libero_ivra.presets import LAYOUT_REPLAY
    from libero_ivra.sim.layouts import place_rng

    now = load_policy_preset("openvla").protocol
    stored = {k: v for k, v in now.to_dict().items() if k != "layout_replay"}  # what the former version stored
    before = Protocol.from_dict(stored)
    assert (now.layout_replay, before.layout_replay) == (LAYOUT_REPLAY, 1)
    assert before.to_dict() != now.to_dict() and Protocol.from_dict(now.to_dict()) == now
    assert "replay revision 1" in before.settings_text and "revision" not in now.settings_text
    first = Protocol.from_dict({**stored, "layouts": "first"})
    assert "layout_replay" not in first.to_dict()  # nothing is replayed: the hash is the former one
    with pytest.raises(UserError, match="replayed by revision 1"):
        place_rng(None, before, "libero_goal", 0, 1)


def test_the_replay_revision_is_no_preset_setting(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('kind = "zero"\n[protocol]\nimage_size = 128\ncameras = ["agentview"]\nrotate_180 = false\n'
                   "wait_steps = 0\nwait_action = [0, 0, 0, 0, 0, 0, 0]\nlayout_replay = 1\n")
    with pytest.raises(UserError, match="layout_replay"):
        load_policy_preset(str(bad))
