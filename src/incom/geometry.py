"""Camera and pose geometry shared by the model, datasets, envs and the server (imports numpy and torch only).

Conventions: cameras use OpenCV axes (x right, y down, z forward); ``cam_to_base`` maps camera to robot base
frame; depth is metres with 0 = invalid. Pose helpers (numpy, float64) place ManiSkill cameras in the base
frame; back-projection and view fusion (torch) turn depth into base-frame points.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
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


SAMPLERS = ("uniform", "voxel", "fps")
_warned_crop = []  # a crop that leaves nothing is warned about once per process, not every frame


@dataclass(frozen=True)
class PointSampling:
    """Which depth pixels become a frame's points: one definition for datasets, evaluation and the server.

    ``max_depth``: pixels at or beyond it (metres along the ray) are dropped. ``min_z``: points at or below
    this base-frame height are dropped (ground removal; None = keep). ``crop``: the base-frame box (x0, x1,
    y0, y1, z0, z1) kept (None = no box). ``sampler``: ``uniform`` = a random subset of the kept pixels;
    ``voxel`` = one random point per ``grid``-metre voxel, then a random subset of those voxels (a small
    object's few pixels then weigh as much as a wall's many); ``fps`` = the voxel points thinned by farthest
    point sampling (DP3's choice), from a random start.
    """

    max_depth: float = 4.0
    min_z: float | None = None
    crop: tuple[float, float, float, float, float, float] | None = None
    sampler: str = "uniform"
    grid: float = 0.02

    def __post_init__(self):
        if self.sampler not in SAMPLERS:
            raise ValueError(f"PointSampling.sampler must be one of {SAMPLERS}, got {self.sampler!r}")
        if not (self.max_depth > 0 and self.grid > 0):
            raise ValueError(f"PointSampling.max_depth and grid must be > 0, "
                             f"got {self.max_depth}, {self.grid}")
        c = self.crop
        if c is not None and (len(c) != 6 or not all(c[i] < c[i + 1] for i in (0, 2, 4))):
            raise ValueError(f"PointSampling.crop must be (x0, x1, y0, y1, z0, z1) with x0 < x1, y0 < y1, "
                             f"z0 < z1 (metres, base frame), got {c}")

    def keep(self, pts: torch.Tensor) -> torch.Tensor:
        """(M, 3) base-frame points -> (M,) bool: inside the crop box and above ``min_z``."""
        ok = torch.ones(pts.shape[0], dtype=torch.bool, device=pts.device)
        if self.min_z is not None:
            ok &= pts[:, 2] > self.min_z
        if self.crop is not None:
            box = torch.tensor(self.crop, dtype=pts.dtype).reshape(3, 2)
            ok &= ((pts >= box[:, 0]) & (pts <= box[:, 1])).all(dim=1)
        return ok


def _pixel_points(depth: torch.Tensor, intrinsics: torch.Tensor, cam_to_base: torch.Tensor,
                  idx: torch.Tensor) -> torch.Tensor:
    """Back-project only the chosen flat pixel indices of (V, H, W) depth to base-frame points."""
    H, W = depth.shape[1:]
    view, pix = idx // (H * W), idx % (H * W)
    u, v = (pix % W).to(depth.dtype) + 0.5, (pix // W).to(depth.dtype) + 0.5
    K, T = intrinsics[view], cam_to_base[view]
    z = depth.reshape(-1)[idx]
    cam = torch.stack(((u - K[:, 0, 2]) / K[:, 0, 0] * z, (v - K[:, 1, 2]) / K[:, 1, 1] * z, z), dim=-1)
    return (T[:, :3, :3] @ cam.unsqueeze(-1)).squeeze(-1) + T[:, :3, 3]


def _one_per_voxel(pts: torch.Tensor, grid: float, generator: torch.Generator | None) -> torch.Tensor:
    """Indices of one random point in each occupied ``grid`` voxel (in random order)."""
    _, inverse = torch.unique(torch.floor(pts / grid).to(torch.int64), dim=0, return_inverse=True)
    prio = torch.randperm(pts.shape[0], generator=generator)  # the point of lowest priority represents it
    first = torch.full((int(inverse.max()) + 1,), pts.shape[0], dtype=torch.int64)
    first.scatter_reduce_(0, inverse, prio, reduce="amin")
    return torch.argsort(prio)[first][torch.randperm(first.numel(), generator=generator)]


def farthest_points(pts: torch.Tensor, k: int, start: int = 0) -> torch.Tensor:
    """Indices of ``k`` of (M, 3) points chosen greedily, each the farthest from those already chosen.

    numpy with preallocated buffers: one pass per chosen point, so per-op overhead (torch's) dominates."""
    k = min(k, pts.shape[0])
    x, y, z = (np.ascontiguousarray(c, dtype=np.float32) for c in pts.detach().cpu().numpy().T)
    chosen = np.empty(k, np.int64)
    dist = np.full(x.shape[0], np.inf, np.float32)
    d, t = np.empty_like(dist), np.empty_like(dist)
    last = start
    for i in range(k):
        chosen[i] = last
        np.subtract(x, x[last], out=d)
        np.multiply(d, d, out=d)
        for axis in (y, z):
            np.subtract(axis, axis[last], out=t)
            d += np.multiply(t, t, out=t)
        np.minimum(dist, d, out=dist)
        last = int(dist.argmax())
    return torch.from_numpy(chosen)


def _select(pts: torch.Tensor, n_points: int, sampling: PointSampling,
            generator: torch.Generator | None) -> torch.Tensor:
    """Indices (into ``pts``) of at most ``n_points`` points chosen by ``sampling.sampler``."""
    if pts.shape[0] <= n_points and sampling.sampler == "uniform":
        return torch.arange(pts.shape[0])
    if sampling.sampler == "uniform":
        return torch.randperm(pts.shape[0], generator=generator)[:n_points]
    reps = _one_per_voxel(pts, sampling.grid, generator)
    if sampling.sampler == "voxel" or reps.numel() <= n_points:
        return reps[:n_points]
    return reps[farthest_points(pts[reps], n_points)]  # reps is in random order: a random start


def fuse_views(depth: torch.Tensor, intrinsics: torch.Tensor, cam_to_base: torch.Tensor, n_points: int, *,
               rgb: torch.Tensor | None = None, sampling: PointSampling | None = None,
               generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Fuse V views of one frame into ``n_points`` base-frame points chosen by ``sampling`` (padded, masked).

    depth (V, H, W) metres (0 = invalid), rgb (V, 3, H, W) uint8 or None. Returns point_cloud (N, 3),
    point_rgb (N, 3) in [0, 1] and point_mask (N,). The default ``PointSampling()`` is a uniform random
    subset of the valid pixels (what DSPv2/MS-HAB-style pipelines do); pass a seeded ``generator`` for
    determinism. A crop or ``min_z`` that leaves no point falls back to every valid pixel, with a warning
    (an empty frame would stop the policy); no valid pixel at all gives an all-False mask, which the
    policies refuse with a clear error.
    """
    if depth.dim() != 3:
        raise ValueError(f"depth must be (V, H, W), got {tuple(depth.shape)}")
    sampling = sampling or PointSampling()
    idx = torch.nonzero(((depth > 0) & (depth < sampling.max_depth)).reshape(-1)).flatten()
    if sampling == PointSampling(max_depth=sampling.max_depth):  # uniform: project only the chosen pixels
        idx = idx[_select(idx, n_points, sampling, generator)]
        pts = _pixel_points(depth, intrinsics, cam_to_base, idx)
    else:
        pts = _pixel_points(depth, intrinsics, cam_to_base, idx)
        keep = sampling.keep(pts)
        if keep.any() or not idx.numel():
            idx, pts = idx[keep], pts[keep]
        elif not _warned_crop:
            _warned_crop.append(True)
            warnings.warn(f"PointSampling {sampling} leaves no point of a frame with {idx.numel()} valid "
                          "pixels: using them all (warned once)", stacklevel=2)
        if pts.shape[0]:
            chosen = _select(pts, n_points, sampling, generator)
            idx, pts = idx[chosen], pts[chosen]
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
