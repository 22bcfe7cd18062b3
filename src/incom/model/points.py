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
TOKEN_SELECTS = ("morton", "fps")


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


def _padded_sites(coords: torch.Tensor, B: int, order: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, n_max) site indices of each sample in ``order`` (sites grouped by sample), and their validity."""
    counts = torch.bincount(coords[:, 0], minlength=B)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(int(counts.max()), device=coords.device)
    valid = slot[None, :] < counts[:, None]
    return order[(starts[:, None] + slot).clamp(max=order.numel() - 1)], valid


def _farthest_slots(pos: torch.Tensor, valid: torch.Tensor, k: int) -> torch.Tensor:
    """(B, k) slots of (B, n, 3) positions chosen by batched farthest-point sampling from slot 0."""
    B = pos.shape[0]
    rows = torch.arange(B, device=pos.device)
    dist = torch.full(valid.shape, float("inf"), device=pos.device).masked_fill(~valid, -1.0)
    chosen = torch.zeros(B, k, dtype=torch.int64, device=pos.device)
    for i in range(1, k):
        d = ((pos - pos[rows, chosen[:, i - 1]][:, None]) ** 2).sum(-1)
        dist = torch.minimum(dist, d.masked_fill(~valid, -1.0))
        chosen[:, i] = dist.argmax(1)
    return chosen


def select_sites(coords: torch.Tensor, B: int, cap: int | None,
                 mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, L) site indices of the tokens each sample keeps at one level (at most ``cap``), and their validity.

    A sample with at most ``cap`` sites keeps them all, in key order; one over the cap keeps an evenly spaced
    subset of its Morton order (``morton``) or a farthest-point subset of its sites (``fps``).
    """
    with torch.no_grad():
        # Morton order is batch-major (as the sites are): each sample's sites stay together.
        order = (torch.argsort(morton_keys(coords)) if mode == "morton"
                 else torch.arange(coords.shape[0], device=coords.device))
        sites, valid = _padded_sites(coords, B, order)
        counts = valid.sum(1)
        L = sites.shape[1] if cap is None else min(sites.shape[1], cap)
        over = counts > L
        if not bool(over.any()):
            return sites[:, :L], valid[:, :L]
        if mode == "fps":
            slots = _farthest_slots(coords[sites][..., 1:].float(), valid, L)
        else:
            slots = torch.arange(L, device=coords.device)[None, :] * counts[:, None] // L  # ranks j * n / L
        return torch.where(over[:, None], sites.gather(1, slots), sites[:, :L]), valid[:, :L]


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
    Token cap: a sample with more than ``max_tokens`` voxels at a level keeps, with ``token_select``
    ``morton``, an evenly spaced subset along the Z-order (Morton) curve of its voxels (a cheap O(L log L)
    stand-in for farthest-point sampling, which keeps dense regions dense), or with ``fps`` the voxels
    chosen by farthest-point sampling over their centres, from the sample's first voxel in key order (every
    region of the scene gets tokens, however few voxels it has: a small object among large surfaces).
    """

    def __init__(self, out_dim: int = 256, channels: tuple[int, int, int] = (32, 64, 128),
                 voxel_size: float = 0.05, use_rgb: bool = True, max_tokens: int | None = 512,
                 token_select: str = "morton"):
        super().__init__()
        if token_select not in TOKEN_SELECTS:
            raise ValueError(f"token_select must be one of {TOKEN_SELECTS}, got {token_select!r}")
        self.token_select = token_select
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
        """Pad one level to (B, L, out_dim), capping each sample at ``max_tokens`` (``token_select``)."""
        idx, valid = select_sites(x.coords, x.batch_size, self.max_tokens, self.token_select)
        feats = proj(x.feats[idx]) * valid[..., None]
        pos = (x.coords[idx][..., 1:].to(feats.dtype) + 0.5) * (self.voxel_size * x.stride) * valid[..., None]
        return TokenSet(feats, pos, valid)
