"""SparsePointEncoder: three token levels at the right voxel centres, padding ignored, deterministic."""

import pytest
import torch

from incom.model.point_plan import morton_keys
from incom.model.points import SparsePointEncoder
from incom.model.tokens import TokenSet
from incom.testing import random_batch

VS = 0.1


def encoder(**kw) -> SparsePointEncoder:
    torch.manual_seed(0)
    return SparsePointEncoder(**{"out_dim": 24, "channels": (8, 12, 16), "voxel_size": VS, **kw})


def inputs(B=3, N=200, seed=0):
    b = random_batch(B, N=N, seed=seed)
    return b["point_cloud"], b["point_rgb"], b["point_mask"]


def cells(points: torch.Tensor, size: float) -> set[tuple[int, int, int]]:
    return {tuple(c) for c in torch.floor(points / size).long().tolist()}


def test_levels_shapes_masks_and_positions():
    pc, rgb, mask = inputs()
    mask[1, 50:] = False  # samples with different numbers of points
    out = encoder(max_tokens=None)(pc, rgb, mask)
    assert len(out) == 3 and all(isinstance(t, TokenSet) for t in out)
    for level, t in enumerate(out):
        size = VS * 2 ** level
        assert t.feats.shape[::2] == (3, 24) and t.pos.shape == (*t.feats.shape[:2], 3)
        for b in range(3):
            expect = cells(pc[b][mask[b]], size)
            n = int(t.mask[b].sum())
            assert n == len(expect) and bool(t.mask[b, :n].all())  # real tokens first, then padding
            got = torch.round(t.pos[b, :n] / size - 0.5).long()
            torch.testing.assert_close(t.pos[b, :n], (got + 0.5) * size)  # voxel centres
            assert {tuple(c) for c in got.tolist()} == expect
            assert not t.feats[b, n:].any() and not t.pos[b, n:].any()
    assert out[0].mask.sum() > out[1].mask.sum() > out[2].mask.sum()  # coarser levels, fewer voxels


def test_max_tokens_keeps_a_spread_distinct_subset():
    pc, rgb, mask = inputs(B=2, N=400)
    full = encoder(max_tokens=None)(pc, rgb, mask)
    capped = encoder(max_tokens=40)(pc, rgb, mask)
    for f, c in zip(full, capped):
        assert c.feats.shape[1] == min(40, f.feats.shape[1])
        for b in range(2):
            n_full, n = int(f.mask[b].sum()), int(c.mask[b].sum())
            assert n == min(40, n_full)
            kept = {tuple(p) for p in c.pos[b, :n].tolist()}
            assert len(kept) == n and kept <= {tuple(p) for p in f.pos[b, :n_full].tolist()}
    # the subset spans the cloud, not one corner: its bounding box covers most of the full one
    assert bool((span(capped[0]) > 0.7 * span(full[0])).all())


def span(t: TokenSet) -> torch.Tensor:
    """Bounding-box size of sample 0's real tokens."""
    pos = t.pos[0][t.mask[0]]
    return pos.amax(0) - pos.amin(0)


def test_masked_points_are_ignored():
    pc, rgb, mask = inputs()
    enc = encoder()
    ref = enc(pc, rgb, mask)
    pc2, rgb2 = pc.clone(), rgb.clone()
    pc2[~mask] = torch.randn(int((~mask).sum()), 3) * 50
    pc2[0, -1] = float("nan")
    rgb2[~mask] = 7.0
    assert not bool(mask[0, -1])
    for a, b in zip(ref, enc(pc2, rgb2, mask)):
        assert torch.equal(a.feats, b.feats) and torch.equal(a.pos, b.pos) and torch.equal(a.mask, b.mask)


def test_empty_cloud_and_bad_inputs_raise():
    pc, rgb, mask = inputs()
    mask[1] = False
    with pytest.raises(ValueError, match="point_cloud is empty for sample 1"):
        encoder()(pc, rgb, mask)
    with pytest.raises(ValueError, match="point_rgb is None"):
        encoder()(pc, None, None)
    with pytest.raises(ValueError, match="point_cloud must be"):
        encoder()(pc[0], rgb[0], None)


def test_deterministic_and_independent_of_batch_company():
    pc, rgb, mask = inputs()
    enc = encoder()
    a, b = enc(pc, rgb, mask), enc(pc, rgb, mask)
    assert all(torch.equal(x.feats, y.feats) for x, y in zip(a, b))
    alone = enc(pc[1:2], rgb[1:2], mask[1:2])
    for x, y in zip(a, alone):
        n = int(y.mask[0].sum())
        torch.testing.assert_close(x.feats[1, :n], y.feats[0, :n], atol=1e-5, rtol=1e-5)


def test_without_rgb_and_gradients_reach_every_parameter():
    pc, _, mask = inputs(B=2)
    enc = encoder(use_rgb=False)
    out = enc(pc, None, mask)
    sum((t.feats * torch.randn_like(t.feats)).sum() for t in out).backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_morton_keys_group_by_sample_and_interleave():
    coords = torch.tensor([[1, 0, 0, 0], [0, 1, 1, 1], [0, 0, 0, 1], [0, 1, 0, 0]])
    order = torch.argsort(morton_keys(coords)).tolist()
    assert order == [2, 3, 1, 0]  # z-bit lowest, x-bit highest within a level; sample 1 last


def test_fps_token_select_keeps_an_isolated_voxel_that_the_morton_cap_drops():
    """A dense slab of voxels plus one voxel far from it (a small object beside large surfaces), cap 8."""
    g = torch.Generator().manual_seed(0)
    slab = torch.rand(1, 400, 3, generator=g) * torch.tensor([2.0, 2.0, 0.1])
    pc = torch.cat((slab, torch.tensor([[[1.05, 3.05, 1.05]]])), dim=1)
    rgb, mask = torch.rand(1, 401, 3, generator=g), torch.ones(1, 401, dtype=torch.bool)
    near = lambda enc: bool(((enc(pc, rgb, mask)[0].pos[0] - pc[0, -1]).norm(dim=-1) < VS).any())
    assert near(encoder(max_tokens=8, token_select="fps"))
    assert not near(encoder(max_tokens=8, token_select="morton"))
    fps = encoder(max_tokens=8, token_select="fps")(pc, rgb, mask)
    assert all(level.mask.sum() == 8 for level in fps)
    with pytest.raises(ValueError, match="token_select"):
        encoder(token_select="random")
