"""msgpack with numpy arrays, in the convention openpi's clients use.

An array travels as ``{"__ndarray__": True, "data": <raw bytes>, "dtype": <numpy dtype str>, "shape": [...]}``;
numpy scalars become Python numbers. Object arrays are refused (they cannot be sent as raw bytes).
"""

from __future__ import annotations

import msgpack
import numpy as np


def _encode(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "OUSV":
            raise ValueError(f"cannot send a numpy array of dtype {obj.dtype}")
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot serialise {type(obj).__name__}")


class _ArrayError(ValueError):
    """A well-formed msgpack frame holding a bad ndarray map."""


def _decode(obj: dict):
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        get = (lambda k: obj[k.encode()]) if b"__ndarray__" in obj else (lambda k: obj[k])
        try:
            dtype = np.dtype(get("dtype"))
            if dtype.kind in "OV":
                raise ValueError(f"refusing array of dtype {dtype}")
            return np.frombuffer(get("data"), dtype=dtype).reshape(get("shape"))
        except (KeyError, TypeError, ValueError) as e:
            raise _ArrayError(f"malformed ndarray in message: {e}") from e
    return obj


def packb(obj) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes):
    """Decode one message; raises ValueError on anything malformed (never another exception type)."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except _ArrayError:
        raise
    except Exception as e:  # msgpack raises ExtraData, FormatError, StackError, TypeError...
        raise ValueError(f"malformed msgpack frame: {type(e).__name__}: {e}") from e
