"""The LIBERO observation pipeline of the OpenVLA and OpenVLA-OFT evaluations, without TensorFlow.

Reference: openvla/openvla ``experiments/robot/libero/libero_utils.py`` (``resize_image``:
JPEG round trip, then lanczos3 resize with antialias) and ``experiments/robot/openvla_utils.py``
(``crop_and_resize`` with area 0.9). The 180-degree rotation happens in the environment layer.
OpenVLA-OFT runs the same steps on each of its two cameras (moojink/openvla-oft
``openvla_utils.py``: ``resize_image_for_policy``, then ``center_crop_image``).

Each step reproduces the TensorFlow op it replaces (measured against TensorFlow 2.22 outputs in
tests/fixtures/openvla_preprocess):

- ``tf.image.encode_jpeg`` (quality 95, 4:2:0) writes the same compressed data as PIL at
  quality 95; ``tf.io.decode_image`` uses libjpeg-turbo's fast integer IDCT with fancy
  upsampling, reproduced by simplejpeg (``fastdct=True, fastupsample=False``).
- ``tf.image.resize(method="lanczos3", antialias=True)`` is a separable float32 filter;
  PIL's Lanczos run per channel in float mode "F", rounded half to even once at the end.
- ``tf.image.crop_and_resize`` is a corner-aligned float32 bilinear; ``convert_image_dtype``
  back to uint8 multiplies by 255.5 and truncates.
"""

from __future__ import annotations

import io

import numpy as np
import simplejpeg
from PIL import Image

RESIZE = 224
JPEG_QUALITY = 95
CROP_AREA = 0.9


def jpeg_round_trip(image: np.ndarray, quality: int = JPEG_QUALITY) -> np.ndarray:
    """Encode as JPEG (quality 95, 4:2:0) and decode as TensorFlow does (fast IDCT, fancy upsampling)."""
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(buffer, format="JPEG", quality=quality)
    return simplejpeg.decode_jpeg(buffer.getvalue(), colorspace="RGB", fastdct=True, fastupsample=False)


def lanczos_resize(image: np.ndarray, size: int = RESIZE) -> np.ndarray:
    """``tf.image.resize(..., "lanczos3", antialias=True)``, then ``tf.round``, clip, cast to uint8."""
    channels = []
    for c in range(image.shape[2]):
        plane = Image.fromarray(image[:, :, c].astype(np.float32), mode="F")
        channels.append(np.asarray(plane.resize((size, size), Image.LANCZOS), dtype=np.float32))
    resized = np.stack(channels, axis=2)
    return np.clip(np.round(resized), 0, 255).astype(np.uint8)  # np.round: half to even, like tf.round


def crop_box(area: float = CROP_AREA) -> np.ndarray:
    """The normalized ``[y1, x1, y2, x2]`` float32 box of a centred square crop of ``area``.

    As the reference computes it in float32: side ``s = clip(sqrt(area), 0, 1)``, offset ``(1 - s) / 2``.
    """
    side = np.clip(np.sqrt(np.float32(area)), np.float32(0), np.float32(1))
    offset = (np.float32(1) - side) / np.float32(2)
    return np.array([offset, offset, offset + side, offset + side], dtype=np.float32)


def _sample_grid(start: np.float32, end: np.float32, in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TF crop_and_resize sampling along one axis: floor index, ceil index, float32 lerp weight."""
    f32 = np.float32
    scale = (end - start) * f32(in_size - 1) / f32(out_size - 1)
    coords = start * f32(in_size - 1) + np.arange(out_size, dtype=np.float32) * scale
    low = np.floor(coords).astype(np.int64)
    high = np.ceil(coords).astype(np.int64)
    return low, high, (coords - low.astype(np.float32)).astype(np.float32)


def center_crop(image: np.ndarray, area: float = CROP_AREA) -> np.ndarray:
    """The reference's ``crop_and_resize``: a centred crop of ``area``, bilinear back to the input size."""
    h, w = image.shape[:2]
    y1, x1, y2, x2 = crop_box(area)
    x = image.astype(np.float32) * np.float32(1.0 / 255.0)  # convert_image_dtype(float32)
    top, bottom, wy = _sample_grid(y1, y2, h, h)
    left, right, wx = _sample_grid(x1, x2, w, w)
    wx = wx[None, :, None]
    upper = x[top][:, left] + (x[top][:, right] - x[top][:, left]) * wx
    lower = x[bottom][:, left] + (x[bottom][:, right] - x[bottom][:, left]) * wx
    crop = upper + (lower - upper) * wy[:, None, None]
    crop = np.clip(crop, np.float32(0), np.float32(1))
    return np.clip(crop * np.float32(255.5), 0, 255).astype(np.uint8)  # convert_image_dtype(uint8, saturate=True)


def libero_preprocess(image: np.ndarray, crop: bool = True) -> np.ndarray:
    """A rotated 256x256 camera frame -> the 224x224 image the Prismatic processor receives."""
    resized = lanczos_resize(jpeg_round_trip(image))
    return center_crop(resized) if crop else resized
