"""DARM: Dual-stream Affinity Refinement Module (paper §3.3).

Per pyramid level, 3D voxel tokens (queries) attend to 2D patch tokens (keys) through an attention map fused
by ``f_refine`` from a geometric affinity (positional encodings) and a semantic affinity (features); a
Sinkhorn prior built from the geometric affinity regularises the semantic one: L_align = KL(P_sem || sg(T*)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from incom.config import TypedConfig, ranged
from incom.model.sinkhorn import MIN_EPS, sinkhorn
from incom.model.tokens import TokenSet


@dataclass
class DARMConfig(TypedConfig):
    refine_hidden: int = ranged(8, lo=1)
    # C = 1 - softmax(A_geo) lies in [0, 1]; eps 0.05 keeps a peaked prior peaked
    sinkhorn_eps: float = ranged(0.05, lo=MIN_EPS)
    # iterate until every voxel's row mass is within 0.1 % of its share (peaked 512 x 512 maps: ~400-700
    # iterations, flat ones: a few); the cap bounds a step's cost, the error reached is logged
    sinkhorn_tol: float = ranged(1e-3, lo=0)
    sinkhorn_iters: int = ranged(1000, lo=1)
    geometric_regulariser: bool = True


def masked_softmax(logits: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
    return logits.masked_fill(~key_mask[:, None, :], float("-inf")).softmax(-1)


def kl_rows(p: torch.Tensor, q: torch.Tensor, row_mask: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Mean over valid rows of KL(p_row || q_row) = sum p (log p - log q)."""
    kl = (p * ((p + eps).log() - (q + eps).log())).sum(-1)
    return (kl * row_mask).sum() / row_mask.sum().clamp_min(1)


class DARMLevel(nn.Module):
    """One level: A_geo from positional encodings, A_sem from features, both scaled dot products."""

    def __init__(self, dim: int, cfg: DARMConfig):
        super().__init__()
        self.cfg = cfg
        self.q_geo, self.k_geo = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.q_sem, self.k_sem = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.value, self.out = nn.Linear(dim, dim), nn.Linear(dim, dim)
        # 1x1 kernels: voxel order carries no neighbourhood, so f_refine mixes the two affinities per pair.
        self.f_refine = nn.Sequential(nn.Conv2d(2, cfg.refine_hidden, 1), nn.GELU(),
                                      nn.Conv2d(cfg.refine_hidden, 1, 1))
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.scale = 1 / math.sqrt(dim)

    def affinities(self, pts: TokenSet, pe3d, patches: TokenSet, pe2d):
        a_geo = self.q_geo(pe3d) @ self.k_geo(pe2d).transpose(1, 2) * self.scale
        a_sem = self.q_sem(pts.feats) @ self.k_sem(patches.feats).transpose(1, 2) * self.scale
        return a_geo, a_sem

    def refine(self, a_geo: torch.Tensor, a_sem: torch.Tensor) -> torch.Tensor:
        """``f_refine`` on (B, Nq, Nk) pairs with the pair channels last: two small matrix products, not 1x1
        convs over (B, 2, Nq, Nk) images (the same weights and result, several times cheaper on CPU)."""
        c1, c2 = self.f_refine[0], self.f_refine[2]
        h = F.linear(torch.stack([a_geo, a_sem], dim=-1), c1.weight.flatten(1), c1.bias)
        return F.linear(self.f_refine[1](h), c2.weight.flatten(1), c2.bias).squeeze(-1)

    def forward(self, pts: TokenSet, pe3d: torch.Tensor, patches: TokenSet, pe2d: torch.Tensor,
                with_loss: bool = True):
        """(fused tokens, attention, (L_align, Sinkhorn marginal error) or None)."""
        a_geo, a_sem = self.affinities(pts, pe3d, patches, pe2d)
        logits = self.refine(a_geo, a_sem)
        attn = masked_softmax(logits, patches.mask)
        x = self.norm1(pts.feats + self.out(attn @ self.value(patches.feats)))
        x = self.norm2(x + self.ffn(x))
        fused = TokenSet(x * pts.mask[..., None], pts.pos, pts.mask)
        wants = with_loss and self.cfg.geometric_regulariser
        align = self.align_loss(a_geo, a_sem, pts.mask, patches.mask) if wants else None
        return fused, attn, align

    def align_loss(self, a_geo, a_sem, row_mask, col_mask) -> tuple[torch.Tensor, torch.Tensor]:
        """KL(P_sem || sg(T*)) and the marginal error the Sinkhorn prior T* reached."""
        with torch.no_grad():  # sg(T*): the geometric prior is a target only
            cost = 1 - masked_softmax(a_geo, col_mask)
            c = self.cfg
            plan, err = sinkhorn(cost, row_mask, col_mask, c.sinkhorn_eps, c.sinkhorn_iters, c.sinkhorn_tol)
            target = plan / plan.sum(-1, keepdim=True).clamp_min(1e-12)
        p_sem = masked_softmax(a_sem, col_mask)
        return kl_rows(p_sem, target, row_mask), err


class DARM(nn.Module):
    """All levels; positions of voxels and patches go through one shared positional encoder.

    ``sinkhorn_err``: after a forward with L_align, the largest Sinkhorn marginal error over its levels
    (a 0-d tensor, for the training logs; None otherwise), kept off the return value that callers unpack."""

    def __init__(self, dim: int, cfg: DARMConfig, pos_encoder: nn.Module, num_levels: int = 3):
        super().__init__()
        self.pos_encoder = pos_encoder
        self.levels = nn.ModuleList(DARMLevel(dim, cfg) for _ in range(num_levels))
        self.sinkhorn_err: torch.Tensor | None = None

    def forward(self, pts_levels: list[TokenSet], patch_levels: list[TokenSet], with_losses: bool = True):
        """``with_losses=False`` (inference) skips L_align's Sinkhorn prior, which only training reads."""
        fused, attns, aligns, pe = [], [], [], {}
        for level, pts, patches in zip(self.levels, pts_levels, patch_levels):
            if id(patches.pos) not in pe:  # levels usually share one patch-position tensor: encode it once
                pe[id(patches.pos)] = self.pos_encoder(patches.pos)
            f, a, align = level(pts, self.pos_encoder(pts.pos), patches, pe[id(patches.pos)], with_losses)
            fused.append(f)
            attns.append(a)
            if align is not None:
                aligns.append(align)
        loss = torch.stack([kl for kl, _ in aligns]).mean() if aligns else None
        self.sinkhorn_err = torch.stack([err for _, err in aligns]).amax() if aligns else None
        return fused, loss, attns


__all__ = ["DARM", "DARMConfig", "DARMLevel", "kl_rows", "masked_softmax"]
