"""Action and proprio normalisation, fitted from data and saved inside the policy's state dict."""

from __future__ import annotations

import torch
from torch import nn

from incom.layout import ActionLayout

STAT_KEYS = ("action_low", "action_high", "proprio_mean", "proprio_std")


class Normalizer(nn.Module):
    """Maps actions to [-1, 1] (min/max) and proprio to zero mean, unit std.

    Stats are a dict with ``action_low``, ``action_high`` (A,) and ``proprio_mean``, ``proprio_std`` (S,);
    layout bounds, when the layout has them, override the fitted action range.
    """

    def __init__(self, action_dim: int, proprio_dim: int):
        super().__init__()
        self.register_buffer("action_low", -torch.ones(action_dim))
        self.register_buffer("action_high", torch.ones(action_dim))
        self.register_buffer("proprio_mean", torch.zeros(proprio_dim))
        self.register_buffer("proprio_std", torch.ones(proprio_dim))
        self.register_buffer("fitted", torch.tensor(False))

    def fit(self, stats: dict, layout: ActionLayout | None = None) -> Normalizer:
        for key in STAT_KEYS:
            if key not in stats:
                raise ValueError(f"normalisation stats are missing {key!r}")
            value = torch.as_tensor(stats[key], dtype=torch.float32)
            if value.shape != getattr(self, key).shape:
                raise ValueError(f"stats[{key!r}] has shape {tuple(value.shape)}, "
                                 f"expected {tuple(getattr(self, key).shape)}")
            if not torch.isfinite(value).all():
                raise ValueError(f"stats[{key!r}] contains NaN or Inf")
            getattr(self, key).copy_(value)
        if layout is not None and layout.low is not None:
            self.action_low.copy_(torch.tensor(layout.low))
            self.action_high.copy_(torch.tensor(layout.high))
        self.fitted.fill_(True)
        return self

    def _action_scale(self) -> tuple[torch.Tensor, torch.Tensor]:
        # A dimension that never moved keeps scale 1 so it maps to 0 instead of dividing by zero.
        half = (self.action_high - self.action_low) / 2
        half = torch.where(half > 1e-6, half, torch.ones_like(half))
        return (self.action_high + self.action_low) / 2, half

    def normalize_action(self, a: torch.Tensor) -> torch.Tensor:
        mid, half = self._action_scale()
        return (a - mid) / half

    def unnormalize_action(self, a: torch.Tensor) -> torch.Tensor:
        mid, half = self._action_scale()
        return a * half + mid

    def normalize_proprio(self, s: torch.Tensor) -> torch.Tensor:
        return (s - self.proprio_mean) / self.proprio_std.clamp_min(1e-6)

    def stats(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in STAT_KEYS}
