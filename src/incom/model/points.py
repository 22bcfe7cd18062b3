"""The 3-level sparse 3D point encoder (paper §3.2, "Hierarchical Feature Pyramid", MinkowskiEngine-style).

Level 0 (shallow, S) = finest voxels, level 1 (mid, M) = stride 2, level 2 (deep, D) = stride 4; each level
comes out as a padded :class:`TokenSet` with voxel-centre positions in metres.
"""

from __future__ import annotations

import torch
from torch import nn

from incom.model.sparse_conv import SparseConv3d, SparseTensor, SubmanifoldConv3d, voxelize
from incom.model.tokens import TokenSet

_MORTON_BITS = 16


def _spread_bits(v: torch.Tensor) -> torch.Tensor:
    """Put bit i of a 16-bit int64 at bit 3i (the standard magic-number Morton spread)."""
    v = v & 0xFFFF
    v = (v | (v << 16)) & 0x0000FF0000FF
    v = (v | (v << 8)) & 0x00F00F00F00F
    v = (v | (v << 4)) & 0x0C30C30C30C3
    return (v | (v << 2)) & 0x249249249249


def morton_keys(coords: torch.Tensor) -> torch.Tensor:
    """(L, 4) (batch, x, y, z) -> int64 keys sorting batch-major, then along a Z-order curve."""
    s = coords[:, 1:] + (1 << (_MORTON_BITS - 1))
    code = (_spread_bits(s[:, 0]) << 2) | (_spread_bits(s[:, 1]) << 1) | _spread_bits(s[:, 2])
    return (coords[:, 0] << (3 * _MORTON_BITS)) | code


class SparseNormAct(nn.Module):
    """LayerNorm on each voxel's features + GELU (per site: results do not depend on the batch's makeup)."""

    def __init__(self, ch: int):
        super().__init__()
        self.norm, self.act = nn.LayerNorm(ch), nn.GELU()

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.with_feats(self.act(self.norm(x.feats)))


class SparseResBlock(nn.Module):
    """Pre-norm residual block: x + conv(act(norm(conv(act(norm(x)))))) with 3³ submanifold convs."""

    def __init__(self, ch: int):
        super().__init__()
        self.layers = nn.ModuleList([SparseNormAct(ch), SubmanifoldConv3d(ch, ch), SparseNormAct(ch),
                                     SubmanifoldConv3d(ch, ch)])

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = x
        for layer in self.layers:
            y = layer(y)
        return x.with_feats(x.feats + y.feats)


class SparsePointEncoder(nn.Module):
    """Point cloud -> [shallow, mid, deep] TokenSets of ``out_dim`` features at voxel centres.

    Input features per point: rgb (or a constant 1 when ``use_rgb`` is False) + xyz offset inside its voxel
    in [-0.5, 0.5), mean-pooled per voxel. Stem = 3³ submanifold conv + residual block (level 0); then twice:
    norm/GELU + 2³ stride-2 conv + residual block. Each level: Linear + LayerNorm to ``out_dim``.
    Token cap: a sample with more than ``max_tokens`` voxels at a level keeps an evenly spaced subset along
    the Z-order (Morton) curve of its voxels, a deterministic, spatially spread, O(L log L) stand-in for
    farthest-point sampling.
    """

    def __init__(self, out_dim: int = 256, channels: tuple[int, int, int] = (32, 64, 128),
                 voxel_size: float = 0.05, use_rgb: bool = True, max_tokens: int | None = 512):
        super().__init__()
        if len(channels) != 3:
            raise ValueError(f"channels must have 3 entries (one per level), got {channels}")
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
        if max_tokens is not None and max_tokens < 1:
            raise ValueError(f"max_tokens must be >= 1 or None, got {max_tokens}")
        self.out_dim, self.voxel_size = out_dim, voxel_size
        self.use_rgb, self.max_tokens = use_rgb, max_tokens
        c0, c1, c2 = channels
        self.stem = nn.ModuleList([SubmanifoldConv3d(3 + 3 if use_rgb else 1 + 3, c0), SparseResBlock(c0)])
        self.down1 = nn.ModuleList([SparseNormAct(c0), SparseConv3d(c0, c1), SparseResBlock(c1)])
        self.down2 = nn.ModuleList([SparseNormAct(c1), SparseConv3d(c1, c2), SparseResBlock(c2)])
        self.proj = nn.ModuleList([nn.Sequential(nn.Linear(c, out_dim), nn.LayerNorm(out_dim))
                                   for c in channels])

    def _check(self, point_cloud: torch.Tensor, point_rgb: torch.Tensor | None,
               point_mask: torch.Tensor | None) -> torch.Tensor:
        if point_cloud.dim() != 3 or point_cloud.shape[-1] != 3:
            raise ValueError(f"point_cloud must be (B, N, 3), got {tuple(point_cloud.shape)}")
        B, N = point_cloud.shape[:2]
        if point_mask is None:
            point_mask = torch.ones(B, N, dtype=torch.bool, device=point_cloud.device)
        if point_mask.shape != (B, N) or point_mask.dtype != torch.bool:
            raise ValueError(f"point_mask must be ({B}, {N}) bool, "
                             f"got {tuple(point_mask.shape)} {point_mask.dtype}")
        if self.use_rgb:
            if point_rgb is None:
                raise ValueError("point_rgb is None but SparsePointEncoder was built with use_rgb=True")
            if point_rgb.shape != (B, N, 3):
                raise ValueError(f"point_rgb must be ({B}, {N}, 3), got {tuple(point_rgb.shape)}")
        empty = (~point_mask.any(dim=1)).nonzero().flatten().tolist()
        if empty:
            raise ValueError(f"point_cloud is empty for sample {empty[0]} (no point with point_mask True)")
        return point_mask

    def forward(self, point_cloud: torch.Tensor, point_rgb: torch.Tensor | None,
                point_mask: torch.Tensor | None) -> list[TokenSet]:
        mask = self._check(point_cloud, point_rgb, point_mask)
        scaled = point_cloud / self.voxel_size
        offset = scaled - torch.floor(scaled) - 0.5  # padding rows are computed but voxelize drops them
        base = point_rgb.to(point_cloud.dtype) if self.use_rgb else torch.ones_like(point_cloud[..., :1])
        x = voxelize(point_cloud, torch.cat((base, offset), dim=-1), mask, self.voxel_size)
        levels = []
        for stage in (self.stem, self.down1, self.down2):
            for layer in stage:
                x = layer(x)
            levels.append(x)
        return [self._tokens(x, proj) for x, proj in zip(levels, self.proj)]

    def _tokens(self, x: SparseTensor, proj: nn.Module) -> TokenSet:
        """Pad one level to (B, L, out_dim), capping each sample at ``max_tokens`` (Morton-ordered subset)."""
        B = x.batch_size
        order = torch.argsort(morton_keys(x.coords))
        counts = torch.bincount(x.coords[:, 0], minlength=B)
        starts = torch.cumsum(counts, 0) - counts
        L = int(counts.max())
        if self.max_tokens is not None:
            L = min(L, self.max_tokens)
        slot = torch.arange(L, device=counts.device)
        # Samples over the cap take ranks floor(j * n / L), evenly spread along the curve; others take 0..n-1.
        rank = torch.where(counts[:, None] > L, slot[None, :] * counts[:, None] // L, slot[None, :])
        valid = slot[None, :] < counts[:, None]
        idx = order[(starts[:, None] + rank).clamp(max=order.numel() - 1)]  # (B, L) site indices
        feats = proj(x.feats[idx]) * valid[..., None]
        pos = (x.coords[idx][..., 1:].to(feats.dtype) + 0.5) * (self.voxel_size * x.stride) * valid[..., None]
        return TokenSet(feats, pos, valid)
