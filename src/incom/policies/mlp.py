"""The floor: an MLP from proprio + action history to the action chunk, no images, no points.

Every table's first row and the test suite's learning sanity check. Regression (masked MSE in normalised
units), not a generative head: the floor should be the simplest policy that can solve a task whose state is in
the proprio (our ``close``/``open`` scenes, where the counter is fixed and qpos holds the base pose).
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import torch
from torch import nn

from incom.batch import Batch, BatchSpec
from incom.config import PolicyConfig, ranged
from incom.policies.base import Policy, register_policy
from incom.policies.dp import history_features, masked_mean


@dataclass
class MLPConfig(PolicyConfig):
    hidden: int = ranged(512, lo=1)
    layers: int = ranged(3, lo=1)  # hidden layers
    # our Fetch suite's proprio (qpos, qvel, tcp pose); taken from the data at training
    proprio_dim: int = ranged(37, lo=1)

    def batch_spec(self) -> BatchSpec:
        """Proprio + action history only: no images, depth, points or camera geometry."""
        return dataclasses.replace(super().batch_spec(), needs_points=False, needs_images=False)


def mlp(sizes: list[int]) -> nn.Sequential:
    mods: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        mods += [nn.Linear(a, b)] + ([nn.GELU()] if i < len(sizes) - 2 else [])
    return nn.Sequential(*mods)


@register_policy("mlp")
class MLPPolicy(Policy):
    config_class = MLPConfig

    def __init__(self, config: MLPConfig):
        super().__init__(config)
        c = config
        in_dim = c.proprio_dim + c.history * (c.action_dim + 1)
        self.net = mlp([in_dim] + [c.hidden] * c.layers + [c.horizon * c.action_dim])

    @classmethod
    def preset_config(cls, preset: str) -> MLPConfig:
        if preset not in ("tiny", "paper"):
            raise ValueError(f"mlp: unknown preset {preset!r}; use 'tiny' or 'paper'")
        return MLPConfig()  # the floor is the same network at every scale

    def _chunk(self, batch: Batch) -> torch.Tensor:
        """Normalised chunk (B, Tp, A)."""
        x = torch.cat([self.normalizer.normalize_proprio(batch["proprio"].float()),
                       history_features(self, batch).flatten(1)], dim=-1)
        return self.net(x).view(-1, self.config.horizon, self.config.action_dim)

    def forward(self, batch: Batch) -> tuple[torch.Tensor, dict]:
        batch = self.prepare_batch(batch, train=True)
        target = self.normalizer.normalize_action(batch["actions"].float())
        loss = masked_mean((self._chunk(batch) - target) ** 2, batch.get("action_mask"))
        return loss, {"loss/mse": loss.detach()}

    def _predict_chunk(self, obs: Batch, generator: torch.Generator | None) -> torch.Tensor:
        return self.normalizer.unnormalize_action(self._chunk(obs).clamp(-1, 1))
