"""The server's side of a request: control fields, the history it keeps, and size caps (before any copy).

Turning the observation into a batch is shared with evaluation: ``incom.observation.observation_to_batch``.
"""

from __future__ import annotations

from incom.observation import HISTORY_KEYS

CONTROL_KEYS = ("executed_actions", "reset")
IMAGE_KEYS, POINT_KEYS = ("images", "depth"), ("point_cloud", "point_rgb", "point_mask")


def largest_obs_bytes(n_cameras: int, side: int, n_points: int, proprio_dim: int, action_dim: int) -> int:
    """Bytes of the largest valid request (the server's frame cap is derived from it).

    Counted: ``side`` x ``side`` uint8 RGB + float32 depth per camera, ``n_points`` float32 points + colours +
    mask, float64 camera matrices and proprio, 1024 float64 executed actions.
    """
    cams = n_cameras * (side * side * (3 + 4) + (9 + 16) * 8)
    return cams + n_points * (2 * 3 * 4 + 1) + proprio_dim * 8 + 1024 * action_dim * 8


def request_observation(msg: dict, *, max_side: int | None, max_points: int | None) -> dict:
    """The observation part of a request map: control fields dropped, history fields refused (the server
    keeps the history), images and clouds capped (``max_side`` / ``max_points``; None: no limit)."""
    for key in HISTORY_KEYS:
        if key in msg:
            raise ValueError(f"request must not carry {key!r}: the server keeps the history "
                             "(send 'executed_actions' instead)")
    obs = {k: v for k, v in msg.items() if k not in CONTROL_KEYS}
    for key, value in obs.items():
        _check_size(key, value, max_side, max_points)
    return obs


def _check_size(key: str, value, max_side: int | None, max_points: int | None) -> None:
    """Refuse oversized images / clouds before copying them (an array, or a ``{camera: array}`` map)."""
    for arr in value.values() if isinstance(value, dict) else (value,):
        shape = getattr(arr, "shape", ())
        if max_side and key in IMAGE_KEYS and len(shape) >= 2 and max(shape[-2:]) > max_side:
            raise ValueError(f"obs[{key!r}] has shape {shape}: images are limited to {max_side} px a side")
        if max_points and key in POINT_KEYS and len(shape) >= 1 and shape[0] > max_points:
            raise ValueError(f"obs[{key!r}] has {shape[0]} points, more than the limit {max_points}; "
                             "subsample to the metadata's n_points")
