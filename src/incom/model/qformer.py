"""Q-Former fusion (DSPv2-style): learned queries attend to 3D voxel and 2D patch tokens, 3D positions added.

The ``fusion=qformer`` ablation (paper Table 3 "w/o DARM") and the DSPv2 baseline use it in DARM's place.
"""

from __future__ import annotations

import torch
from torch import nn

from incom.model.tokens import TokenSet


class QFormerLevel(nn.Module):
    def __init__(self, dim: int, num_queries: int, heads: int = 8, layers: int = 2):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_queries, dim) * 0.02)
        self.blocks = nn.ModuleList(
            nn.TransformerDecoderLayer(dim, heads, 4 * dim, dropout=0.0, batch_first=True, norm_first=True)
            for _ in range(layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, memory: torch.Tensor, memory_mask: torch.Tensor) -> torch.Tensor:
        x = self.queries.expand(memory.shape[0], -1, -1)
        for block in self.blocks:
            x = block(x, memory, memory_key_padding_mask=~memory_mask)
        return self.norm(x)


class QFormerFusion(nn.Module):
    """Same call signature as DARM; returns query tokens per level (positions zero: queries have no place)."""

    def __init__(self, dim: int, pos_encoder: nn.Module, num_queries: int = 32, num_levels: int = 3):
        super().__init__()
        self.pos_encoder = pos_encoder
        self.levels = nn.ModuleList(QFormerLevel(dim, num_queries) for _ in range(num_levels))

    def forward(self, pts_levels: list[TokenSet], patch_levels: list[TokenSet], with_losses: bool = True):
        fused = []  # no auxiliary loss: with_losses is DARM's interface
        for level, pts, patches in zip(self.levels, pts_levels, patch_levels):
            memory = torch.cat([pts.feats + self.pos_encoder(pts.pos),
                                patches.feats + self.pos_encoder(patches.pos)], dim=1)
            mask = torch.cat([pts.mask, patches.mask], dim=1)
            q = level(memory, mask)
            B, L = q.shape[:2]
            fused.append(TokenSet(q, q.new_zeros(B, L, 3),
                                  torch.ones(B, L, dtype=torch.bool, device=q.device)))
        return fused, None, []
