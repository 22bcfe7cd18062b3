"""PointNet over coloured points (BRS / WB-VIMA's point encoder): shared per-point MLP, masked max-pool."""

from __future__ import annotations

import torch
from torch import nn


class PointNet(nn.Module):
    """``forward(xyz (B,N,3), rgb (B,N,3) | None, mask (B,N) | None) -> (B, out_dim)``.

    Missing colours are zeros; padded points (mask False) never win the max-pool.
    """

    def __init__(self, hidden_dim: int = 256, hidden_depth: int = 2, out_dim: int = 256, in_dim: int = 6):
        super().__init__()
        layers, d = [], in_dim
        for _ in range(hidden_depth):
            layers += [nn.Linear(d, hidden_dim), nn.LayerNorm(hidden_dim), nn.GELU()]
            d = hidden_dim
        self.mlp = nn.Sequential(*layers, nn.Linear(d, hidden_dim))
        self.out = nn.Sequential(nn.LayerNorm(hidden_dim), nn.GELU(), nn.Linear(hidden_dim, out_dim))

    def forward(self, xyz: torch.Tensor, rgb: torch.Tensor | None = None,
                mask: torch.Tensor | None = None) -> torch.Tensor:
        rgb = torch.zeros_like(xyz) if rgb is None else rgb
        h = self.mlp(torch.cat([xyz, rgb], dim=-1))
        if mask is not None:
            h = h.masked_fill(~mask[..., None], float("-inf"))
        return self.out(h.max(dim=1).values)
