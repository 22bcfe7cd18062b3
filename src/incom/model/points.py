"""The 3-level sparse 3D point encoder (paper §3.2, "Hierarchical Feature Pyramid", MinkowskiEngine-style).

Level 0 (shallow, S) = finest voxels, level 1 (mid, M) = stride 2, level 2 (deep, D) = stride 4; each level
comes out as a padded :class:`TokenSet` with voxel-centre positions in metres. The index work (voxels,
kernel and down-sampling maps, token sites) is a plan (``incom.model.point_plan``): taken from the batch when
its dataset made one per sample, else computed here; the same numbers either way.
"""

from __future__ import annotations

import torch
from torch import nn

from incom.batch import Batch
from incom.model.point_plan import TOKEN_SELECTS, PointPlanner, check_cloud
from incom.model.sparse_conv import SparseConv3d, SparseTensor, SubmanifoldConv3d
from incom.model.tokens import TokenSet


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
    The finest ``near_levels`` levels instead keep the voxels nearest the gripper (``PointPlanner``).
    """

    def __init__(self, out_dim: int = 256, channels: tuple[int, int, int] = (32, 64, 128),
                 voxel_size: float = 0.05, use_rgb: bool = True, max_tokens: int | None = 512,
                 token_select: str = "morton", near_levels: int = 0,
                 anchor_dims: tuple[int, ...] | None = None):
        super().__init__()
        if token_select not in TOKEN_SELECTS:
            raise ValueError(f"token_select must be one of {TOKEN_SELECTS}, got {token_select!r}")
        self.token_select = token_select
        if len(channels) != 3:
            raise ValueError(f"channels must have 3 entries (one per level), got {channels}")
        # Checks its settings; no weights, no state.
        self.planner = PointPlanner(voxel_size, max_tokens, token_select, near_levels, anchor_dims)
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
        point_mask = check_cloud(point_cloud, point_mask)
        if self.use_rgb:
            if point_rgb is None:
                raise ValueError("point_rgb is None but SparsePointEncoder was built with use_rgb=True")
            if point_rgb.shape != (*point_cloud.shape[:2], 3):
                raise ValueError(f"point_rgb must be ({point_cloud.shape[0]}, {point_cloud.shape[1]}, 3), "
                                 f"got {tuple(point_rgb.shape)}")
        return point_mask

    def forward(self, point_cloud: torch.Tensor, point_rgb: torch.Tensor | None,
                point_mask: torch.Tensor | None, plan: Batch | None = None,
                anchor: torch.Tensor | None = None) -> list[TokenSet]:
        """``plan``: the batch's precomputed point plan (``PointPlanner``), None to compute it here (with
        ``anchor``, (B, 3) metres, when ``near_levels``)."""
        mask = self._check(point_cloud, point_rgb, point_mask)
        if plan is None:
            plan = self.planner.plan(point_cloud, mask, anchor)
        scaled = point_cloud / self.voxel_size
        offset = scaled - torch.floor(scaled) - 0.5  # padding rows are computed but the plan drops them
        base = point_rgb.to(point_cloud.dtype) if self.use_rgb else torch.ones_like(point_cloud[..., :1])
        x = self.planner.tensor(plan, torch.cat((base, offset), dim=-1))
        levels = []
        for stage in (self.stem, self.down1, self.down2):
            for layer in stage:
                x = layer(x)
            levels.append(x)
        return [self._tokens(x, proj) for x, proj in zip(levels, self.proj)]

    def _tokens(self, x: SparseTensor, proj: nn.Module) -> TokenSet:
        """Pad one level to (B, L, out_dim), capping each sample at ``max_tokens`` (``token_select``)."""
        idx, valid = self.planner.sites(x)
        feats = proj(x.feats[idx]) * valid[..., None]
        pos = (x.coords[idx][..., 1:].to(feats.dtype) + 0.5) * (self.voxel_size * x.stride) * valid[..., None]
        return TokenSet(feats, pos, valid)
