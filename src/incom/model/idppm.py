"""IDPPM: Intent-Driven Pyramid Perception Module (paper §3.2, Eqs. 1–4).

HistoryTransformer(a_{t-H:t-1}, v_global) -> intent h_t; ScaleGater phi(h_t) -> w_t = softmax over (S, M, D);
a kinematic target w* from the action history supervises w_t:
L_scale = KL(w_t || w*) + lambda_ent * sum w log w.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from incom.layout import ActionLayout

LEVELS = ("S", "M", "D")


class HistoryTransformer(nn.Module):
    """[intent, v_global, H action tokens] -> 2-layer transformer -> h_t (output at the intent token)."""

    def __init__(self, action_dim: int, vis_dim: int, dim: int = 256, layers: int = 2, heads: int = 4,
                 history: int = 8):
        super().__init__()
        self.action_in = nn.Linear(action_dim, dim)
        self.vis_in = nn.Linear(vis_dim, dim)
        self.intent = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos = nn.Parameter(torch.randn(1, history + 2, dim) * 0.02)
        layer = nn.TransformerEncoderLayer(dim, heads, 4 * dim, dropout=0.0, batch_first=True,
                                           norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)

    def forward(self, action_history: torch.Tensor, history_mask: torch.Tensor, v_global: torch.Tensor):
        B = action_history.shape[0]
        tokens = torch.cat([self.intent.expand(B, -1, -1), self.vis_in(v_global)[:, None],
                            self.action_in(action_history)], dim=1) + self.pos
        keep = torch.cat([history_mask.new_ones(B, 2), history_mask], dim=1)
        return self.norm(self.encoder(tokens, src_key_padding_mask=~keep)[:, 0])


class ScaleGater(nn.Module):
    """MLP phi: h_t -> logits over the (S, M, D) levels (Eq. 1 applies the softmax)."""

    def __init__(self, dim: int, num_levels: int = 3):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, num_levels))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.mlp(h)


def kinematic_activity(action_history: torch.Tensor, history_mask: torch.Tensor, layout: ActionLayout,
                       alpha: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(I_base, I_arm) per sample, Eq. 2: mean L2 norm of the per-step increments over the valid history.

    ``action_history`` is in robot units (not normalised: min/max scaling moves 0 away from 0). Increment dims
    use the action itself, the layout's absolute dims a_t - a_{t-1}; a part with absolute dims counts a step
    only when its predecessor is valid too.
    """
    absolute = torch.zeros(layout.dim, dtype=torch.bool, device=action_history.device)
    absolute[list(layout.absolute)] = True
    prev = torch.cat([action_history[:, :1], action_history[:, :-1]], dim=1)
    steps = torch.where(absolute, action_history - prev, action_history)
    has_prev = torch.cat([torch.zeros_like(history_mask[:, :1]), history_mask[:, :-1]], dim=1) & history_mask

    def activity(idx):
        valid = (has_prev if absolute[list(idx)].any() else history_mask).float()
        norms = steps[..., list(idx)].norm(dim=-1)
        return (norms * valid).sum(1) / valid.sum(1).clamp_min(1)

    return activity(layout.base), alpha * activity(layout.arm)


def kinematic_target(i_base: torch.Tensor, i_arm: torch.Tensor, smoothing: float = 0.01) -> torch.Tensor:
    """w* (B, 3) over (S, M, D), Eq. 3: S ∝ I_arm, D ∝ I_base, M ∝ sqrt(S·D).

    Mixed with ``smoothing`` of the uniform distribution so KL(w || w*) stays finite; a robot at rest
    (I_base = I_arm = 0) gets the uniform target.
    """
    i_base, i_arm = i_base.detach(), i_arm.detach()  # a target, like sg(T*) in DARM
    raw = torch.stack([i_arm, (i_arm * i_base).clamp_min(0).sqrt(), i_base], dim=-1)
    total = raw.sum(-1, keepdim=True)
    uniform = torch.full_like(raw, 1 / 3)
    w = torch.where(total > 1e-8, raw / total.clamp_min(1e-8), uniform)
    return (1 - smoothing) * w + smoothing * uniform


def scale_loss(logits: torch.Tensor, w_star: torch.Tensor, lambda_ent: float) -> torch.Tensor:
    """Eq. 4, batch mean: KL(w || w*) + lambda_ent * sum_k w_k log w_k, with w = softmax(logits)."""
    log_w = F.log_softmax(logits, dim=-1)
    w = log_w.exp()
    kl = (w * (log_w - w_star.log())).sum(-1)
    neg_entropy = (w * log_w).sum(-1)
    return (kl + lambda_ent * neg_entropy).mean()


class IDPPM(nn.Module):
    """History + global visual feature -> intent h_t and level weights w_t (B, 3)."""

    def __init__(self, action_dim: int, vis_dim: int, dim: int, layers: int, heads: int, history: int):
        super().__init__()
        self.history = HistoryTransformer(action_dim, vis_dim, dim, layers, heads, history)
        self.gater = ScaleGater(dim)

    def forward(self, action_history, history_mask, v_global):
        h = self.history(action_history, history_mask, v_global)
        logits = self.gater(h)
        return h, logits
