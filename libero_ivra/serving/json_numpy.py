"""The ``json-numpy`` codec that OpenVLA's ``vla-scripts/deploy.py`` speaks (``json_numpy.patch()``).

PyPI ``json-numpy`` 2.1.1 (reference/serving.md, json-numpy wire format): an array or numpy scalar is
``{"__numpy__": base64 of its raw bytes, "dtype": its descr ("<f4", "|u1"), "shape": [...]}``; an empty
shape decodes to a scalar. Object and structured dtypes are refused (they cannot travel as raw bytes).
"""

from __future__ import annotations

import base64
import json
from typing import Any

import numpy as np

from libero_ivra.serving.msgpack_numpy import REFUSED_KINDS, CodecError


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)):
        if obj.dtype.kind in REFUSED_KINDS:
            raise CodecError(f"unsupported dtype: {obj.dtype}")
        return {"__numpy__": base64.b64encode(np.ascontiguousarray(obj).tobytes()).decode("ascii"),
                "dtype": obj.dtype.str, "shape": list(np.shape(obj))}
    raise TypeError(f"cannot encode a {type(obj).__name__}")


def _decode(d: dict) -> Any:
    if "__numpy__" not in d:
        return d
    dtype = np.dtype(d["dtype"])
    if dtype.kind in REFUSED_KINDS:
        raise CodecError(f"unsupported dtype: {dtype}")
    array = np.frombuffer(base64.b64decode(d["__numpy__"]), dtype=dtype).reshape(d["shape"])
    return array[()] if array.ndim == 0 else array


def dumps(obj: Any) -> str:
    try:
        return json.dumps(obj, default=_encode)
    except (TypeError, ValueError) as e:
        raise CodecError(str(e)) from None


def loads(text: str | bytes) -> Any:
    try:
        return json.loads(text, object_hook=_decode)
    except CodecError:
        raise
    except (TypeError, ValueError, KeyError) as e:
        raise CodecError(f"not a json-numpy message ({type(e).__name__}: {e})") from None
