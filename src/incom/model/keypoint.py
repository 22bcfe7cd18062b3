"""A soft keypoint over the point cloud: where in the scene one thing is, read from every point.

A per-point MLP of (rgb, xyz) scores each point; the keypoint is the softmax-weighted mean of the points, so
the answer is a place in metres by construction and no token cap stands between the object and the readout
(the voxel tokens keep 32 a level). Trained to a privileged position (``InComConfig.keypoint_target``).
"""

from __future__ import annotations

import math

import torch
from torch import nn

UNIT = 0.1  # m: the keypoint's loss and the head's copy of it are in units of 10 cm from the demos' centre


class PointKeypoint(nn.Module):
    """(points, colours, mask) -> (B, 3) soft keypoint. Inputs are scaled to about unit range (colours
    (rgb - 0.5) * 4, positions / 2 m): raw colours beside metres learnt the place_wide disc ~4x slower.
    ``context``: each point is scored from its own features and the cloud's max-pooled ones (PointNet's
    segmentation head), so a score can depend on the rest of the scene (which of two boxes, where the table
    is); without it a point is scored alone, which suffices for a uniquely coloured target. ``fourier``: the
    position also enters as sin/cos at this many periods from 0.05 to 8 m (PositionEncoder's), so a score can
    pick out a narrow band (a few cm above the table) without large weights. ``stages`` > 1: each later stage
    scores the points again with their positions also taken from the previous stage's keypoint (Act3D's
    coarse-to-fine), so a score can say "a few cm nearer the robot than the table's middle" wherever the
    table stands in the base frame; the last stage's keypoint is the answer (``stage_weights`` also gives
    every stage's point weights, which ``near_target_loss`` reads)."""

    def __init__(self, use_rgb: bool = True, hidden: int = 64, context: bool = False, fourier: int = 0,
                 stages: int = 1):
        super().__init__()
        if stages < 1:
            raise ValueError(f"PointKeypoint: stages must be >= 1, got {stages}")
        self.use_rgb, self.context = use_rgb, context
        periods = torch.logspace(math.log10(0.05), math.log10(8.0), fourier)
        self.register_buffer("freqs", 2 * math.pi / periods, persistent=False)
        width = (6 if use_rgb else 3) + 6 * fourier
        self.first = _Scorer(width, hidden, context)
        relative = width + 3 + 6 * fourier  # + the position from the last stage's keypoint
        self.refine = nn.ModuleList(_Scorer(relative, hidden, context) for _ in range(stages - 1))

    def _position(self, xyz: torch.Tensor) -> torch.Tensor:
        """Positions (m) as the scorer reads them: / 2 m, and sin/cos at ``fourier`` periods."""
        if not len(self.freqs):
            return xyz / 2
        ang = (xyz.unsqueeze(-1) * self.freqs).flatten(-2)
        return torch.cat((xyz / 2, ang.sin(), ang.cos()), -1)

    def forward(self, xyz: torch.Tensor, rgb: torch.Tensor | None, mask: torch.Tensor) -> torch.Tensor:
        return self.stage_weights(xyz, rgb, mask)[0]

    def stage_weights(self, xyz: torch.Tensor, rgb: torch.Tensor | None,
                      mask: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """The keypoint and each stage's (B, N) point weights (for :func:`near_target_loss`)."""
        feats = self._position(xyz)
        if self.use_rgb:
            feats = torch.cat(((rgb - 0.5) * 4, feats), -1)
        weights = [_softmax(self.first(feats, mask), mask)]
        keypoint = (weights[-1][..., None] * xyz).sum(1)
        for scorer in self.refine:
            own = torch.cat((feats, self._position(xyz - keypoint[:, None])), -1)
            weights.append(_softmax(scorer(own, mask), mask))
            keypoint = (weights[-1][..., None] * xyz).sum(1)
        return keypoint, weights

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # The first stage's weights were the module's own before ``stages`` (local.*, score.*).
        for key in [k for k in state_dict if k.startswith((prefix + "local.", prefix + "score."))]:
            state_dict[prefix + "first." + key[len(prefix):]] = state_dict.pop(key)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


def planar_jitter(xyz: torch.Tensor, shift: float, turn: float, generator: torch.Generator | None = None):
    """(B, N, 3) points, each frame turned about z by up to ``turn`` rad and shifted in xy by up to ``shift``
    m (uniform), and the map taking a (B, 3) keypoint of the moved points back to the points' frame."""
    B = xyz.shape[0]
    ang = (torch.rand(B, generator=generator, device=xyz.device) * 2 - 1) * turn
    off = (torch.rand(B, 2, generator=generator, device=xyz.device) * 2 - 1) * shift
    c, s = ang.cos(), ang.sin()
    rot = torch.stack((torch.stack((c, -s), -1), torch.stack((s, c), -1)), -2)  # (B, 2, 2)
    moved = torch.cat((xyz[..., :2] @ rot.transpose(1, 2) + off[:, None], xyz[..., 2:]), -1)

    def back(keypoint: torch.Tensor) -> torch.Tensor:
        return torch.cat((((keypoint[:, :2] - off)[:, None] @ rot)[:, 0], keypoint[:, 2:]), -1)
    return moved, back


def _softmax(scores: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Point weights: the softmax of their scores; masked points weigh nothing."""
    return scores.masked_fill(~mask, float("-inf")).softmax(-1)


def keypoint_loss(keypoint: torch.Tensor, weights: list[torch.Tensor], xyz: torch.Tensor, mask: torch.Tensor,
                  target: torch.Tensor, near: float = 0.0, radius: float = 0.04) -> dict[str, torch.Tensor]:
    """The keypoint's training loss: its squared error in ``UNIT`` + ``near`` x :func:`near_target_loss`;
    ``{"loss", "squared", "near"}`` (``near`` only when its weight is set)."""
    squared = ((keypoint - target) / UNIT).pow(2).mean()
    if not near:
        return {"loss": squared, "squared": squared}
    term = near_target_loss(weights, xyz, mask, target, radius)
    return {"loss": squared + near * term, "squared": squared, "near": term}


def near_target_loss(weights: list[torch.Tensor], xyz: torch.Tensor, mask: torch.Tensor, target: torch.Tensor,
                     radius: float) -> torch.Tensor:
    """-log of the weight each stage puts on the points within ``radius`` of ``target`` (B, 3), averaged over
    the stages and the frames that have such a point (0 if none has). The squared error alone hardly moves a
    point that weighs ~1/N: a far object's one or two points get little gradient until the keypoint is near
    them; this term raises them directly (a heatmap's cross-entropy)."""
    near = ((xyz - target[:, None]).norm(dim=-1) < radius) & mask
    seen = near.any(1)
    if not seen.any():
        return xyz.new_zeros(())
    losses = [-(w * near).sum(1)[seen].clamp_min(1e-8).log().mean() for w in weights]
    return torch.stack(losses).mean()


class _Scorer(nn.Module):
    """Per-point features -> one score a point; with ``context`` also from the cloud's max-pooled features."""

    def __init__(self, width: int, hidden: int, context: bool):
        super().__init__()
        self.context = context
        if context:
            self.local = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, hidden),
                                       nn.GELU())
            self.score = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.GELU(), nn.Linear(hidden, 1))
        else:
            self.score = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, hidden),
                                       nn.GELU(), nn.Linear(hidden, 1))

    def forward(self, feats: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if self.context:
            local = self.local(feats)
            scene = local.masked_fill(~mask[..., None], float("-inf")).amax(1, keepdim=True)
            feats = torch.cat((local, scene.expand_as(local)), -1)
        return self.score(feats)[..., 0]
