"""A tiny test-only policy: a linear map of proprio plus the sum of the (masked) action history.

Its output depends on the history, so tests can tell whose history the server used.
"""

from __future__ import annotations

import torch
from torch import nn

from incom.policies.base import Policy, register_policy


@register_policy("serve_test_linear")
class LinearTestPolicy(Policy):
    def __init__(self, config):
        super().__init__(config)
        self.proj = nn.Linear(config.proprio_dim, config.horizon * config.action_dim)

    def _predict(self, batch) -> torch.Tensor:
        B = batch["proprio"].shape[0]
        x = self.proj(self.normalizer.normalize_proprio(batch["proprio"]))
        mask = batch.get("history_mask", torch.ones(batch["action_history"].shape[:2], dtype=torch.bool))
        past = (batch["action_history"] * mask[..., None]).sum(1, keepdim=True)
        return (self.normalizer.unnormalize_action(x.view(B, self.config.horizon, self.config.action_dim))
                + past)

    def forward(self, batch):
        loss = nn.functional.mse_loss(self._predict(batch), batch["actions"])
        return loss, {"loss": loss.item()}

    def _predict_chunk(self, obs, generator=None):
        return self._predict(obs)
