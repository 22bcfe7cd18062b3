"""Voxel tokens in c say where they are (``token_positions``); without it, moved geometry looks the same."""

import pytest
import torch

from incom.testing import random_batch, small_policy

VOXEL = 0.125  # a binary fraction: voxel offsets of the moved cube are bit-identical to the original's
SHIFT = 8 * VOXEL  # whole voxels at every level (strides 1, 2, 4) and a whole Morton block, so order is kept


def _cube_batch(n: int = 64):
    """Two samples, the same but for one small irregular cluster of points, the second moved SHIFT in x."""
    b = random_batch(2, S=37, img=28, N=n, with_targets=False)
    g = torch.Generator().manual_seed(1)
    cube = torch.randint(0, 16, (n, 3), generator=g) / 64  # inside one 2x2x2 block of finest voxels
    b["point_cloud"] = torch.stack([cube, cube + torch.tensor([SHIFT, 0, 0])])
    b["point_rgb"] = b["point_rgb"][:1].expand(2, -1, -1).clone()
    b["point_mask"] = torch.ones(2, n, dtype=torch.bool)
    for key in ("images", "depth", "intrinsics", "cam_to_base", "proprio", "action_history", "history_mask"):
        b[key] = b[key][:1].expand_as(b[key]).clone()
    return b


@pytest.mark.parametrize("positions", [True, False])
def test_moved_cube_gives_other_tokens_only_with_token_positions(positions):
    policy = small_policy("incom", token_positions=positions, **{"points.voxel_size": VOXEL})
    with torch.no_grad():
        for level in policy.fusion.levels:  # silence A_geo, DARM's other route from voxel position to feature
            level.q_geo.weight.zero_()
            level.q_geo.bias.zero_()
        b = _cube_batch()
        enc = policy.encode(b, policy._normalized(b), with_losses=False)
    cond, mask = enc["cond"], enc["cond_mask"]
    assert torch.equal(mask[0], mask[1])
    n_voxels = cond.shape[1] - 1  # the last token is the proprio's (the tiny preset has no intent token)
    voxels = cond[:, :n_voxels][:, mask[0, :n_voxels]]
    assert voxels.shape[1] > 0
    gap = (voxels[0] - voxels[1]).norm(dim=-1)  # per voxel token of the cube
    if positions:
        assert (gap > 1e-2 * voxels[0].norm(dim=-1)).all(), gap
    else:
        torch.testing.assert_close(voxels[0], voxels[1], rtol=1e-5, atol=1e-5)
