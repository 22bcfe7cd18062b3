"""The batch schema every policy, dataset, env wrapper and the server share, and its validation.

A batch is a plain ``dict[str, torch.Tensor]`` (LeRobot style) in robot units; policies normalise inside.

=================  ==================  ========  =============================================
key                shape               dtype     meaning
=================  ==================  ========  =============================================
point_cloud        (B, N, 3)           float     points in the robot base frame, metres
point_rgb          (B, N, 3)           float     optional colours in [0, 1]
point_mask         (B, N)              bool      optional, True = real point (False = padding)
images             (B, V, 3, H, W)     uint8     V camera views, in ``spec.cameras`` order
depth              (B, V, H, W)        float     optional, metres, 0 = invalid
intrinsics         (B, V, 3, 3)        float     optional, pinhole K for the H x W images
cam_to_base        (B, V, 4, 4)        float     optional, camera (OpenCV convention) to base frame
proprio            (B, S)              float     proprioception
action_history     (B, H, A)           float     the last H executed actions, oldest first
history_mask       (B, H)              bool      optional, True = real past action
actions            (B, Tp, A)          float     training target only
action_mask        (B, Tp)             bool      optional, True = real future action (False = padding)
=================  ==================  ========  =============================================
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

Batch = dict[str, torch.Tensor]

OBS_KEYS = ("point_cloud", "point_rgb", "point_mask", "images", "depth", "intrinsics", "cam_to_base",
            "proprio", "action_history", "history_mask")
TARGET_KEYS = ("actions", "action_mask")
BOOL_KEYS = ("point_mask", "history_mask", "action_mask")


@dataclass(frozen=True)
class BatchSpec:
    """What a policy expects; ``None`` means "any size"."""

    action_dim: int
    horizon: int
    history: int
    proprio_dim: int | None = None
    cameras: tuple[str, ...] = ()
    needs_points: bool = True
    needs_images: bool = True


def _check_shape(key: str, t: torch.Tensor, expect: tuple) -> None:
    ok = t.dim() == len(expect) and all(e is None or s == e for s, e in zip(t.shape, expect))
    if not ok:
        want = "(" + ", ".join("*" if e is None else str(e) for e in expect) + ")"
        raise ValueError(f"batch[{key!r}] has shape {tuple(t.shape)}, expected {want}")


def _check_finite(key: str, t: torch.Tensor) -> None:
    if t.is_floating_point() and not torch.isfinite(t).all():
        raise ValueError(f"batch[{key!r}] contains NaN or Inf")


def validate_batch(batch: Batch, spec: BatchSpec, *, train: bool = False) -> int:
    """Raise ``ValueError`` naming the first bad field; return the batch size."""
    if not isinstance(batch, dict):
        raise ValueError(f"batch must be a dict of tensors, got {type(batch).__name__}")
    required = ["proprio", "action_history"]
    required += ["point_cloud"] if spec.needs_points else []
    required += ["images"] if spec.needs_images else []
    required += ["actions"] if train else []
    for key in required:
        if key not in batch:
            raise ValueError(f"batch is missing required field {key!r}")
    for key, t in batch.items():
        if key in OBS_KEYS + TARGET_KEYS and not isinstance(t, torch.Tensor):
            raise ValueError(f"batch[{key!r}] must be a torch.Tensor, got {type(t).__name__}")
    B = batch["proprio"].shape[0] if batch["proprio"].dim() == 2 else None
    if B is None:
        raise ValueError(f"batch['proprio'] has shape {tuple(batch['proprio'].shape)}, expected (B, S)")
    A, H, Tp = spec.action_dim, spec.history, spec.horizon
    V = len(spec.cameras) or None
    shapes = {
        "proprio": (B, spec.proprio_dim),
        "action_history": (B, H, A),
        "history_mask": (B, H),
        "actions": (B, Tp, A),
        "action_mask": (B, Tp),
        "point_cloud": (B, None, 3),
        "images": (B, V, 3, None, None),
    }
    if "point_cloud" in batch:
        N = batch["point_cloud"].shape[1] if batch["point_cloud"].dim() == 3 else None
        shapes.update(point_rgb=(B, N, 3), point_mask=(B, N))
    if "images" in batch and batch["images"].dim() == 5:
        _, V, _, Hi, Wi = batch["images"].shape
        shapes.update(depth=(B, V, Hi, Wi), intrinsics=(B, V, 3, 3), cam_to_base=(B, V, 4, 4))
    for key, expect in shapes.items():
        if key in batch:
            _check_shape(key, batch[key], expect)
            _check_finite(key, batch[key])
    if "images" in batch and batch["images"].dtype != torch.uint8:
        raise ValueError(f"batch['images'] must be uint8 (0-255), got {batch['images'].dtype}")
    for key in BOOL_KEYS:
        if key in batch and batch[key].dtype != torch.bool:
            raise ValueError(f"batch[{key!r}] must be bool, got {batch[key].dtype}")
    if "point_cloud" in batch:
        mask = batch.get("point_mask")
        n_valid = mask.sum(1) if mask is not None else torch.full((B,), batch["point_cloud"].shape[1])
        if (n_valid == 0).any():
            raise ValueError("batch['point_cloud'] is empty (no valid points) for sample(s) "
                             f"{torch.nonzero(n_valid == 0).flatten().tolist()}")
    return B


def batch_to(batch: Batch, device: torch.device | str) -> Batch:
    """A new dict with every tensor on ``device`` (the input is left untouched)."""
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
