"""openpi's msgpack-numpy codec, on the wire byte for byte (reference/serving.md, Codec).

openpi ``packages/openpi-client/src/openpi_client/msgpack_numpy.py``: plain msgpack maps and no
ext types; an array is ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str,
b"shape": shape}``, a numpy scalar ``{b"__npgeneric__": True, b"data": item, b"dtype": dtype.str}``;
dtype kinds V, O and c are refused. Nothing is ever pickled. Decoding, as openpi's, gives arrays
that are read-only views over the message bytes.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

#: dtype kinds the codec refuses: structured (V), object (O) and complex (c), as openpi's pack_array.
REFUSED_KINDS = ("V", "O", "c")


class CodecError(ValueError):
    """A message that is no valid msgpack-numpy (or holds a refused dtype)."""


def _refuse(dtype: np.dtype) -> None:
    if dtype.kind in REFUSED_KINDS:
        raise CodecError(f"unsupported dtype: {dtype}")


def _pack(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        _refuse(obj.dtype)
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        _refuse(obj.dtype)
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise CodecError(f"cannot encode a {type(obj).__name__}")


def _unpack(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        _refuse(dtype)
        return np.ndarray(buffer=obj[b"data"], dtype=dtype, shape=tuple(obj[b"shape"]))
    if b"__npgeneric__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        _refuse(dtype)
        return dtype.type(obj[b"data"])
    return obj


def packb(obj: Any) -> bytes:
    """``obj`` (dicts, lists, str, numbers, bytes, numpy arrays and scalars) as one msgpack message."""
    try:
        return msgpack.packb(obj, default=_pack)
    except (TypeError, ValueError, OverflowError) as e:
        raise CodecError(str(e)) from None


def unpackb(data: bytes) -> Any:
    """The object one message holds; a CodecError for anything that is not msgpack-numpy."""
    try:
        return msgpack.unpackb(data, object_hook=_unpack)
    except CodecError:
        raise
    except (TypeError, ValueError, KeyError, msgpack.UnpackException) as e:  # ExtraData, FormatError, bad dtype strings
        raise CodecError(f"not a msgpack-numpy message ({type(e).__name__}: {e})") from None
