"""One raw observation (numpy arrays, no batch dim) + the executed-action history -> a batch of one.

Shared by evaluation (env observations) and the policy server (decoded requests), so that both hand a policy
the same tensors for the same observation.
"""

from __future__ import annotations

import numpy as np
import torch

from incom.batch import OBS_KEYS, Batch, BatchSpec
from incom.geometry import fuse_views
from incom.history import ActionHistory

PER_CAMERA_KEYS = ("images", "depth", "intrinsics", "cam_to_base")
HISTORY_KEYS = ("action_history", "history_mask")  # from the ActionHistory, never from the observation
OBSERVATION_KEYS = tuple(k for k in OBS_KEYS if k not in HISTORY_KEYS)
FUSE_SEED = 0  # fixed: one observation always fuses to the same cloud


def observation_to_batch(obs, history: ActionHistory, spec: BatchSpec, *,
                         device: torch.device | str = "cpu") -> Batch:
    """``obs`` (a map of ``OBSERVATION_KEYS`` fields) + ``history`` -> a batch of one on ``device``.

    Choices: fields must be numpy arrays (unknown or history fields are refused: the history comes from
    ``history``); arrays are copied (received buffers may be read-only) and floats become float32, the
    schema's (policies cast to their own dtype). Per-camera fields may be a ``(V, ...)`` array in
    ``spec.cameras`` order or a ``{camera: array}`` map. When ``spec.needs_points`` and ``obs`` has no
    ``point_cloud``, ``spec.cloud_points`` points are fused from depth + intrinsics + cam_to_base by
    ``spec.sampling``. Raises
    ValueError naming the bad field; the batch schema itself is left to ``Policy.validate``.
    """
    _check_fields(obs)
    batch = {}
    for key, value in obs.items():
        if key in PER_CAMERA_KEYS:
            value = _stack_cameras(key, value, spec.cameras)
        batch[key] = _to_tensor(key, value)
    if spec.needs_points and "point_cloud" not in batch:
        batch.update(_fuse(batch, spec.cloud_points, spec))
    actions, mask = history.arrays()
    batch["action_history"], batch["history_mask"] = torch.from_numpy(actions), torch.from_numpy(mask)
    return {k: v.unsqueeze(0).to(device) for k, v in batch.items()}


def _check_fields(obs) -> None:
    if not isinstance(obs, dict):
        raise ValueError(f"observation must be a map of arrays, got {type(obs).__name__}")  # noqa: TRY004
    for key in HISTORY_KEYS:
        if key in obs:
            raise ValueError(f"observation must not carry {key!r}: it comes from the executed-action history")
    unknown = sorted(set(obs) - set(OBSERVATION_KEYS))
    if unknown:
        raise ValueError(f"observation has unknown field(s) {unknown}; known: {sorted(OBSERVATION_KEYS)}")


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


def _fuse(batch: Batch, n_points: int, spec: BatchSpec) -> Batch:
    need = [k for k in ("depth", "intrinsics", "cam_to_base") if k not in batch]
    if need:
        raise ValueError(f"observation has no 'point_cloud' and lacks {need} to compute one from depth")
    depth = batch["depth"]
    if depth.dim() != 3 or not torch.isfinite(depth).all():
        raise ValueError(f"obs['depth'] must be finite (V, H, W) metres, got shape {tuple(depth.shape)}")
    g = torch.Generator().manual_seed(FUSE_SEED)
    try:
        return fuse_views(depth, batch["intrinsics"].float(), batch["cam_to_base"].float(), n_points,
                          rgb=batch.get("images"), sampling=spec.sampling, generator=g)
    except RuntimeError as e:  # broadcasting errors from mismatched per-camera shapes
        raise ValueError(f"cannot fuse a point cloud from depth/intrinsics/cam_to_base: {e}") from e
