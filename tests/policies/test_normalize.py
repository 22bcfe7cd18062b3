import pytest
import torch

from incom.layout import FETCH
from incom.normalize import MIN_PROPRIO_STD, Normalizer


def stats(low, high, std):
    return {"action_low": low, "action_high": high, "proprio_mean": [0.0] * len(std), "proprio_std": std}


def test_actions_use_the_fitted_range_clipped_to_the_layout_bounds():
    low, high = [-0.5] * 13, [0.5] * 13
    low[0], high[0] = -3.0, 3.0  # beyond the Fetch layout's [-1, 1]: clipped to it
    low[8], high[8] = -0.01, 0.01  # a joint the demos barely move
    low[7] = high[7] = -1.0  # one they never move (the gripper in `close`)
    n = Normalizer(13, 2).fit(stats(low, high, [1.0, 1.0]), FETCH)
    assert n.action_low[0] == -1.0 and n.action_high[0] == 1.0
    full = n.unnormalize_action(torch.ones(13))
    assert full[8] == pytest.approx(0.01) and full[1] == pytest.approx(0.5) and full[0] == pytest.approx(1.0)
    assert torch.equal(n.unnormalize_action(torch.full((13,), 0.7))[7], torch.tensor(-1.0))  # its constant
    a = torch.rand(4, 13) - 0.5
    a[:, 8] *= 0.02
    a[:, 7] = -1.0
    a[:, 0] *= 2
    assert torch.allclose(n.unnormalize_action(n.normalize_action(a)), a, atol=1e-6)


def test_proprio_std_has_a_floor_so_a_still_joint_cannot_explode_the_input():
    n = Normalizer(13, 3).fit(stats([-1.0] * 13, [1.0] * 13, [1e-4, 0.5, 0.0]), FETCH)
    assert n.proprio_std.tolist() == pytest.approx([MIN_PROPRIO_STD, 0.5, MIN_PROPRIO_STD])
    z = n.normalize_proprio(torch.tensor([0.02, 0.5, 0.0]))  # a 2 cm drift of the still joint
    assert z.tolist() == pytest.approx([2.0, 1.0, 0.0])


def test_bad_stats_are_errors():
    with pytest.raises(ValueError, match="action_low > action_high at dims \\[3\\]"):
        low = [-1.0] * 13
        low[3] = 0.5
        Normalizer(13, 1).fit(stats(low, [0.0] * 13, [1.0]))
    with pytest.raises(ValueError, match="proprio_std.*NaN"):
        Normalizer(13, 1).fit(stats([-1.0] * 13, [1.0] * 13, [float("nan")]))
