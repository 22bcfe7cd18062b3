"""A soft keypoint over the point cloud: where in the scene one thing is, read from every point.

A per-point MLP of (rgb, xyz) scores each point; the keypoint is the softmax-weighted mean of the points, so
the answer is a place in metres by construction and no token cap stands between the object and the readout
(the voxel tokens keep 32 a level). Trained to a privileged position (``InComConfig.keypoint_target``).
"""

from __future__ import annotations

import torch
from torch import nn

UNIT = 0.1  # m: the keypoint's loss and the head's copy of it are in units of 10 cm from the demos' centre


class PointKeypoint(nn.Module):
    """(points, colours, mask) -> (B, 3) soft keypoint. Inputs are scaled to about unit range (colours
    (rgb - 0.5) * 4, positions / 2 m): raw colours beside metres learnt the place_wide disc ~4x slower."""

    def __init__(self, use_rgb: bool = True, hidden: int = 64):
        super().__init__()
        self.use_rgb = use_rgb
        self.score = nn.Sequential(nn.Linear(6 if use_rgb else 3, hidden), nn.GELU(),
                                   nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, 1))

    def forward(self, xyz: torch.Tensor, rgb: torch.Tensor | None, mask: torch.Tensor) -> torch.Tensor:
        feats = xyz / 2
        if self.use_rgb:
            feats = torch.cat(((rgb - 0.5) * 4, feats), -1)
        weights = self.score(feats)[..., 0].masked_fill(~mask, float("-inf")).softmax(-1)
        return (weights[..., None] * xyz).sum(1)
