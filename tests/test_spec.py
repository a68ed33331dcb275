"""Run specs: validation, hashing (what identifies a run and a pair), per-episode seeds."""

from dataclasses import replace

import pytest

from libero_ivra.errors import UserError
from libero_ivra.spec import EpisodeKey, build_spec, resolve_checkpoint


def test_episode_seed_depends_on_the_key_only():
    a, b = EpisodeKey("libero_goal", 0, 0), EpisodeKey("libero_goal", 0, 1)
    assert a.seed() == EpisodeKey("libero_goal", 0, 0).seed()
    assert a.seed() != b.seed() and a.seed() != EpisodeKey("libero_spatial", 0, 0).seed()
    assert 0 <= a.seed() < 2**31


def test_selection_does_not_change_the_run_identity():
    small = build_spec(suite="goal", model="random", tasks=(0,), trials=2)
    large = build_spec(suite="goal", model="random", trials=50)
    assert small.spec_hash == large.spec_hash
    assert [k.trial for k in small.episode_keys()] == [0, 1]
    assert len(large.episode_keys()) == 500


def test_ivra_changes_policy_hash_but_not_protocol_hash(tmp_path):
    common = dict(suite="goal", model="openvla", tasks=(0,), trials=1, checkpoint=str(tmp_path))  # nothing loads it
    off = build_spec(**common)
    on = build_spec(**common, ivra=True)
    tuned = build_spec(**common, ivra=True, ivra_lambda=0.5)
    assert off.protocol_hash == on.protocol_hash == tuned.protocol_hash
    assert len({off.policy_hash, on.policy_hash, tuned.policy_hash}) == 3
    assert on.label == "goal openvla+IVRA" and on.run_prefix == "goal-openvla-ivra"


@pytest.mark.parametrize("kwargs, message", [
    ({"model": "openvla", "ivra_lambda": 0.9}, "--ivra-lambda sets IVRA, which is off: add --ivra"),
    ({"model": "openvla", "ivra_clip": False}, "--ivra-clip sets IVRA, which is off"),
    ({"model": "zero", "ivra": True}, "the zero policy loads no model, so IVRA would change nothing"),
    ({"model": "random", "ivra": True, "ivra_lambda": 0.5}, "the random policy loads no model"),
])
def test_settings_that_would_do_nothing_are_refused(tmp_path, kwargs, message):
    with pytest.raises(UserError, match=message):
        build_spec(suite="goal", checkpoint=str(tmp_path), **kwargs)


@pytest.mark.parametrize("setting, value", [("layouts", "first"), ("simulator", "robosuite-1.4.0"), ("reference_loop", "flower")])
def test_layout_and_simulator_settings_are_part_of_the_protocol_hash(setting, value):
    base = build_spec(suite="goal", model="random", tasks=(0,), trials=1)
    other = replace(base, preset=replace(base.preset, protocol=replace(base.preset.protocol, **{setting: value})))
    assert other.protocol_hash != base.protocol_hash and other.policy_hash == base.policy_hash
    assert other.to_dict()["protocol"][setting] == value


def test_step_limit_comes_from_suite_or_preset_override(tmp_path):
    checkpoint = str(tmp_path)  # a model's spec needs its checkpoint there; nothing loads it here
    assert build_spec(suite="goal", model="openvla", checkpoint=checkpoint).max_steps == 300
    assert build_spec(suite="spatial", model="openvla", checkpoint=checkpoint).max_steps == 220
    assert build_spec(suite="spatial", model="flower", checkpoint=checkpoint).max_steps == 520
    assert build_spec(suite="goal", model="zero", max_steps=7).max_steps == 7


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"tasks": (10,)}, "task id 10 is out of range"),
        ({"trials": 51}, "trials must be between 1 and 50"),
        ({"trials": 0}, "trials must be between 1 and 50"),
        ({"max_steps": 0}, "max steps must be positive"),
        ({"ivra_lambda": 1.5}, "lambda must lie in"),
        ({"ivra_position": "P9"}, "position must be one of"),
        ({"ivra_layers": (3, 5)}, "consecutive"),
    ],
)
def test_bad_specs_are_user_errors(kwargs, message):
    with pytest.raises(UserError, match=message):
        build_spec(suite="goal", model="zero", **kwargs)


def test_checkpoint_resolution(tmp_path):
    assert resolve_checkpoint("openvla/openvla-7b-finetuned-libero-goal") == "openvla/openvla-7b-finetuned-libero-goal"
    assert resolve_checkpoint(str(tmp_path)) == str(tmp_path.resolve())
    assert resolve_checkpoint(None) is None
    for missing in ["./nothing", str(tmp_path / "missing"), "a/b/c", "~/nothing-here"]:
        with pytest.raises(UserError, match="checkpoint path not found"):
            resolve_checkpoint(missing)


def test_stored_spec_reads_back_what_run_spec_wrote(tmp_path):
    from libero_ivra.spec import StoredSpec

    spec = build_spec(suite="goal", model="openvla", tasks=(1, 3), trials=4, checkpoint=str(tmp_path), ivra=True,
                      ivra_lambda=0.5)
    stored = StoredSpec.from_dict(spec.to_dict())
    assert stored.protocol == spec.preset.protocol and stored.ivra == spec.ivra
    assert (stored.suite_name, stored.benchmark, stored.tasks, stored.trials) == ("goal", "libero_goal", (1, 3), 4)
    assert stored.label == spec.label == "goal openvla+IVRA"
    assert stored.policy_text == "openvla + IVRA (layers 20, P0, lambda 0.5, dino:-2, clip, patches spans)"
    off = StoredSpec.from_dict(build_spec(suite="goal", model="openvla", tasks=(0,), trials=1,
                                          checkpoint=str(tmp_path)).to_dict())
    assert not off.ivra.enabled and off.policy_text == "openvla" and off.label == "goal openvla"


def test_a_stored_spec_of_another_layout_is_a_user_error():
    from libero_ivra.spec import StoredSpec

    with pytest.raises(UserError, match="not in this version's layout"):
        StoredSpec.from_dict({"suite_name": "goal"})
