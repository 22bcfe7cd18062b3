"""A padded set of tokens with 3D positions: what encoders hand to fusion (one per pyramid level)."""

from __future__ import annotations

from typing import NamedTuple

import torch


class TokenSet(NamedTuple):
    feats: torch.Tensor  # (B, L, D)
    pos: torch.Tensor  # (B, L, 3) metres, robot base frame
    mask: torch.Tensor  # (B, L) bool, True = real token
