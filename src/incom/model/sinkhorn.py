"""Entropic optimal transport (Sinkhorn–Knopp) with masks."""

from __future__ import annotations

import torch


def sinkhorn(cost: torch.Tensor, row_mask: torch.Tensor | None = None, col_mask: torch.Tensor | None = None,
             eps: float = 0.05, iters: int = 20) -> torch.Tensor:
    """Transport plan T (B, N, M) with uniform marginals over valid rows/cols: rows sum to 1/N, cols to 1/M.

    Minimises <T, C> - eps * H(T). Multiplicative (not log-domain) updates: two batched mat-vecs per
    iteration; safe for costs in [0, 1] with eps >= 0.02 (exp(-1/eps) stays far above float32's smallest
    normal). Masked rows/cols get zero mass.
    """
    B, N, M = cost.shape
    row_mask = torch.ones(B, N, dtype=torch.bool, device=cost.device) if row_mask is None else row_mask
    col_mask = torch.ones(B, M, dtype=torch.bool, device=cost.device) if col_mask is None else col_mask
    c = cost - cost.amin(dim=(1, 2), keepdim=True)  # shift: same plan, exp never underflows at the minimum
    kernel = torch.exp(-c / eps) * (row_mask[:, :, None] & col_mask[:, None, :])
    a = row_mask.float() / row_mask.sum(1, keepdim=True).clamp_min(1)
    b = col_mask.float() / col_mask.sum(1, keepdim=True).clamp_min(1)
    u, v = torch.ones_like(a), torch.ones_like(b)
    tiny = torch.finfo(cost.dtype).tiny
    for _ in range(iters):
        u = a / (kernel @ v[..., None]).squeeze(-1).clamp_min(tiny)
        v = b / (kernel.transpose(1, 2) @ u[..., None]).squeeze(-1).clamp_min(tiny)
    return u[:, :, None] * kernel * v[:, None, :]
