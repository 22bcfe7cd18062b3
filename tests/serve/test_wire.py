import msgpack
import numpy as np
import pytest

from incom.serve.wire import packb, unpackb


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
