"""Synthetic batches in the shared schema, for tests and benchmarks (no simulator, no files)."""

from __future__ import annotations

import math

import torch

from incom.batch import Batch


def camera_rig(B: int, V: int, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Intrinsics (90° FOV) and cam_to_base (OpenCV axes) for V cameras 1.2 m up, looking forward and down."""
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


def random_batch(B: int = 2, *, N: int = 256, V: int = 2, img: int = 56, A: int = 13, S: int = 32,
                 H: int = 8, Tp: int = 8, seed: int = 0, with_targets: bool = True) -> Batch:
    g = torch.Generator().manual_seed(seed)
    K, cam_to_base = camera_rig(B, V, img, img)
    batch = {
        "point_cloud": torch.rand(B, N, 3, generator=g) * torch.tensor([2.0, 2.0, 1.5]) - torch.tensor([0, 1.0, 0]),
        "point_rgb": torch.rand(B, N, 3, generator=g),
        "point_mask": torch.ones(B, N, dtype=torch.bool),
        "images": torch.randint(0, 256, (B, V, 3, img, img), generator=g, dtype=torch.uint8),
        "depth": 0.5 + 2.0 * torch.rand(B, V, img, img, generator=g),
        "intrinsics": K,
        "cam_to_base": cam_to_base,
        "proprio": torch.randn(B, S, generator=g),
        "action_history": torch.rand(B, H, A, generator=g) * 2 - 1,
        "history_mask": torch.ones(B, H, dtype=torch.bool),
    }
    batch["point_mask"][:, N - N // 8:] = False  # some padding, as real clouds have
    batch["history_mask"][0, : H // 2] = False  # an episode start
    if with_targets:
        batch["actions"] = torch.rand(B, Tp, A, generator=g) * 2 - 1
        batch["action_mask"] = torch.ones(B, Tp, dtype=torch.bool)
    return batch
