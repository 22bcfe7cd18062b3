"""msgpack with numpy arrays, in the convention openpi's clients use.

An array travels as
``{"__ndarray__": True, "data": <raw bytes>, "dtype": <numpy dtype str>, "shape": [...]}``; numpy scalars
become Python numbers. Object arrays are refused (they cannot be sent as raw bytes).
``unpack_request`` is the server's decoder: it also bounds the number and length of maps and arrays, since
a crafted frame of tiny containers is slow to decode (44 MiB of empty maps: 16 s, measured).
"""

from __future__ import annotations

import msgpack
import numpy as np

# A valid request has < 64 maps + arrays (ndarray maps, shape lists, camera maps); arrays travel as ndarrays,
# so lists are short. These bound a request to ~256 k Python objects (a few ms to decode).
MAX_CONTAINERS, MAX_ARRAY_LEN, MAX_MAP_LEN = 256, 1024, 64
TOKEN_ENV = "INCOM_SERVE_TOKEN"  # the shared token, read by server and client (sent as a handshake header)


def _encode(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "OUSV":
            raise ValueError(f"cannot send a numpy array of dtype {obj.dtype}")
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str,
                b"shape": list(arr.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot serialise {type(obj).__name__}")


class _Refused(ValueError):
    """A well-formed msgpack frame that one of our checks refuses (its message is the reply)."""


def _decode(obj: dict):
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        get = (lambda k: obj[k.encode()]) if b"__ndarray__" in obj else (lambda k: obj[k])
        try:
            dtype = np.dtype(get("dtype"))
            if dtype.kind in "OV":
                raise ValueError(f"refusing array of dtype {dtype}")
            return np.frombuffer(get("data"), dtype=dtype).reshape(get("shape"))
        except (KeyError, TypeError, ValueError) as e:
            raise _Refused(f"malformed ndarray in message: {e}") from e
    return obj


class _Budget:
    """Counts maps and arrays as msgpack builds them and refuses the frame past ``cap``."""

    def __init__(self, cap: int):
        self.cap, self.left = cap, cap

    def _spend(self) -> None:
        self.left -= 1
        if self.left < 0:
            raise _Refused(f"message has more than {self.cap} maps and arrays")

    def map(self, obj: dict):
        self._spend()
        return _decode(obj)

    def list(self, obj: list) -> list:
        self._spend()
        return obj


def _no_ext(code: int, data: bytes):
    raise _Refused(f"msgpack ext type {code} is not accepted")


def packb(obj) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes):
    """Decode one message; raises ValueError on anything malformed (never another exception type)."""
    return _unpack(data, object_hook=_decode)


def unpack_request(data: bytes):
    """``unpackb`` for untrusted requests: at most MAX_CONTAINERS maps + arrays, of bounded length; no ext."""
    budget = _Budget(MAX_CONTAINERS)
    return _unpack(data, object_hook=budget.map, list_hook=budget.list, ext_hook=_no_ext,
                   max_array_len=MAX_ARRAY_LEN, max_map_len=MAX_MAP_LEN)


def _unpack(data: bytes, **options):
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=False, **options)
    except _Refused:
        raise
    except Exception as e:  # msgpack raises ExtraData, FormatError, StackError, TypeError...
        raise ValueError(f"malformed msgpack frame: {type(e).__name__}: {e}") from e
