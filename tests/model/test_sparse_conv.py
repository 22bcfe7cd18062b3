"""The plain-PyTorch sparse convs equal dense ``F.conv3d`` (values and gradients) at their output sites."""

import pytest
import torch
import torch.nn.functional as F

from incom.model import sparse_conv
from incom.model.sparse_conv import (
    SparseConv3d,
    SparseTensor,
    SubmanifoldConv3d,
    decode_keys,
    encode_keys,
    kernel_map,
    voxelize,
)


def random_sparse(B=3, C=5, extent=6, density=0.15, seed=0, dtype=torch.float64) -> SparseTensor:
    """Random occupied voxels in [-extent, extent)³ per sample (negative coords) plus one far, lone voxel."""
    g = torch.Generator().manual_seed(seed)
    coords = []
    for b in range(B):
        occ = torch.rand(2 * extent, 2 * extent, 2 * extent, generator=g) < density
        xyz = occ.nonzero() - extent
        xyz = torch.cat((xyz, torch.tensor([[-extent - 3 - b, extent + 3, -extent - 3]])))  # >= 3 from others
        coords.append(torch.cat((torch.full((len(xyz), 1), b), xyz), dim=1))
    coords = torch.cat(coords)
    coords = coords[torch.randperm(len(coords), generator=g)]  # convs must not rely on input order
    feats = torch.randn(len(coords), C, generator=g, dtype=dtype)
    return SparseTensor(coords, feats, stride=1, batch_size=B)


def to_dense(x: SparseTensor, feats: torch.Tensor, align: int = 1):
    """Differentiable dense (B, C, X, Y, Z) grid; origin rounded down to a multiple of ``align``."""
    lo = torch.div(x.coords[:, 1:].min(0).values, align, rounding_mode="floor") * align
    local = x.coords[:, 1:] - lo
    size = (local.max(0).values + align).tolist()
    grid = feats.new_zeros(x.batch_size, *size, feats.shape[1])
    grid = grid.index_put((x.coords[:, 0], local[:, 0], local[:, 1], local[:, 2]), feats)
    return grid.permute(0, 4, 1, 2, 3), lo


def assert_close_scaled(a: torch.Tensor, b: torch.Tensor, tol: float) -> None:
    """max |a - b| <= tol * max(1, max |b|): float32 sums of many terms err in proportion to their scale."""
    err, scale = (a - b).abs().max().item(), max(1.0, b.abs().max().item())
    assert err <= tol * scale, f"max abs error {err:.3g} > {tol:g} * {scale:.3g}"


def check_against_dense(conv, x: SparseTensor, tol: float) -> None:
    feats = x.feats.clone().requires_grad_(True)
    y = conv(x.with_feats(feats))
    target = torch.randn_like(y.feats)
    (y.feats * target).sum().backward()
    g_feats, g_w, g_b = feats.grad.clone(), conv.weight.grad.clone(), conv.bias.grad.clone()
    conv.zero_grad()

    feats_d = x.feats.clone().requires_grad_(True)
    if isinstance(conv, SubmanifoldConv3d):
        grid, lo = to_dense(x, feats_d)
        dense = F.conv3d(grid, conv.dense_weight(), conv.bias, padding=conv.kernel_size // 2)
        local = y.coords[:, 1:] - lo
    else:
        grid, lo = to_dense(x, feats_d, align=conv.stride)
        dense = F.conv3d(grid, conv.dense_weight(), conv.bias, stride=conv.stride)
        local = y.coords[:, 1:] - torch.div(lo, conv.stride, rounding_mode="floor")
    at_sites = dense.permute(0, 2, 3, 4, 1)[y.coords[:, 0], local[:, 0], local[:, 1], local[:, 2]]
    (at_sites * target).sum().backward()

    assert_close_scaled(y.feats, at_sites, tol)
    assert_close_scaled(g_feats, feats_d.grad, tol)
    assert_close_scaled(g_w, conv.weight.grad, tol)
    assert_close_scaled(g_b, conv.bias.grad, tol)


@pytest.mark.parametrize("kernel_size", [3, 5])
def test_submanifold_matches_dense(kernel_size):
    torch.manual_seed(0)
    x = random_sparse()
    conv = SubmanifoldConv3d(5, 7, kernel_size=kernel_size).double()
    check_against_dense(conv, x, tol=1e-10)
    assert torch.equal(conv(x).coords, x.coords)  # submanifold: output sites are the input sites


def test_strided_matches_dense():
    torch.manual_seed(0)
    x = random_sparse(seed=1)
    conv = SparseConv3d(5, 7).double()
    check_against_dense(conv, x, tol=1e-10)
    y = conv(x)
    assert y.stride == 2
    expect = torch.unique(encode_keys(torch.cat((x.coords[:, :1], torch.div(x.coords[:, 1:], 2,
                                                                              rounding_mode="floor")), 1)))
    assert torch.equal(encode_keys(y.coords), expect)


def test_float32_with_two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        torch.manual_seed(0)
        x = random_sparse(B=4, C=16, extent=8, density=0.3, seed=2, dtype=torch.float32)
        check_against_dense(SubmanifoldConv3d(16, 24), x, tol=1e-5)
        check_against_dense(SparseConv3d(16, 24), x, tol=1e-5)
    finally:
        torch.set_num_threads(before)


def test_isolated_voxel_sees_only_itself():
    coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0], [0, 10, 10, 10]])
    x = SparseTensor(coords, torch.randn(4, 3), stride=1, batch_size=2)
    conv = SubmanifoldConv3d(3, 2)
    y = conv(x).feats
    centre = conv.weight[13]
    for i in (2, 3):  # other batch / far away: no neighbours
        torch.testing.assert_close(y[i], x.feats[i] @ centre + conv.bias)
    torch.testing.assert_close(y[0], x.feats[0] @ centre + x.feats[1] @ conv.weight[22] + conv.bias)


def test_kernel_map_is_cached_and_duplicates_rejected():
    x = random_sparse()
    assert kernel_map(x, 3) is kernel_map(x.with_feats(x.feats * 2), 3)
    dup = SparseTensor(torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]]), torch.zeros(2, 1), stride=1, batch_size=1)
    with pytest.raises(ValueError, match="duplicate"):
        SubmanifoldConv3d(1, 1)(dup)


def test_keys_roundtrip_and_range():
    coords = torch.tensor([[0, -5, 7, 0], [3, 32000, -32000, 1], [1, 0, 0, -1]])
    assert torch.equal(decode_keys(encode_keys(coords)), coords)
    with pytest.raises(ValueError, match="exceed"):
        encode_keys(torch.tensor([[0, 40000, 0, 0]]))


def test_voxelize_mean_pools_by_hand():
    points = torch.tensor([[[0.01, 0.01, 0.01], [0.04, 0.02, 0.03], [-0.01, 0.0, 0.0], [0.5, 0.5, 0.5]],
                           [[0.01, 0.01, 0.01], [9.0, 9.0, 9.0], [0.02, 0.02, 0.02], [0.0, 0.0, 0.0]]])
    feats = torch.tensor([[[1.0], [3.0], [5.0], [7.0]], [[2.0], [100.0], [4.0], [6.0]]])
    mask = torch.tensor([[True, True, True, False], [True, False, True, True]])
    x = voxelize(points, feats, mask, voxel_size=0.05)
    assert x.batch_size == 2 and x.stride == 1
    assert x.coords.tolist() == [[0, -1, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0]]
    assert x.feats.squeeze(1).tolist() == [5.0, 2.0, 4.0]  # (1+3)/2 and (2+4+6)/3; masked points dropped


def test_voxelize_rejects_bad_input():
    with pytest.raises(ValueError, match="points must be"):
        voxelize(torch.zeros(4, 3), torch.zeros(4, 1), None, 0.05)
    with pytest.raises(ValueError, match="NaN"):
        voxelize(torch.full((1, 2, 3), float("nan")), torch.zeros(1, 2, 1), None, 0.05)


def test_dense_table_and_binary_search_agree(monkeypatch):
    x = random_sparse(B=2, extent=5, density=0.3, seed=3)
    fast = kernel_map(x, 3)
    monkeypatch.setattr(sparse_conv, "DENSE_TABLE_CELLS", 0)  # force the binary-search path
    slow = kernel_map(SparseTensor(x.coords, x.feats, stride=1, batch_size=2), 3)  # fresh cache
    assert fast[2] == slow[2]
    assert torch.equal(fast[0], slow[0]) and torch.equal(fast[1], slow[1])
    dup = SparseTensor(torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]]), torch.zeros(2, 1), stride=1, batch_size=1)
    with pytest.raises(ValueError, match="duplicate"):
        kernel_map(dup, 3)
