import math

import pytest
import torch

from incom.model.darm import DARM, DARMConfig, kl_rows
from incom.model.posenc import PositionEncoder
from incom.model.sinkhorn import sinkhorn
from incom.model.tokens import TokenSet


def test_sinkhorn_marginals_with_masks():
    torch.manual_seed(0)
    cost = torch.rand(2, 6, 5)
    rows = torch.tensor([[True] * 6, [True] * 4 + [False] * 2])
    cols = torch.tensor([[True] * 5, [True] * 3 + [False] * 2])
    plan, _ = sinkhorn(cost, rows, cols, eps=0.1, iters=200, tol=1e-6)
    for b in range(2):
        n, m = int(rows[b].sum()), int(cols[b].sum())
        assert torch.allclose(plan[b].sum(1)[:n], torch.full((n,), 1 / n), atol=1e-5)
        assert torch.allclose(plan[b].sum(0)[:m], torch.full((m,), 1 / m), atol=1e-5)
        assert plan[b, n:].abs().sum() == 0 and plan[b, :, m:].abs().sum() == 0


def test_sinkhorn_small_eps_finds_the_assignment():
    perm = torch.tensor([2, 0, 3, 1])
    cost = torch.ones(1, 4, 4)
    cost[0, torch.arange(4), perm] = 0.0
    plan, _ = sinkhorn(cost, eps=0.02, iters=50)
    assert torch.equal(plan[0].argmax(1), perm)


def test_kl_rows_direction_hand_computed():
    p = torch.tensor([[[0.5, 0.5]]])
    q = torch.tensor([[[0.9, 0.1]]])
    expected = 0.5 * math.log(0.5 / 0.9) + 0.5 * math.log(0.5 / 0.1)
    assert kl_rows(p, q, torch.ones(1, 1)).item() == pytest.approx(expected, abs=1e-6)
    assert kl_rows(q, p, torch.ones(1, 1)).item() != pytest.approx(expected, abs=1e-3)


def make_tokens(B=2, N=10, M=12, D=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = TokenSet(torch.randn(B, N, D, generator=g), torch.rand(B, N, 3, generator=g),
                   torch.ones(B, N, dtype=torch.bool))
    pts.mask[1, 7:] = False
    patches = TokenSet(torch.randn(B, M, D, generator=g), torch.rand(B, M, 3, generator=g),
                       torch.ones(B, M, dtype=torch.bool))
    return [pts] * 3, [patches] * 3


def test_darm_shapes_masks_and_stop_gradient_of_prior():
    torch.manual_seed(0)
    darm = DARM(32, DARMConfig(), PositionEncoder(32))
    pts, patches = make_tokens()
    fused, align, attn = darm(pts, patches)
    assert len(fused) == 3 and fused[0].feats.shape == (2, 10, 32)
    assert torch.all(fused[0].feats[1, 7:] == 0)  # padded voxels stay empty
    assert torch.allclose(attn[0].sum(-1), torch.ones(2, 10), atol=1e-5)
    align.backward()
    level = darm.levels[0]
    assert level.q_sem.weight.grad.abs().sum() > 0  # semantics are pulled toward the prior ...
    assert level.q_geo.weight.grad is None  # ... and no gradient reaches the geometric stream (sg(T*))


def test_regulariser_switch():
    darm = DARM(32, DARMConfig(geometric_regulariser=False), PositionEncoder(32))
    _, align, _ = darm(*make_tokens())
    assert align is None


def test_inference_without_losses_fuses_the_same_tokens(monkeypatch):
    torch.manual_seed(0)
    darm = DARM(32, DARMConfig(), PositionEncoder(32))
    pts, patches = make_tokens()
    patches = [TokenSet(torch.randn_like(p.feats), p.pos, p.mask) for p in patches]  # distinct levels, 1 pos
    fused, align, attn = darm(pts, patches)
    encoded = []
    monkeypatch.setattr(darm.pos_encoder, "forward",
                        lambda x, f=darm.pos_encoder.forward: encoded.append(x) or f(x))
    monkeypatch.setattr("incom.model.darm.sinkhorn", lambda *a: pytest.fail("Sinkhorn ran at inference"))
    fast, none, attn_fast = darm(pts, patches, with_losses=False)
    assert align is not None and none is None
    assert len(encoded) == 4  # 3 voxel levels + the shared patch positions once
    for a, b in zip(fused + attn, fast + attn_fast):
        torch.testing.assert_close(getattr(a, "feats", a), getattr(b, "feats", b))


def test_fused_tokens_depend_on_geometry_and_semantics():
    torch.manual_seed(0)
    darm = DARM(32, DARMConfig(), PositionEncoder(32)).eval()
    pts, patches = make_tokens()
    base = darm(pts, patches)[0][0].feats
    moved = [TokenSet(p.feats, p.pos + 0.5, p.mask) for p in patches]
    assert not torch.allclose(base, darm(pts, moved)[0][0].feats, atol=1e-4)


def test_refine_as_matrix_products_equals_the_1x1_convolutions():
    from incom.model.darm import DARMLevel
    torch.manual_seed(0)
    level = DARMLevel(16, DARMConfig())
    a_geo, a_sem = torch.randn(2, 5, 7), torch.randn(2, 5, 7)
    conv = level.f_refine(torch.stack([a_geo, a_sem], dim=1)).squeeze(1)
    assert torch.allclose(level.refine(a_geo, a_sem), conv, atol=1e-6)
