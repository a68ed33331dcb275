"""Florence-2 sizes in transformers' native naming, and the remote-code spelling read into it."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

#: Florence-2-large (flower.md 1.1; xvla.md 5, ``configuration_florence2.py:81-131``), native names.
FLORENCE2_LARGE_VISION: dict[str, Any] = {
    "embed_dim": [256, 512, 1024, 2048],
    "num_heads": [8, 16, 32, 64],
    "num_groups": [8, 16, 32, 64],
    "depths": [1, 1, 9, 1],
    "patch_size": [7, 3, 3, 3],
    "patch_stride": [4, 2, 2, 2],
    "patch_padding": [3, 1, 1, 1],
    "patch_prenorm": [False, True, True, True],
    "window_size": 12,
    "mlp_ratio": 4.0,
    "projection_dim": 1024,
    "max_position_embeddings": 50,
    "max_temporal_embeddings": 100,
}
FLORENCE2_LARGE_TEXT: dict[str, Any] = {
    "d_model": 1024,
    "encoder_layers": 12,
    "encoder_attention_heads": 16,
    "encoder_ffn_dim": 4096,
    "activation_function": "gelu",
    "scale_embedding": False,
}


def native_vision(v: Mapping[str, Any], projection_dim: int | None = None) -> dict[str, Any]:
    """A ``vision_config`` in either spelling (remote code: ``dim_embed``, ``image_pos_embed``,
    ``visual_temporal_embedding``; native: ``embed_dim``, ...) as native keyword arguments.

    ``projection_dim``: the top-level value of a remote-code config, used when the vision part has none.
    """
    return {
        "embed_dim": list(v.get("embed_dim", v.get("dim_embed"))),
        "num_heads": list(v["num_heads"]),
        "num_groups": list(v["num_groups"]),
        "depths": list(v["depths"]),
        "patch_size": list(v["patch_size"]),
        "patch_stride": list(v["patch_stride"]),
        "patch_padding": list(v["patch_padding"]),
        "patch_prenorm": list(v["patch_prenorm"]),
        "window_size": int(v["window_size"]),
        "mlp_ratio": float(v.get("mlp_ratio", 4.0)),
        "projection_dim": int(v.get("projection_dim", projection_dim)),
        "max_position_embeddings": int(
            v.get("max_position_embeddings", (v.get("image_pos_embed") or {}).get("max_pos_embeddings", 50))
        ),
        "max_temporal_embeddings": int(
            v.get("max_temporal_embeddings", (v.get("visual_temporal_embedding") or {}).get("max_temporal_embeddings", 100))
        ),
    }
