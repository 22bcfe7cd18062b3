"""Turn one decoded request (numpy arrays, no batch dim) into a validated batch of one for the policy."""

from __future__ import annotations

import numpy as np
import torch

from incom.batch import OBS_KEYS, Batch
from incom.data.pointcloud import fuse_views
from incom.history import ActionHistory

PER_CAMERA_KEYS = ("images", "depth", "intrinsics", "cam_to_base")
CONTROL_KEYS = ("executed_actions", "reset")
SERVER_KEYS = ("action_history", "history_mask")  # the server owns these (per connection)
IMAGE_KEYS, POINT_KEYS = ("images", "depth"), ("point_cloud", "point_rgb", "point_mask")


def largest_obs_bytes(n_cameras: int, side: int, n_points: int, proprio_dim: int, action_dim: int) -> int:
    """Bytes of the largest valid request (the server's frame cap is derived from it).

    Counted: ``side`` x ``side`` uint8 RGB + float32 depth per camera, ``n_points`` float32 points + colours +
    mask, float64 camera matrices and proprio, 1024 float64 executed actions.
    """
    cams = n_cameras * (side * side * (3 + 4) + (9 + 16) * 8)
    return cams + n_points * (2 * 3 * 4 + 1) + proprio_dim * 8 + 1024 * action_dim * 8


def _check_size(key: str, value, max_side: int | None, max_points: int | None) -> None:
    """Refuse oversized images / clouds before copying them (an array, or a ``{camera: array}`` map)."""
    for arr in value.values() if isinstance(value, dict) else (value,):
        shape = getattr(arr, "shape", ())
        if max_side and key in IMAGE_KEYS and len(shape) >= 2 and max(shape[-2:]) > max_side:
            raise ValueError(f"obs[{key!r}] has shape {shape}: images are limited to {max_side} px a side")
        if max_points and key in POINT_KEYS and len(shape) >= 1 and shape[0] > max_points:
            raise ValueError(f"obs[{key!r}] has {shape[0]} points, more than the limit {max_points}; "
                             "subsample to the metadata's n_points")


def _stack_cameras(key: str, value, cameras: tuple[str, ...]) -> np.ndarray:
    """A ``{camera: array}`` dict -> one array in ``cameras`` order; an array passes through."""
    if not isinstance(value, dict):
        return value
    missing = [c for c in cameras if c not in value]
    if missing:
        raise ValueError(f"obs[{key!r}] is missing camera(s) {missing}; got {sorted(value)}")
    return np.stack([np.asarray(value[c]) for c in cameras])


def _to_tensor(key: str, value) -> torch.Tensor:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"obs[{key!r}] must be a numpy array, got {type(value).__name__}")  # noqa: TRY004
    if value.dtype.kind not in "biuf":
        raise ValueError(f"obs[{key!r}] has unsupported dtype {value.dtype}")
    t = torch.from_numpy(np.array(value))  # copy: received buffers are read-only
    return t.float() if t.is_floating_point() and t.dtype != torch.float32 else t


def build_batch(obs, history: ActionHistory, cameras: tuple[str, ...], *, n_points: int,
                needs_points: bool, seed: int = 0, max_side: int | None = None,
                max_points: int | None = None) -> Batch:
    """Request dict -> batch with batch dim 1; raises ValueError naming the bad field.

    Per-camera fields may be a ``(V, ...)`` array in ``cameras`` order or a ``{camera: array}`` dict. When the
    policy needs points and the request has none, they are fused from depth + intrinsics + cam_to_base.
    ``max_side`` / ``max_points`` (None: no limit) cap image sides and cloud sizes, checked before any copy.
    """
    if not isinstance(obs, dict):
        raise ValueError(f"request must be a map of arrays, got {type(obs).__name__}")  # noqa: TRY004
    unknown = sorted(set(obs) - set(OBS_KEYS) - set(CONTROL_KEYS))
    if unknown:
        raise ValueError(f"request has unknown field(s) {unknown}; known: {sorted(OBS_KEYS + CONTROL_KEYS)}")
    for key in SERVER_KEYS:
        if key in obs:
            raise ValueError(f"request must not carry {key!r}: the server keeps the history "
                             "(send 'executed_actions' instead)")
    batch = {}
    for key, value in obs.items():
        if key in CONTROL_KEYS:
            continue
        _check_size(key, value, max_side, max_points)
        if key in PER_CAMERA_KEYS:
            value = _stack_cameras(key, value, cameras)
        batch[key] = _to_tensor(key, value)
    if needs_points and "point_cloud" not in batch:
        batch.update(_fuse(batch, n_points, seed))
    hist, mask = history.arrays()
    batch["action_history"], batch["history_mask"] = torch.from_numpy(hist), torch.from_numpy(mask)
    return {k: v.unsqueeze(0) for k, v in batch.items()}


def _fuse(batch: Batch, n_points: int, seed: int) -> Batch:
    need = [k for k in ("depth", "intrinsics", "cam_to_base") if k not in batch]
    if need:
        raise ValueError(f"request has no 'point_cloud' and lacks {need} to compute one from depth")
    depth = batch["depth"]
    if depth.dim() != 3 or not torch.isfinite(depth).all():
        raise ValueError(f"obs['depth'] must be finite (V, H, W) metres, got shape {tuple(depth.shape)}")
    g = torch.Generator().manual_seed(seed)
    try:
        return fuse_views(depth, batch["intrinsics"].float(), batch["cam_to_base"].float(), n_points,
                          rgb=batch.get("images"), generator=g)
    except RuntimeError as e:  # broadcasting errors from mismatched per-camera shapes
        raise ValueError(f"cannot fuse a point cloud from depth/intrinsics/cam_to_base: {e}") from e
