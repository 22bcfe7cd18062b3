"""The mlp floor: reads only proprio + action history, and learns a task whose answer is in them."""

import pytest
import torch

from incom.policies import make_policy
from incom.testing import random_batch


def _fitted(seed=0, **overrides):
    torch.manual_seed(seed)
    p = make_policy("mlp", "tiny", **overrides)
    A, S = p.config.action_dim, p.config.proprio_dim
    p.set_normalization({"action_low": [-1.0] * A, "action_high": [1.0] * A,
                         "proprio_mean": [0.0] * S, "proprio_std": [1.0] * S})
    return p


def test_needs_no_images_or_points_and_ignores_them():
    p = _fitted().eval()
    b = random_batch(3, S=37, seed=1, with_targets=False)
    full = p.predict_action_chunk(b)
    bare = p.predict_action_chunk({k: b[k] for k in ("proprio", "action_history", "history_mask")})
    assert torch.equal(full, bare) and full.shape == (3, 8, 13)
    other = dict(b, proprio=b["proprio"] + 1.0)
    assert not torch.allclose(p.predict_action_chunk(other), full)


def test_bad_hidden_size_is_an_error():
    with pytest.raises(ValueError, match="hidden"):
        make_policy("mlp", "tiny", hidden=0)


def test_learns_proprio_and_history_dependent_chunks():
    """Base = a function of proprio, arm = continue the last action; after 300 steps the mean abs error is
    below 25 % of predict-the-mean (through forward() with a fitted normaliser)."""
    g = torch.Generator().manual_seed(0)
    n = 64
    data = random_batch(n, S=37, seed=0)
    data["history_mask"] = torch.ones(n, 8, dtype=torch.bool)
    actions = torch.zeros(n, 8, 13)
    actions[..., 11:13] = torch.tanh(data["proprio"][:, :2])[:, None]
    actions[..., :7] = data["action_history"][:, -1:, :7].clamp(-1, 1)
    data["actions"] = actions
    p = _fitted()
    opt = torch.optim.Adam(p.parameters(), lr=1e-3)
    for _ in range(300):
        idx = torch.randperm(n, generator=g)[:16]
        loss, _ = p({k: v[idx] for k, v in data.items()})
        opt.zero_grad()
        loss.backward()
        opt.step()
    pred = p.eval().predict_action_chunk({k: v for k, v in data.items() if k != "actions"})
    for idx in ([11, 12], list(range(7))):
        err = (pred[..., idx] - actions[..., idx]).abs().mean()
        floor = (actions[..., idx] - actions[..., idx].mean(0, keepdim=True)).abs().mean()
        assert err < 0.25 * floor, (idx, err.item(), floor.item())
