import time

import msgpack
import numpy as np
import pytest

from incom.serve.wire import packb, unpack_request, unpackb


def test_roundtrip_keeps_dtype_shape_and_values():
    msg = {"a": np.arange(24, dtype=np.float32).reshape(2, 3, 4), "b": np.array([True, False]),
           "c": {"d": np.arange(6, dtype=np.uint8).reshape(3, 2)}, "s": "text", "n": np.float64(1.5)}
    out = unpackb(packb(msg))
    for x, y in ((msg["a"], out["a"]), (msg["b"], out["b"]), (msg["c"]["d"], out["c"]["d"])):
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
    assert out["s"] == "text" and out["n"] == 1.5


def test_openpi_style_layout_on_the_wire():
    raw = msgpack.unpackb(packb({"x": np.zeros((2, 2), np.int16)}), raw=False)
    enc = raw["x"]
    assert enc[b"__ndarray__"] is True and enc[b"dtype"] == "<i2" and enc[b"shape"] == [2, 2]


@pytest.mark.parametrize("frame", [b"\xc1\xc1garbage", packb({"x": 1})[:-1] + b"\xff\xff",
                                   msgpack.packb({b"__ndarray__": True, b"data": b"abc", b"dtype": "<f4",
                                                  b"shape": [2]})])
def test_malformed_frames_raise_value_error(frame):
    with pytest.raises(ValueError):
        unpackb(frame)


def test_object_arrays_are_refused():
    with pytest.raises(ValueError, match="dtype"):
        packb({"x": np.array([object()])})


def test_unpack_request_decodes_requests_like_unpackb():
    cams = {"head": np.zeros((3, 4, 4), np.uint8), "hand": np.ones((3, 4, 4), np.uint8)}
    msg = {"images": cams, "proprio": np.arange(5, dtype=np.float32), "executed_actions": [[1.0, 2.0]],
           "reset": True}
    out = unpack_request(packb(msg))
    assert np.array_equal(out["images"]["hand"], cams["hand"]) and out["executed_actions"] == [[1.0, 2.0]]


def _bomb(n_maps: int) -> bytes:
    """``n_maps`` empty maps in arrays of 1024 (every container within the per-container length limits)."""
    inner = b"\xdc\x04\x00" + b"\x80" * 1024
    return b"\xdd" + (n_maps // 1024).to_bytes(4, "big") + inner * (n_maps // 1024)


@pytest.mark.parametrize("frame, needle", [
    (b"\x91" * 300 + b"\xc0", "maps and arrays"),  # 300 nested one-element arrays
    (b"\xdd" + (2000).to_bytes(4, "big") + b"\x00" * 2000, "max_array_len"),
    (b"\xde" + (100).to_bytes(2, "big") + b"\x00\x00" * 100, "max_map_len"),
    (b"\x81\xa1a\xc7\x03\x05abc", "ext type"),
])
def test_unpack_request_refuses_oversized_structures(frame, needle):
    unpackb(frame)  # valid msgpack: only the request decoder refuses it
    with pytest.raises(ValueError, match=needle):
        unpack_request(frame)


def test_a_msgpack_bomb_is_refused_far_faster_than_it_decodes():
    bomb = _bomb(256 * 1024)
    t0 = time.perf_counter()
    assert len(unpackb(bomb)) == 256
    full = time.perf_counter() - t0
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="maps and arrays"):
        unpack_request(bomb)
    assert (time.perf_counter() - t0) * 20 < full
