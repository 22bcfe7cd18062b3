"""Held-out action MSE: exact on hand-made targets, masks respected, base/arm split by the layout."""

import pytest
import torch
from torch import nn

from incom.heldout import heldout_error
from incom.layout import FETCH
from incom.normalize import Normalizer


class ConstantPolicy(nn.Module):
    """Predicts a fixed chunk; stands in for a trained policy."""

    def __init__(self, value: torch.Tensor):
        super().__init__()
        self.value = nn.Parameter(value, requires_grad=False)
        self.layout, self.normalizer = FETCH, Normalizer(FETCH.dim, 4)
        self.normalizer.fit({"action_low": [-2.0] * 13, "action_high": [2.0] * 13, "proprio_mean": [0.0] * 4,
                             "proprio_std": [1.0] * 4})  # range 4: an error of 0.5 is 0.25 normalised

    @property
    def device(self):
        return self.value.device

    def predict_action_chunk(self, obs, generator=None):
        return self.value.expand(obs["proprio"].shape[0], -1, -1)


def _sample(actions: torch.Tensor, mask: torch.Tensor) -> dict:
    return {"proprio": torch.zeros(4), "actions": actions, "action_mask": mask}


def test_mse_matches_hand_computation_and_ignores_padding():
    target = torch.zeros(8, 13)
    target[:, 11:] = 0.5  # base dims off by 0.5 = 0.25 normalised -> squared error 0.0625 on 2 of 13 dims
    target[6:] = 9.0  # padded steps: huge error that the mask must hide
    mask = torch.tensor([True] * 6 + [False] * 2)
    data = [_sample(target, mask) for _ in range(5)]
    res = heldout_error(ConstantPolicy(torch.zeros(8, 13)), data, samples=5, batch_size=2)
    assert res["mse_base"] == pytest.approx(0.0625)
    assert res["mse_arm"] == pytest.approx(0.0)
    assert res["mse"] == pytest.approx(0.0625 * 2 / 13)
    assert res["valid_steps"] == 30 and res["samples"] == 5


def test_perfect_prediction_is_zero_and_bad_shapes_are_named():
    target = torch.rand(8, 13)
    data = [_sample(target, torch.ones(8, dtype=torch.bool))] * 3
    assert heldout_error(ConstantPolicy(target.clone()), data)["mse"] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="predicted"):
        heldout_error(ConstantPolicy(torch.zeros(4, 13)), data)
    with pytest.raises(ValueError, match="samples"):
        heldout_error(ConstantPolicy(target), data, samples=0)
    with pytest.raises(ValueError, match="empty"):
        heldout_error(ConstantPolicy(target), [])
