"""Depth images -> a fixed-size point cloud in the robot base frame (shared by envs, datasets, the server)."""

from __future__ import annotations

import torch


def backproject(depth: torch.Tensor, intrinsics: torch.Tensor, cam_to_base: torch.Tensor) -> torch.Tensor:
    """(..., H, W) depth in metres, (..., 3, 3) K, (..., 4, 4) OpenCV camera->base -> (..., H, W, 3) points."""
    H, W = depth.shape[-2:]
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype, device=depth.device) + 0.5,
                          torch.arange(W, dtype=depth.dtype, device=depth.device) + 0.5, indexing="ij")
    fx, fy = intrinsics[..., 0, 0, None, None], intrinsics[..., 1, 1, None, None]
    cx, cy = intrinsics[..., 0, 2, None, None], intrinsics[..., 1, 2, None, None]
    cam = torch.stack(((u - cx) / fx * depth, (v - cy) / fy * depth, depth), dim=-1)
    R, t = cam_to_base[..., None, None, :3, :3], cam_to_base[..., None, None, :3, 3]
    return (R @ cam.unsqueeze(-1)).squeeze(-1) + t


def fuse_views(depth: torch.Tensor, intrinsics: torch.Tensor, cam_to_base: torch.Tensor, n_points: int, *,
               rgb: torch.Tensor | None = None, max_depth: float = 4.0, generator: torch.Generator | None = None,
               ) -> dict[str, torch.Tensor]:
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
