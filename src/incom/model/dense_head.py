"""DSPv2-style dense one-shot head: Tp learnable queries attend to the conditioning and regress the chunk.

Used by the ``decoder=dense`` ablation (paper Table 3 "w/o DCFM") and the DSPv2 baseline.
"""

from __future__ import annotations

import torch
from torch import nn

from incom.layout import ActionLayout
from incom.model.flow import branch_mse


class DenseHead(nn.Module):
    def __init__(self, layout: ActionLayout, horizon: int, dim: int = 256, heads: int = 8, blocks: int = 4):
        super().__init__()
        self.layout, self.horizon = layout, horizon
        self.queries = nn.Parameter(torch.randn(horizon, dim) * 0.02)
        self.blocks = nn.ModuleList(
            nn.TransformerDecoderLayer(dim, heads, 4 * dim, dropout=0.0, batch_first=True, norm_first=True)
            for _ in range(blocks))
        self.norm = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, layout.dim)

    def predict(self, cond: torch.Tensor, cond_mask: torch.Tensor) -> torch.Tensor:
        x = self.queries.expand(cond.shape[0], -1, -1)
        for block in self.blocks:
            x = block(x, cond, memory_key_padding_mask=~cond_mask)
        return self.out(self.norm(x))

    def loss(self, cond, cond_mask, actions, action_mask=None, generator=None):
        loss, parts = branch_mse(self.predict(cond, cond_mask), actions, self.layout, action_mask)
        return loss, {"loss/dense_base": parts["base"].detach(), "loss/dense_arm": parts["arm"].detach()}

    @torch.no_grad()
    def sample(self, cond, cond_mask, generator=None, noise=None):
        return self.predict(cond, cond_mask)
