"""Shared constants and obs builder for the server tests (a uniquely named module, not conftest)."""

import numpy as np

CAMERAS = ("fetch_head", "fetch_hand")
IMG, N_POINTS, S = 32, 64, 10


def make_obs(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"images": rng.integers(0, 256, (len(CAMERAS), 3, IMG, IMG), dtype=np.uint8),
            "point_cloud": rng.uniform(-1, 1, (N_POINTS, 3)).astype(np.float32),
            "proprio": rng.normal(size=S).astype(np.float32)}


def client_frame(payload: bytes, length: int | None = None) -> bytes:
    """A masked binary client frame, built by hand: the mask key is zero, so no GIL-holding XOR pass is needed
    to send it, and ``length`` may claim more bytes than ``payload`` holds."""
    n = len(payload) if length is None else length
    return b"\x82\xff" + n.to_bytes(8, "big") + b"\0\0\0\0" + payload
