"""Training-time augmentation of batches in the shared schema (never applied at inference)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from incom.batch import Batch


def _shifted(x: torch.Tensor, pad: int, dx: torch.Tensor, dy: torch.Tensor) -> torch.Tensor:
    """(N, C, H, W) replicate-padded by ``pad``, then each n's H x W window at (dy[n], dx[n]) cut back out."""
    N, _, H, W = x.shape
    padded = F.pad(x.float(), (pad,) * 4, mode="replicate")
    rows = (dy[:, None] + torch.arange(H, device=x.device))[:, :, None]
    cols = (dx[:, None] + torch.arange(W, device=x.device))[:, None, :]
    out = padded[torch.arange(N, device=x.device)[:, None, None], :, rows, cols]  # (N, H, W, C)
    return out.permute(0, 3, 1, 2).to(x.dtype)


def random_shift(batch: Batch, pad: int, generator: torch.Generator | None = None) -> Batch:
    """DrQ's random shift: each view moved by up to ``pad`` pixels (replicate padding, same size).

    The view's depth moves with it and its principal point by the same amount, so back-projected patch
    positions still match what the shifted pixels show. Returns a new dict; ``batch`` is untouched."""
    images = batch["images"]
    B, V, C, H, W = images.shape
    d = torch.randint(0, 2 * pad + 1, (2, B * V), generator=generator).to(images.device)
    out = dict(batch, images=_shifted(images.flatten(0, 1), pad, d[0], d[1]).view(B, V, C, H, W))
    if batch.get("depth") is not None:
        out["depth"] = _shifted(batch["depth"].flatten(0, 1)[:, None], pad, d[0], d[1]).view(B, V, H, W)
    K = batch["intrinsics"].clone()
    K[..., :2, 2] -= (d.T.view(B, V, 2) - pad).to(K.dtype)  # pixel u' = u - (dx - pad), likewise v
    out["intrinsics"] = K
    return out
