"""Action and proprio normalisation, fitted from data and saved inside the policy's state dict."""

from __future__ import annotations

import torch
from torch import nn

from incom.layout import ActionLayout

STAT_KEYS = ("action_low", "action_high", "proprio_mean", "proprio_std")
# A proprio entry varying less than this in the data (rad, m, or per second) counts as constant: dividing by
# its tiny std made a 1 cm evaluation drift hundreds of sigmas (benchmarks/results/quickstart.md, session 5).
MIN_PROPRIO_STD = 1e-2


class Normalizer(nn.Module):
    """Maps actions to [-1, 1] by the data's min/max, proprio to zero mean, unit std (std >= MIN_PROPRIO_STD).

    Stats are a dict with ``action_low``, ``action_high`` (A,) and ``proprio_mean``, ``proprio_std`` (S,). The
    fitted action range, clipped to the layout's bounds when it has them, is what the policy can output: a
    joint the demos barely moved cannot be driven far (LeRobot's MIN_MAX, diffusion_policy's limits), and one
    they never moved is output as its constant.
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
            self.action_low.clamp_(min=torch.tensor(layout.low), max=torch.tensor(layout.high))
            self.action_high.clamp_(min=torch.tensor(layout.low), max=torch.tensor(layout.high))
        if (self.action_low > self.action_high).any():
            raise ValueError(f"normalisation stats: action_low > action_high at dims "
                             f"{torch.nonzero(self.action_low > self.action_high).flatten().tolist()}")
        self.proprio_std.clamp_(min=MIN_PROPRIO_STD)
        self.fitted.fill_(True)
        return self

    def _action_scale(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        half = (self.action_high - self.action_low) / 2
        moved = half > 1e-6
        return ((self.action_high + self.action_low) / 2, torch.where(moved, half, torch.ones_like(half)),
                moved)

    def normalize_action(self, a: torch.Tensor) -> torch.Tensor:
        mid, half, _ = self._action_scale()  # a dimension that never moved maps to 0 instead of dividing by 0
        return (a - mid) / half

    def unnormalize_action(self, a: torch.Tensor) -> torch.Tensor:
        mid, half, moved = self._action_scale()
        return torch.where(moved, a * half + mid, mid)  # ... and is output as its constant

    def normalize_proprio(self, s: torch.Tensor) -> torch.Tensor:
        return (s - self.proprio_mean) / self.proprio_std.clamp_min(1e-6)  # unfitted/old checkpoint: as saved

    def stats(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in STAT_KEYS}
