"""A small ResNet for RGB-D views (plain torch; torchvision can't be installed here) and its poolings.

GroupNorm replaces BatchNorm, as Diffusion Policy does for its from-scratch vision encoders; depth is the
fourth input channel. Trained from scratch: no ImageNet weights are available offline.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from incom.config import TypedConfig, ranged


@dataclass
class ResNetConfig(TypedConfig):
    widths: tuple[int, ...] = ranged((64, 128, 256, 512), lo=1)  # ResNet-18
    blocks: tuple[int, ...] = ranged((2, 2, 2, 2), lo=1)
    image_size: int = ranged(128, lo=1)  # views are resized to image_size² (Fetch's cameras are 128²)
    stem_pool: bool = True  # ResNet's 3x3/2 max-pool after the 7x7/2 stem
    depth_max: float = ranged(4.0, lo=0, lo_open=True)  # metres mapped to 1.0; farther is clamped
    groups: int = ranged(8, lo=1)  # GroupNorm groups


def rgbd_views(images: torch.Tensor, depth: torch.Tensor | None, size: int, depth_max: float) -> torch.Tensor:
    """uint8 (B,V,3,H,W) + metres (B,V,H,W) or None (-> zeros, "no depth") to float (B,V,4,size,size).

    RGB goes to [-1, 1], depth to [0, 1]; depth is resized with nearest so invalid zeros don't bleed.
    """
    B, V, _, H, W = images.shape
    rgb = images.reshape(B * V, 3, H, W).float() / 127.5 - 1.0
    d = (torch.zeros(B * V, 1, H, W, device=images.device) if depth is None
         else depth.reshape(B * V, 1, H, W).float())
    d = (d / depth_max).clamp(0.0, 1.0)
    if (H, W) != (size, size):
        rgb = F.interpolate(rgb, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
        d = F.interpolate(d, size=(size, size), mode="nearest")
    return torch.cat([rgb, d], dim=1).reshape(B, V, 4, size, size)


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int, groups: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = nn.GroupNorm(groups, c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = nn.GroupNorm(groups, c_out)
        self.skip = (nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.GroupNorm(groups, c_out))
                     if stride != 1 or c_in != c_out else nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(h)) + self.skip(x))


class RGBDResNet(nn.Module):
    """(N, 4, S, S) -> feature map (N, widths[-1], S/32, S/32) with the stem pool (S/16 without)."""

    def __init__(self, cfg: ResNetConfig, in_channels: int = 4):
        super().__init__()
        if len(cfg.widths) != len(cfg.blocks) or not cfg.widths:
            raise ValueError(f"ResNetConfig: widths {cfg.widths} and blocks {cfg.blocks} must be non-empty, "
                             "same length")
        w0 = cfg.widths[0]
        stem = [nn.Conv2d(in_channels, w0, 7, 2, 3, bias=False), nn.GroupNorm(cfg.groups, w0), nn.ReLU()]
        self.stem = nn.Sequential(*stem, *([nn.MaxPool2d(3, 2, 1)] if cfg.stem_pool else []))
        layers, c_in = [], w0
        for i, (w, n) in enumerate(zip(cfg.widths, cfg.blocks)):
            for j in range(n):
                layers.append(BasicBlock(c_in, w, 2 if (j == 0 and i > 0) else 1, cfg.groups))
                c_in = w
        self.layers = nn.Sequential(*layers)
        self.out_channels = c_in

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(self.stem(x))


class SpatialSoftmax(nn.Module):
    """Keypoints (robomimic): 1x1 conv to K maps, spatial softmax, expected (x, y) in [-1, 1] -> (N, 2K)."""

    def __init__(self, in_channels: int, num_kp: int):
        super().__init__()
        self.kp = nn.Conv2d(in_channels, num_kp, 1)

    def forward(self, fmap: torch.Tensor) -> torch.Tensor:
        h = self.kp(fmap)
        N, K, Hh, Ww = h.shape
        attn = h.flatten(2).softmax(-1).reshape(N, K, Hh, Ww)
        ys = torch.linspace(-1, 1, Hh, device=h.device)
        xs = torch.linspace(-1, 1, Ww, device=h.device)
        x = (attn.sum(2) * xs).sum(-1)
        y = (attn.sum(3) * ys).sum(-1)
        return torch.stack([x, y], dim=-1).flatten(1)


class RGBDEncoder(nn.Module):
    """One view -> features: ResNet, spatial-softmax keypoints, linear (Diffusion Policy's obs encoder)."""

    def __init__(self, cfg: ResNetConfig, num_kp: int, out_dim: int):
        super().__init__()
        self.backbone = RGBDResNet(cfg)
        self.pool = SpatialSoftmax(self.backbone.out_channels, num_kp)
        self.proj = nn.Linear(2 * num_kp, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.pool(self.backbone(x)))
