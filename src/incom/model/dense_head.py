"""DSPv2-style dense one-shot head: Tp learnable queries attend to the conditioning and regress the chunk.

Used by the ``decoder=dense`` ablation (paper Table 3 "w/o DCFM") and the DSPv2 baseline. With ``global_cond``
the global vector (proprio embedding) is added to every query, as DCFM adds it to its time embedding.
"""

from __future__ import annotations

import torch
from torch import nn

from incom.layout import ActionLayout
from incom.model.flow import branch_mse


class DenseHead(nn.Module):
    def __init__(self, layout: ActionLayout, horizon: int, dim: int = 256, heads: int = 8, blocks: int = 4,
                 global_cond: bool = False):
        super().__init__()
        self.layout, self.horizon = layout, horizon
        self.queries = nn.Parameter(torch.randn(horizon, dim) * 0.02)
        self.global_in = nn.Linear(dim, dim) if global_cond else None
        self.blocks = nn.ModuleList(
            nn.TransformerDecoderLayer(dim, heads, 4 * dim, dropout=0.0, batch_first=True, norm_first=True)
            for _ in range(blocks))
        self.norm = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, layout.dim)

    def predict(self, cond: torch.Tensor, cond_mask: torch.Tensor,
                glob: torch.Tensor | None = None) -> torch.Tensor:
        if (glob is None) != (self.global_in is None):
            raise ValueError("DenseHead: pass glob exactly when built with global_cond=True")
        x = self.queries.expand(cond.shape[0], -1, -1)
        x = x if glob is None else x + self.global_in(glob)[:, None]
        for block in self.blocks:
            x = block(x, cond, memory_key_padding_mask=~cond_mask)
        return self.out(self.norm(x))

    def loss(self, cond, cond_mask, actions, action_mask=None, generator=None, glob=None):
        loss, parts = branch_mse(self.predict(cond, cond_mask, glob), actions, self.layout, action_mask)
        return loss, {"loss/dense_base": parts["base"].detach(), "loss/dense_arm": parts["arm"].detach()}

    @torch.no_grad()
    def sample(self, cond, cond_mask, generator=None, noise=None, glob=None):
        return self.predict(cond, cond_mask, glob)
