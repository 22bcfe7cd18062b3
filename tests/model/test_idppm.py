import math

import pytest
import torch

from incom.layout import COBOT_MAGIC, FETCH
from incom.model.idppm import HistoryTransformer, ScaleGater, kinematic_activity, kinematic_target, scale_loss


def fetch_history(base=(0.0, 0.0), arm=0.0, H=8):
    h = torch.zeros(1, H, 13)
    h[..., 11], h[..., 12] = base
    h[..., 0] = arm
    return h


def test_activity_is_mean_norm_of_increments():
    h = fetch_history(base=(0.3, 0.4), arm=2.0)
    i_base, i_arm = kinematic_activity(h, torch.ones(1, 8, dtype=torch.bool), FETCH, alpha=0.5)
    assert i_base.item() == pytest.approx(0.5)
    assert i_arm.item() == pytest.approx(0.5 * 2.0)


def test_activity_ignores_padded_history():
    h = fetch_history(base=(0.3, 0.4))
    h[0, :4, 11:] = 10.0  # garbage before the episode start
    mask = torch.tensor([[False] * 4 + [True] * 4])
    i_base, _ = kinematic_activity(h, mask, FETCH)
    assert i_base.item() == pytest.approx(0.5)


def test_absolute_arm_uses_step_differences():
    h = torch.zeros(1, 4, 16)
    h[0, :, 0] = torch.tensor([0.0, 1.0, 3.0, 6.0])  # increments 1, 2, 3
    _, i_arm = kinematic_activity(h, torch.ones(1, 4, dtype=torch.bool), COBOT_MAGIC)
    assert i_arm.item() == pytest.approx(2.0)


def test_target_hand_computed():
    w = kinematic_target(torch.tensor([0.5]), torch.tensor([2.0]), smoothing=0.0)
    raw = torch.tensor([2.0, 1.0, 0.5])  # S ∝ I_arm, M ∝ sqrt(S·D), D ∝ I_base
    assert torch.allclose(w[0], raw / raw.sum())
    base_only = kinematic_target(torch.tensor([0.7]), torch.tensor([0.0]), smoothing=0.03)
    assert torch.allclose(base_only[0], torch.tensor([0.01, 0.01, 0.98]))


def test_target_at_rest_is_uniform_and_finite():
    w = kinematic_target(torch.zeros(3), torch.zeros(3))
    assert torch.allclose(w, torch.full((3, 3), 1 / 3))
    logits = torch.zeros(3, 3, requires_grad=True)
    loss = scale_loss(logits, w, lambda_ent=0.1)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(logits.grad).all()
    one_sided = kinematic_target(torch.tensor([0.0]), torch.tensor([1.0]))  # arm moves, base still
    assert torch.isfinite(scale_loss(torch.zeros(1, 3), one_sided, 0.1))


def test_scale_loss_direction_and_entropy():
    logits = torch.log(torch.tensor([[0.7, 0.2, 0.1]]))
    target = torch.tensor([[0.2, 0.3, 0.5]])
    w = logits.softmax(-1)[0]
    kl_w_target = sum(w[k] * math.log(w[k] / target[0, k]) for k in range(3))
    kl_target_w = sum(target[0, k] * math.log(target[0, k] / w[k]) for k in range(3))
    assert scale_loss(logits, target, 0.0).item() == pytest.approx(float(kl_w_target), abs=1e-6)
    assert abs(kl_w_target - kl_target_w) > 1e-2  # the two directions differ: the check above means something
    neg_entropy = float((w * w.log()).sum())
    assert scale_loss(logits, target, 0.1).item() == pytest.approx(float(kl_w_target) + 0.1 * neg_entropy,
                                                                   abs=1e-6)


def test_history_transformer_respects_mask_and_gater_shape():
    torch.manual_seed(0)
    ht = HistoryTransformer(13, 32, dim=64, layers=2, heads=4, history=8).eval()
    hist, vis = torch.randn(2, 8, 13), torch.randn(2, 32)
    mask = torch.ones(2, 8, dtype=torch.bool)
    mask[:, :3] = False
    h1 = ht(hist, mask, vis)
    hist2 = hist.clone()
    hist2[:, :3] = 100.0  # masked steps must not matter
    assert torch.allclose(h1, ht(hist2, mask, vis), atol=1e-5)
    hist3 = hist.clone()
    hist3[:, -1] += 1.0
    assert not torch.allclose(h1, ht(hist3, mask, vis), atol=1e-4)
    assert ScaleGater(64)(h1).shape == (2, 3)
