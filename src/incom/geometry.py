"""Camera and pose geometry shared by the model, datasets, envs and the server (imports numpy and torch only).

Conventions: cameras use OpenCV axes (x right, y down, z forward); ``cam_to_base`` maps camera to robot base
frame; depth is metres with 0 = invalid. Pose helpers (numpy, float64) place ManiSkill cameras in the base
frame; back-projection and view fusion (torch) turn depth into base-frame points.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch


def backproject(depth: torch.Tensor, intrinsics: torch.Tensor, cam_to_base: torch.Tensor) -> torch.Tensor:
    """(..., H, W) depth in metres, (..., 3, 3) K, (..., 4, 4) OpenCV camera->base -> (..., H, W, 3)
    points."""
    H, W = depth.shape[-2:]
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype, device=depth.device) + 0.5,
                          torch.arange(W, dtype=depth.dtype, device=depth.device) + 0.5, indexing="ij")
    fx, fy = intrinsics[..., 0, 0, None, None], intrinsics[..., 1, 1, None, None]
    cx, cy = intrinsics[..., 0, 2, None, None], intrinsics[..., 1, 2, None, None]
    cam = torch.stack(((u - cx) / fx * depth, (v - cy) / fy * depth, depth), dim=-1)
    R, t = cam_to_base[..., None, None, :3, :3], cam_to_base[..., None, None, :3, 3]
    return (R @ cam.unsqueeze(-1)).squeeze(-1) + t


def fuse_views(depth: torch.Tensor, intrinsics: torch.Tensor, cam_to_base: torch.Tensor, n_points: int, *,
               rgb: torch.Tensor | None = None, max_depth: float = 4.0,
               generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Fuse V views of one frame into ``n_points`` points (random subset of valid pixels, padded with a mask).

    depth (V, H, W) metres (0 = invalid), rgb (V, 3, H, W) uint8 or None. Returns point_cloud (N, 3),
    point_rgb (N, 3) in [0, 1] and point_mask (N,). Random subsampling (uniform over valid pixels) is what
    DSPv2/MS-HAB-style pipelines do; pass a seeded ``generator`` for determinism.
    """
    if depth.dim() != 3:
        raise ValueError(f"depth must be (V, H, W), got {tuple(depth.shape)}")
    H, W = depth.shape[1:]
    valid = ((depth > 0) & (depth < max_depth)).reshape(-1)
    idx = torch.nonzero(valid).flatten()
    if idx.numel() > n_points:
        idx = idx[torch.randperm(idx.numel(), generator=generator)[:n_points]]
    # Back-project only the chosen pixels: same points as projecting the whole image, a fraction of the cost.
    view, pix = idx // (H * W), idx % (H * W)
    u, v = (pix % W).to(depth.dtype) + 0.5, (pix // W).to(depth.dtype) + 0.5
    K, T = intrinsics[view], cam_to_base[view]
    z = depth.reshape(-1)[idx]
    cam = torch.stack(((u - K[:, 0, 2]) / K[:, 0, 0] * z, (v - K[:, 1, 2]) / K[:, 1, 1] * z, z), dim=-1)
    pts = (T[:, :3, :3] @ cam.unsqueeze(-1)).squeeze(-1) + T[:, :3, 3]
    out_pts = torch.zeros(n_points, 3, dtype=depth.dtype)
    out_rgb = torch.zeros(n_points, 3, dtype=depth.dtype)
    mask = torch.zeros(n_points, dtype=torch.bool)
    k = idx.numel()
    out_pts[:k] = pts
    mask[:k] = True
    if rgb is not None:
        colours = rgb.permute(0, 2, 3, 1).reshape(-1, 3).to(depth.dtype) / 255.0
        out_rgb[:k] = colours[idx]
    return {"point_cloud": out_pts, "point_rgb": out_rgb, "point_mask": mask}


def camera_rig(B: int, V: int, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Intrinsics (90° FOV) and cam_to_base (OpenCV axes) for V cameras 1.2 m up, looking forward and down.

    A plausible head-camera rig for example and synthetic observations (no calibration of a real robot).
    """
    f = W / 2 / math.tan(math.radians(45))
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    # OpenCV camera: x right, y down, z forward -> base: x forward, y left, z up; then tilt 30° down.
    R0 = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    tilt = math.radians(30)
    Ry = torch.tensor([[math.cos(tilt), 0, math.sin(tilt)], [0, 1, 0], [-math.sin(tilt), 0, math.cos(tilt)]])
    T = torch.eye(4)
    T[:3, :3] = Ry @ R0
    T[:3, 3] = torch.tensor([0.0, 0.0, 1.2])
    rigs = []
    for v in range(V):
        Tv = T.clone()
        Tv[1, 3] = 0.1 * v  # views side by side
        rigs.append(Tv)
    return K.expand(B, V, 3, 3).clone(), torch.stack(rigs).expand(B, V, 4, 4).clone()


def root_pose_matrix(root_pose: Any) -> np.ndarray:
    """(4, 4) from a (4, 4) matrix or a ManiSkill (7,) pose p (xyz) + q (wxyz), optional batch dim 1."""
    a = root_pose.detach().cpu().numpy() if isinstance(root_pose, torch.Tensor) else np.asarray(root_pose)
    a = a.astype(np.float64).reshape(-1)
    if a.size == 16:
        return a.reshape(4, 4)
    if a.size != 7:
        raise ValueError(f"root_pose must be (4, 4) or (7,) p+wxyz, got {np.shape(root_pose)}")
    w, x, y, z = a[3:] / np.linalg.norm(a[3:])
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = a[:3]
    return T


def base_pose_matrix(qpos: np.ndarray, root_pose: Any = None) -> np.ndarray:
    """(4, 4) base -> world: the articulation root (identity if None) times the base joints
    (x, y, yaw) = qpos[:3]."""
    x, y, yaw = (float(v) for v in qpos[:3])
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = (x, y)
    return T if root_pose is None else root_pose_matrix(root_pose) @ T


def camera_to_base(extrinsic_cv: np.ndarray, qpos: np.ndarray, root_pose: Any = None) -> np.ndarray:
    """(4, 4) OpenCV camera -> base from the (3, 4) world -> camera extrinsic and the base pose."""
    world_to_cam = np.eye(4)
    world_to_cam[:3, :] = extrinsic_cv
    return np.linalg.inv(base_pose_matrix(qpos, root_pose)) @ np.linalg.inv(world_to_cam)
