"""The LeRobot core every LeRobot policy shares (SmolVLA, π0.5, X-VLA next), as ``prismatic/``
serves OpenVLA and OpenVLA-OFT. It depends on torch and safetensors, never on the ``lerobot``
package (whose pins conflict with the project's). Facts: ``lerobot@v0.4.4``.

Stable API (model packages import these names from the submodules or from here):

``config``: ``LeRobotConfig``, the fields LeRobot's VLA configs share (features, ``chunk_size``,
    ``n_action_steps``, ``max_state_dim`` / ``max_action_dim``, ``empty_cameras``, ``min_period`` /
    ``max_period``, ``tokenizer_max_length``); a kind's config subclasses it with its own fields, and
    ``Kind.from_dict(raw, source, **derived)`` reads every field with its declared type, then ``problems()``.
    ``STATE_KEY``, ``ACTION_KEY``, ``EMPTY_CAMERA_PREFIX``: LeRobot's feature keys.
``checkpoint``: LeRobot's checkpoint folder.
    ``read_config(folder, policy_type) -> dict``: ``config.json``, its ``type`` checked.
    ``read_weights(folder) -> dict[str, Tensor]``, ``weight_shapes(folder)``: ``model.safetensors``.
    ``assign_strict(model, tensors, *, prefix, where, ignored=(), device) -> Assigned``: loads a
    meta-device model; a missing, unexpected or wrongly shaped weight is one ``UserError`` line.
``processors``: ``read_processors(folder) -> Processors`` with ``normalizer`` (the preprocessor's),
    ``unnormalizer`` (the postprocessor's), ``tokenizer: TokenizerSettings | None`` and the step names.
``normalize``: ``Normalizer(features, stats, eps)`` with ``normalize(key, x)`` / ``unnormalize(key, x)``;
    modes IDENTITY, MEAN_STD, MIN_MAX, QUANTILES, QUANTILE10 with LeRobot's exact arithmetic.
``observation``: ``image_tensor(frames)`` (uint8 HWC -> float32 CHW / 255), ``flip_180`` (the env step's turn),
    ``quat_to_axis_angle``, ``libero_state(eef_pos, eef_quat, gripper_qpos)`` (the 8-D float32
    LIBERO state), ``STATE_KEYS``.
``images``: ``resize_with_pad(img, width, height, pad_value, placement)`` (top-left or centred padding).
``masks``: ``make_att_2d_masks(pad_masks, att_markers)``, ``position_ids(pad_masks)``.
``sampling``: ``time_grid(steps)``, ``euler_sample(velocity, noise, steps)`` (t from 1 to 0),
    ``sinusoidal_time_embedding(time, dim, min_period, max_period)`` (float64).
``noise``: ``chunk_seed(episode_seed, step)``, ``chunk_noise(episode_seed, step, shape)``.
``vlm``: ``resolve_base_vlm(name, folder, patterns) -> hub.Checkpoint``: the base VLM a checkpoint names.
``policy``: ``LeRobotChunkingPolicy``: per-slot step counts and chunk noise for a LeRobot VLA.

LeRobot's LIBERO protocol is the preset side: ``presets/policies/smolvla.toml`` (``reference_loop =
"lerobot"``); a new LeRobot policy copies its ``[protocol]`` table.
"""

from libero_ivra.policies.lerobot.config import ACTION_KEY, EMPTY_CAMERA_PREFIX, STATE_KEY, LeRobotConfig
from libero_ivra.policies.lerobot.checkpoint import Assigned, assign_strict, read_config, read_weights, weight_shapes
from libero_ivra.policies.lerobot.images import resize_with_pad
from libero_ivra.policies.lerobot.masks import make_att_2d_masks, position_ids
from libero_ivra.policies.lerobot.noise import chunk_noise, chunk_seed
from libero_ivra.policies.lerobot.normalize import MODES, Feature, Normalizer
from libero_ivra.policies.lerobot.observation import STATE_KEYS, flip_180, image_tensor, libero_state, quat_to_axis_angle
from libero_ivra.policies.lerobot.processors import Processors, TokenizerSettings, read_processors
from libero_ivra.policies.lerobot.sampling import euler_sample, sinusoidal_time_embedding, time_grid

__all__ = [
    "ACTION_KEY", "EMPTY_CAMERA_PREFIX", "MODES", "STATE_KEY", "STATE_KEYS", "LeRobotConfig", "Assigned", "Feature", "Normalizer", "Processors", "TokenizerSettings", "assign_strict",
    "chunk_noise", "chunk_seed", "euler_sample", "flip_180", "image_tensor", "libero_state", "make_att_2d_masks",
    "position_ids", "quat_to_axis_angle", "read_config", "read_processors", "read_weights", "resize_with_pad",
    "sinusoidal_time_embedding", "time_grid", "weight_shapes",
]
